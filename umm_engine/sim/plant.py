"""The simulated rig, one controller sample at a time: the nonlinear plant (RK4 at dt) under a held input.

`SimPlant.step(u)` advances the state by one Ts with the input [tau_p1, tau_p2, f_s] held (ZOH), adding any
pendulum torque disturbance, and `measure()` returns the state as the sensors see it (plus optional noise).
The compiled path allocates nothing per step; a plant with force-type or user effects uses the reference RK4.
The model's input effects act on the held command sample by sample (`Model.input_stream`), its sensor
effects on `measure()`.
"""

from __future__ import annotations

import math

import numpy as np

from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import Model
from umm_engine.sim.settings import (
    DEFAULT_NOISE_STD,
    TRAVEL_MARGIN,
    SimSettings,
    SimulationDiverged,
    stepper_velocity,
)
from umm_engine.sim.simulate import rk4_python


class SimPlant:
    """A steppable simulated rig (force-driven or stepper slider, as `SimSettings.slider` says)."""

    def __init__(
        self, model: Model, x0: np.ndarray, settings: SimSettings | None = None, drive_model: Model | None = None
    ) -> None:
        self.model = model
        #: the model whose slider law turns a force command into the stepper's velocity (`drive`): the
        #: controller's (nominal) model; the plant's own by default
        self.drive_model = drive_model or model
        self.v_s_cmd = math.nan  #: the stepper velocity command of the last `drive` (NaN when force-driven), m/s
        self.settings = settings or SimSettings()
        self.x = np.array(x0, dtype=float)
        if self.x.shape != (12,) or not np.all(np.isfinite(self.x)):
            raise ValueError(f"x0: need 12 finite states, got shape {self.x.shape}")
        self.t = 0.0
        self.f_s = 0.0  #: slider force that acted over the last step, N
        self._u = np.zeros(3)
        self._q_ext = np.zeros(6)
        self._meas = self.x.copy()  #: the last measurement (the stepper drive reads its dp_s)
        self._noise = np.empty(12)
        self._std = np.asarray(DEFAULT_NOISE_STD) * self.settings.noise_scale
        self._rng = np.random.default_rng(self.settings.seed)
        self._mode = 0 if self.settings.slider.mode == "force" else 1
        self._limit = model.params.travel + TRAVEL_MARGIN
        self._substeps = self.settings.substeps
        self._sensors = bool(model.effects.bias())
        #: the model's input effects, sample by sample, settled at the first command (None: there are none)
        self._stream = None if model.effects.inputs.identity else model.input_stream(self.settings.Ts)
        self._cmd = np.zeros(3)

    def measure(self) -> np.ndarray:
        """The state as measured now (a view reused on the next call: copy it to keep it)."""
        x = self.model.measure(self.t, self.x) if self._sensors else self.x
        if self.settings.noise_scale > 0:
            self._rng.standard_normal(out=self._noise)
            np.multiply(self._noise, self._std, out=self._noise)
            np.add(x, self._noise, out=self._meas)
        else:
            self._meas[:] = x
        return self._meas

    def drive(self, u: np.ndarray, tau_d1: float = 0.0, tau_d2: float = 0.0) -> float:
        """Apply the controller's input [tau_p1, tau_p2, f_s] as the rig does; the slider force that acted, N.

        Force-driven: f_s acts. Stepper: f_s becomes the velocity command by the one force-to-velocity law
        (`stepper_velocity`, the drive model's) at the slider speed last measured, as the Zenoh rig does.
        """
        if self._mode == 1:
            self.v_s_cmd = stepper_velocity(
                float(u[2]), float(self._meas[11]), self.drive_model, self.settings.Ts, self.settings.slider.v_max
            )
            return self.step(u, tau_d1, tau_d2, self.v_s_cmd)
        return self.step(u, tau_d1, tau_d2)

    def step(self, u: np.ndarray, tau_d1: float = 0.0, tau_d2: float = 0.0, v_s_cmd: float = 0.0) -> float:
        """Advance one Ts under u (+ pendulum disturbances, N m); returns the slider force that acted, N.

        v_s_cmd is the stepper's velocity command (m/s), used in stepper mode only. Raises SimulationDiverged
        when the state turns non-finite or the slider leaves its rail.
        """
        s = self.settings
        self._u[0] = u[0] + tau_d1
        self._u[1] = u[1] + tau_d2
        self._u[2] = u[2]
        if self._stream is not None:  # the input effects act on the command (f_s, or v_s_cmd in stepper mode)
            self._cmd[:] = self._u
            if self._mode == 1:
                self._cmd[2] = v_s_cmd
            self._stream.step(self._cmd, out=self._u)
            if self._mode == 1:
                v_s_cmd, self._u[2] = float(self._u[2]), u[2]
        if self.model.compiled:
            f = _k.rk4(
                self.x,
                self._u,
                self._q_ext,
                self.model.K_ext,
                self._mode,
                v_s_cmd,
                s.slider.tau_v,
                s.slider.a_max,
                self.model.p,
                self.model.k,
                s.dt,
                self._substeps,
            )
        else:
            f_sum = 0.0
            for i in range(s.substeps):
                self.x, fi = rk4_python(
                    self.model, self.t + i * s.dt, self.x, self._u, s.dt, self._mode, v_s_cmd, s.slider
                )
                f_sum += fi
            f = f_sum / s.substeps
        self.t += s.Ts
        self.f_s = float(f)
        if not math.isfinite(self.x.sum()):  # one NaN or inf anywhere makes the sum non-finite
            raise SimulationDiverged(f"the plant state became non-finite at t = {self.t:.2f} s")
        if abs(self.x[10]) > self._limit:
            raise SimulationDiverged(f"the slider left its travel (|p_s| > {self._limit:.3f} m) at t = {self.t:.2f} s")
        return self.f_s
