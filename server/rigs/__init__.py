"""The rigs the engine loop drives, behind one protocol: the embedded simulator (`server.rigs.sim.SimRig`,
the default) or the real rig over Zenoh (`hardware_bridge.engine_link.ZenohRig`, `--backend zenoh`).

A new backend implements `Rig`; one whose ticks follow the rig's own frames (a networked rig) also implements
`PacedRig`. Both are structural (`typing.Protocol`): a rig need not import this module.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Rig(Protocol):
    """What `EngineLoop` needs of every rig."""

    name: str  #: the backend's name in /status ("sim", "zenoh")
    supports_disturbance: bool  #: True when torque disturbances can be injected (a simulator only)

    def measure(self) -> np.ndarray:
        """The 12 states of eq 12 as sensed (or estimated from the sensors)."""
        ...

    def step(self, u: np.ndarray, tau_d1: float, tau_d2: float) -> float:
        """Apply u = [tau_p1, tau_p2, f_s] for one sample; the slider force that acted, N."""
        ...

    def reset(self, x: np.ndarray) -> None:
        """Restart from state x (after a divergence: the safe state)."""
        ...

    def close(self) -> None:
        """Release what the rig holds (sessions, threads)."""
        ...


@runtime_checkable
class PacedRig(Rig, Protocol):
    """A networked rig: each tick starts when its sensor frame arrives; it can be lost and can raise alarms."""

    paced: bool  #: True
    lost: bool  #: no valid frame for too long, or the bridge's liveliness token is gone
    connections: int  #: how many times the bridge was (re)connected
    alarm: str | None  #: the rig's own alarm (second commander, guard holding the rig safe, ...)
    v_s_cmd: float  #: the stepper velocity last sent, m/s

    def wait(self, until: float) -> float | None:
        """Block until the next sensor frame or `until` (monotonic s); the frame's arrival time or None."""
        ...

    def observed_input(self) -> tuple[float, float, float]:
        """The input the rig reports acting (tau_p1, tau_p2, f_s)."""
        ...

    def bridge_status(self) -> dict[str, object]:
        """The link's and the bridge's status for /status."""
        ...
