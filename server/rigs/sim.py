"""The embedded simulator rig (the default backend of `umm serve`): the nonlinear model in real time.

A rig has `measure() -> (12,) state as sensed`, `step(u, tau_d1, tau_d2) -> slider force that acted (N)`,
`reset(x)`, a `name` and whether it accepts injected disturbances (only a simulator does).
"""

from __future__ import annotations

import numpy as np

from umm_engine.model.dynamics import Model
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings


class SimRig:
    """The nonlinear model in real time (RK4 at 1 ms under the held input), optional sensor noise."""

    name = "sim"
    supports_disturbance = True

    def __init__(self, model: Model, x0: np.ndarray, noise_scale: float = 1.0, seed: int = 0) -> None:
        self.model = model
        self.settings = SimSettings(noise_scale=noise_scale, seed=seed)
        self.plant = SimPlant(model, x0, self.settings)

    @property
    def x(self) -> np.ndarray:
        """The true state (the simulator knows it; a real rig does not)."""
        return self.plant.x

    def measure(self) -> np.ndarray:
        return self.plant.measure()

    def step(self, u: np.ndarray, tau_d1: float, tau_d2: float) -> float:
        return self.plant.step(u, tau_d1, tau_d2)

    def reset(self, x: np.ndarray) -> None:
        """Put the simulated rig at state x (after a divergence: the safe state)."""
        self.plant = SimPlant(self.model, x, self.settings)

    def close(self) -> None:
        """Nothing to release: the simulator lives in this process."""
