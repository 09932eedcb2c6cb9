"""The rig emulator: the exact nonlinear model in real time with the sensors and actuators the rig has.

- the platform IMU at its mounting point (`umm_engine.model.imu`: specific force incl. gravity's projection, body
  rates), with noise, constant bias, quantisation and full scale;
- encoders: pendulum angles 2 pi / 2^17 rad, slider 10 um;
- the slider as a velocity-mode stepper (`SliderDrive(mode="stepper")`: first-order tracking, a_max), speed
  limit v_max; pendulum servo torque limits +-tau_max;
- the rail's hard end stops at +-(travel + end_stop): the slider cannot pass them, it stops dead there
  (its velocity zeroed, checked every 1 ms RK4 step near a stop; status bit ST_END_STOP);
- optionally hidden effects from the model lab's catalog, as the physical model of a `LabModel`
  (`LabModel.model()`, the engine's one effect model `PlantEffects`): parameter effects (payload_mass_error,
  stiffness_scale) and the cable coupling change the plant, force-type and user effects add generalised
  forces at every RK4 stage, input effects (torque_gain_error, actuator_lag, input_delay) act on the
  commands [tau_p1, tau_p2, v_s_cmd] at the rig's sample rate (`Model.input_stream`, the rig at rest before
  the first), sensor_bias offsets the encoders it names.

`sample()` reads the sensors at the current instant (the acceleration under the input acting now);
`advance(tau_p1, tau_p2, v_s_cmd, safe_after_s)` integrates one Ts (RK4 at 1 ms), switching to the safe state
(torques 0, stepper velocity 0) `safe_after_s` into the period when the watchdog says so. No threads, no I/O:
the bridge process owns the clock and the network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hardware_bridge.protocol import ST_EMULATED, ST_END_STOP, ST_SAFE, ST_SPEED_LIMIT, ST_TORQUE_LIMIT, SensorFrame
from umm_engine.lab.catalog import LabModel
from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import Model
from umm_engine.model.imu import EncoderModel, ImuModel
from umm_engine.model.params import table1
from umm_engine.sim.settings import TRAVEL_MARGIN, SliderDrive
from umm_engine.sim.simulate import rk4_python


@dataclass(frozen=True)
class EmulatorSettings:
    """How the emulated rig behaves (SI units)."""

    Ts: float = 0.01  #: rig sample period, s
    dt: float = 0.001  #: RK4 step, s
    slider: SliderDrive = field(default_factory=lambda: SliderDrive(mode="stepper"))
    tau_max: float = 3.0  #: pendulum servo torque limit, N m
    end_stop: float = 0.005  #: the rail's hard stops sit this far beyond +-travel, m
    imu: ImuModel = field(default_factory=ImuModel)
    encoders: EncoderModel = field(default_factory=EncoderModel)
    noise: bool = True  #: sensor noise on (bias and quantisation stay)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.slider.mode != "stepper":
            raise ValueError("emulator: the rig's slider is a velocity-mode stepper (SliderDrive(mode='stepper'))")
        if not (self.tau_max > 0 and self.Ts > 0 and 0 < self.dt <= self.Ts):
            raise ValueError("emulator: tau_max, Ts and dt must be > 0, dt <= Ts")
        if not 0 <= self.end_stop < TRAVEL_MARGIN:
            raise ValueError(f"emulator: end_stop = {self.end_stop!r} m: allowed [0, {TRAVEL_MARGIN})")


def plant_of(lab: LabModel | None) -> Model:
    """The emulator's plant: Table 1, or the lab model's physical model (`LabModel.model()`, all its effects)."""
    return Model(table1()) if lab is None else lab.model()


class RigEmulator:
    """The emulated rig, one sample period at a time (see the module docstring)."""

    def __init__(self, x0: np.ndarray, settings: EmulatorSettings | None = None, lab: LabModel | None = None) -> None:
        self.s = settings or EmulatorSettings()
        self.lab = lab
        self.model = plant_of(lab)
        self.x = np.array(x0, dtype=float)
        if self.x.shape != (12,) or not np.all(np.isfinite(self.x)):
            raise ValueError("x0: need 12 finite states")
        self.t = 0.0
        self.rng = np.random.default_rng(self.s.seed) if self.s.noise else None
        self._u = np.zeros(3)  #: acting input [tau_p1, tau_p2, unused] (the stepper imposes p_s)
        self._v = 0.0  #: acting stepper velocity command, m/s
        self._q_ext = np.zeros(6)
        self._n_sub = round(self.s.Ts / self.s.dt)
        self.safe = True  #: in the safe state (until the first valid command)
        self.status = ST_EMULATED | ST_SAFE
        self.f_s = 0.0  #: the slider force the stepper exerted over the last period (mean), N
        self.faults = 0  #: times the emulated rig left its envelope and was reset to rest
        self.at_end_stop = False  #: the slider is against an end stop (after the last advance)
        self.end_stop_hits = 0  #: RK4 steps that ended with the slider pushed back to a stop
        #: the input effects on [tau_p1, tau_p2, v_s_cmd] at the rig's sample rate; the rig starts at rest, commands 0
        self._inputs = None if self.model.effects.inputs.identity else self.model.input_stream(self.s.Ts, np.zeros(3))

    # ------------------------------------------------------------------------------------ sensors
    def accelerations(self) -> np.ndarray:
        """ddq (6,) now, under the acting input."""
        acc = _k.stepper_acceleration(self.x[11], self._v, self.s.slider.tau_v, self.s.slider.a_max)
        dx, _ = self.model.rhs_kinematic(self.t, self.x, self._u, acc)
        return dx[1::2]

    def sample(self, seq: int = 0, epoch: int = 0) -> SensorFrame:
        """The sensors now, as a sensor frame."""
        acc, gyro = self.s.imu.measure(self.x, self.accelerations(), self.rng)
        y = self.model.measure(self.t, self.x)  # the encoders see the sensor effects (the IMU the true motion)
        th1, th2, p_s = self.s.encoders.measure(y[6], y[8], y[10])
        return SensorFrame(
            seq, self.t, th1, th2, p_s, tuple(float(a) for a in acc), tuple(float(g) for g in gyro), self.status, epoch
        )

    # ------------------------------------------------------------------------------------ actuators
    def _shape(self, tau1: float, tau2: float, v: float) -> tuple[float, float, float]:
        """The command as it acts over this period (the model's input effects: gain, lag, delay)."""
        if self._inputs is None:
            return tau1, tau2, v
        a = self._inputs.step(np.array([tau1, tau2, v]))
        return float(a[0]), float(a[1]), float(a[2])

    def advance(self, tau1: float, tau2: float, v_s_cmd: float, safe_after_s: float | None = None) -> None:
        """Integrate one Ts under the command (limited), safe state from `safe_after_s` into the period on.

        safe_after_s = 0: safe for the whole period; None: never.
        """
        s = self.s
        status = ST_EMULATED
        lim = s.tau_max
        if abs(tau1) > lim or abs(tau2) > lim:
            status |= ST_TORQUE_LIMIT
        if abs(v_s_cmd) > s.slider.v_max:
            status |= ST_SPEED_LIMIT
        tau1, tau2 = min(max(tau1, -lim), lim), min(max(tau2, -lim), lim)
        v_s_cmd = min(max(v_s_cmd, -s.slider.v_max), s.slider.v_max)
        n_cmd = self._n_sub if safe_after_s is None else min(self._n_sub, max(0, math.ceil(safe_after_s / s.dt - 1e-9)))
        a1, a2, av = self._shape(tau1, tau2, v_s_cmd)
        f_sum = 0.0
        if n_cmd > 0:
            f_sum += self._integrate(a1, a2, av, n_cmd) * n_cmd
        if n_cmd < self._n_sub:
            f_sum += self._integrate(0.0, 0.0, 0.0, self._n_sub - n_cmd) * (self._n_sub - n_cmd)
            status |= ST_SAFE
        stop = self.model.params.travel + s.end_stop
        self.at_end_stop = abs(self.x[10]) >= stop - 1e-9
        if self.at_end_stop:
            status |= ST_END_STOP
        self.safe = bool(status & ST_SAFE)
        self.status = status
        self.f_s = f_sum / self._n_sub
        self.t += s.Ts
        if not (np.all(np.isfinite(self.x)) and abs(self.x[10]) <= self.model.params.travel + TRAVEL_MARGIN):
            self._fault()

    def _integrate(self, tau1: float, tau2: float, v: float, n: int) -> float:
        """n RK4 steps under the input; near an end stop one step at a time, each followed by the stop."""
        stop = self.model.params.travel + self.s.end_stop
        reach = (abs(self.x[11]) + abs(v)) * n * self.s.dt + 1e-3  # the farthest the slider can get in n steps
        if abs(self.x[10]) + reach < stop:
            return self._integrate_free(tau1, tau2, v, n)
        f = 0.0
        for _ in range(n):
            f += self._integrate_free(tau1, tau2, v, 1)
            x = self.x
            if abs(x[10]) > stop:  # against the stop: it cannot pass, it stops dead (a plastic impact)
                x[10] = math.copysign(stop, x[10])
                if x[11] * x[10] > 0:
                    x[11] = 0.0
                self.end_stop_hits += 1
        return f / n

    def _integrate_free(self, tau1: float, tau2: float, v: float, n: int) -> float:
        self._u[0], self._u[1], self._u[2] = tau1, tau2, 0.0
        self._v = v
        d = self.s.slider
        if self.model.compiled:
            return float(
                _k.rk4(
                    self.x,
                    self._u,
                    self._q_ext,
                    self.model.K_ext,
                    _k.SLIDER_KINEMATIC,
                    v,
                    d.tau_v,
                    d.a_max,
                    self.model.p,
                    self.model.k,
                    self.s.dt,
                    n,
                )
            )
        f = 0.0
        for i in range(n):
            self.x, fi = rk4_python(self.model, self.t + i * self.s.dt, self.x, self._u, self.s.dt, 1, v, d)
            f += fi
        return f / n

    def _fault(self) -> None:
        """Left the envelope (end stop): the rig stops where it is, at rest (a real rig would trip)."""
        self.faults += 1
        x = np.nan_to_num(self.x)
        x[10] = float(np.clip(x[10], -self.model.params.travel, self.model.params.travel))
        x[1::2] = 0.0
        self.x = x
        self._v = 0.0
