"""What a closed-loop run is set up with: the slider drive (force or stepper) and its one force-to-velocity law,
the sampling and noise settings, torque pulse disturbances, the travel margin and the divergence error."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from umm_engine.model.dynamics import Model


@dataclass(frozen=True)
class Pulse:
    """A rectangular torque pulse on one pendulum (the paper's input pulse disturbances)."""

    t_start: float  #: s
    duration: float  #: s
    torque: float  #: N m
    pendulum: int  #: 1 or 2

    def __post_init__(self) -> None:
        if self.pendulum not in (1, 2):
            raise ValueError(f"pendulum = {self.pendulum!r}: allowed 1 or 2")
        if not self.duration > 0:
            raise ValueError(f"duration = {self.duration!r} s: must be > 0")


@dataclass(frozen=True)
class SliderDrive:
    """How the slider is driven: by the force f_s (eq 10) or as on the rig, a velocity-mode stepper.

    In stepper mode the controller's force command is turned into the velocity the model slider would
    reach over one sample, v_s_cmd = a dp_s + (1 - a) f_s / c with c = B_s + mu_fs m_s g and
    a = exp(-c Ts / m_s) (V(s)/F(s) = 1/(m_s s + c), the note on eq 11), limited to v_max; the stepper
    tracks v_s_cmd with time constant tau_v and acceleration limit a_max, and the force it exerts is the
    reaction of the imposed motion.
    """

    mode: str = "force"  #: "force" or "stepper"
    tau_v: float = 0.01  #: stepper velocity time constant, s
    a_max: float = 5.0  #: stepper acceleration limit, m/s^2
    v_max: float = 0.3  #: stepper speed limit, m/s (the rig's top speed, Sec. 4.2)

    def __post_init__(self) -> None:
        if self.mode not in ("force", "stepper"):
            raise ValueError(f"slider mode = {self.mode!r}: allowed 'force', 'stepper'")
        for name in ("tau_v", "a_max", "v_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"slider {name} = {getattr(self, name)!r}: must be > 0")


#: Default measurement-noise standard deviations per state (12,): encoders fine, platform estimate coarser.
DEFAULT_NOISE_STD = (2e-5, 2e-4, 2e-5, 2e-4, 2e-5, 2e-4, 5e-5, 5e-3, 5e-5, 5e-3, 1e-5, 1e-3)


@dataclass(frozen=True)
class SimSettings:
    """Integration and sampling settings of a closed-loop run."""

    duration: float = 10.0  #: s
    Ts: float = 0.01  #: controller sampling period, s
    dt: float = 0.001  #: plant RK4 step, s (at most 1 ms; Ts must be a multiple)
    slider: SliderDrive = field(default_factory=SliderDrive)
    noise_scale: float = 0.0  #: multiplies DEFAULT_NOISE_STD; 0 = noise off
    seed: int = 0  #: noise seed
    anti_windup: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.dt <= 0.001 + 1e-12):
            raise ValueError(f"dt = {self.dt!r} s: must be in (0, 0.001]")
        if not self.Ts > 0 or abs(self.Ts / self.dt - round(self.Ts / self.dt)) > 1e-9:
            raise ValueError(f"Ts = {self.Ts!r} s: must be a positive multiple of dt = {self.dt} s")
        if not (math.isfinite(self.duration) and 0 < self.duration <= 3600):
            raise ValueError(f"duration = {self.duration!r} s: must be in (0, 3600]")
        if not self.noise_scale >= 0:
            raise ValueError(f"noise_scale = {self.noise_scale!r}: must be >= 0")

    @property
    def n_samples(self) -> int:
        return round(self.duration / self.Ts)

    @property
    def substeps(self) -> int:
        return round(self.Ts / self.dt)


class SimulationDiverged(RuntimeError):
    """The plant left the physical envelope (non-finite state, or the slider past its travel).

    Seen with unstable gain sets run with force=True: saturation keeps the inputs bounded, so the
    symptom is usually the slider running off its rail rather than a numerical blow-up.
    """


#: How far past |p_s| = travel the slider may go before a run is stopped, m (the rail's end stops).
TRAVEL_MARGIN = 0.01


def stepper_coefficients(model: Model, Ts: float) -> tuple[float, float]:
    """(a, b) of the stepper command v_s_cmd = a dp_s + b f_s: the velocity the force-driven slider of eq 10
    reaches after one Ts under f_s, a = exp(-c Ts / m_s), b = (1 - a) / c, c = B_s + mu_fs m_s g (MODEL.md, the
    note on eq 11). The one force-to-velocity law: the simulator, the live estimator and the Zenoh rig use it."""
    c = model.params.slider_drag
    a = math.exp(-c * Ts / model.params.m_s)
    return a, (1.0 - a) / c


def stepper_velocity(f_s: float, dp_s: float, model: Model, Ts: float, v_max: float) -> float:
    """The stepper velocity command for the slider force f_s at slider speed dp_s, limited to +-v_max, m/s."""
    a, b = stepper_coefficients(model, Ts)
    return min(max(a * dp_s + b * f_s, -v_max), v_max)
