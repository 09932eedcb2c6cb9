"""The embedded simulator rig (the default backend of `umm serve`): the nonlinear model in real time.

A rig has `measure() -> (12,) state as sensed`, `step(u, tau_d1, tau_d2) -> slider force that acted (N)`,
`reset(x)`, a `name` and whether it accepts injected disturbances (only a simulator does).
"""

from __future__ import annotations

import numpy as np

from umm_engine.model.dynamics import Model
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings, SliderDrive


class SimRig:
    """The nonlinear model in real time (RK4 at 1 ms under the held input), optional sensor noise, the slider
    force-driven or a velocity-mode stepper as on the rig."""

    name = "sim"
    supports_disturbance = True

    def __init__(
        self, model: Model, x0: np.ndarray, noise_scale: float = 1.0, seed: int = 0, slider: str = "force"
    ) -> None:
        self.model = model
        self.settings = SimSettings(noise_scale=noise_scale, seed=seed, slider=SliderDrive(mode=slider))
        self.plant = SimPlant(model, x0, self.settings)

    @property
    def x(self) -> np.ndarray:
        """The true state (the simulator knows it; a real rig does not)."""
        return self.plant.x

    def measure(self) -> np.ndarray:
        return self.plant.measure()

    @property
    def v_s_cmd(self) -> float:
        """The stepper velocity command of the last step (NaN when force-driven), m/s."""
        return self.plant.v_s_cmd

    def step(self, u: np.ndarray, tau_d1: float, tau_d2: float) -> float:
        """Apply u as the rig does (`SimPlant.drive`: f_s, or the stepper command made from it)."""
        return self.plant.drive(u, tau_d1, tau_d2)

    def reset(self, x: np.ndarray) -> None:
        """Put the simulated rig at state x (after a divergence: the safe state)."""
        self.plant = SimPlant(self.model, x, self.settings)

    def close(self) -> None:
        """Nothing to release: the simulator lives in this process."""
