"""The bridge guards the machine, whatever it is told: soft limits applied before every `backend.apply`.

- Torques: clamped to +-tau_max (the rig's servos, 3 N m); stepper velocity to +-v_max (0.3 m/s).
- End stops: the stepper velocity towards an end is limited so that the slider can always stop before the
  soft limit travel - margin: from the measured p_s, the distance d left to that limit, and a planned
  deceleration `decel` below the stepper's a_max, v <= decel (-T + sqrt(T^2 + 2 d / decel)), the speed whose
  braking distance v^2 / (2 decel) plus the distance covered during the reaction time T (one period of
  command hold plus the stepper's velocity lag) is d. At or beyond the soft limit only motion
  away from the end is allowed.
- Envelope: a pendulum angle outside +-theta_max trips the guard: the rig is held in its safe state (torques
  0, stepper velocity 0) with the reason, until every angle is back within theta_max - hysteresis for
  `hold_s`; each trip is counted and the last reason kept.

Pure (no Zenoh, no I/O), for both backends; the bridge reports `status()`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from hardware_bridge import protocol as P


@dataclass(frozen=True)
class GuardSettings:
    """The rig's limits as the guard enforces them (SI units). Defaults: the lab rig (Table 1, the stepper of
    `umm_engine.sim.simulate.SliderDrive(mode="stepper")`, the pendulum servos of the emulator)."""

    tau_max: float = 3.0  #: pendulum torque limit, N m
    v_max: float = 0.3  #: stepper speed limit, m/s
    travel: float = 0.295  #: |p_s| of the rail's ends (Table 1 `travel`), m
    margin: float = 0.005  #: the slider stops at least this short of `travel`, m
    decel: float = 4.0  #: planned deceleration, m/s^2 (80 % of the stepper's a_max, 5 m/s^2)
    #: reaction time, s: a command is held one period (10 ms), and the stepper tracks it with a 10 ms time
    #: constant (to within 5 % after three): 10 + 30 ms. With 20 ms the emulated slider crept 0.4 mm past the
    #: soft limit, with 40 ms 0.01 mm (one encoder count)
    reaction_s: float = 0.04
    theta_max: float = 2.5  #: pendulum envelope |theta_p1|, |theta_p2| <= theta_max, rad
    hysteresis: float = 0.1  #: back inside means |theta| <= theta_max - hysteresis, rad
    hold_s: float = 1.0  #: stay tripped this long after the angles are back inside, s

    def __post_init__(self) -> None:
        for name in ("tau_max", "v_max", "travel", "decel", "theta_max"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"guard {name} = {getattr(self, name)!r}: must be finite and > 0")
        for name in ("margin", "reaction_s", "hysteresis", "hold_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"guard {name} = {getattr(self, name)!r}: must be finite and >= 0")
        if self.margin >= self.travel:
            raise ValueError(f"guard margin = {self.margin} m: must be below the travel {self.travel} m")
        if self.hysteresis >= self.theta_max:
            raise ValueError(f"guard hysteresis = {self.hysteresis} rad: must be below theta_max {self.theta_max}")

    @property
    def soft_limit(self) -> float:
        """|p_s| the stepper is never driven past, m."""
        return self.travel - self.margin


def stopping_speed(d: float, decel: float, reaction_s: float) -> float:
    """The highest speed (m/s) from which the slider stops within `d` m: v T + v^2 / (2 decel) = d."""
    if d <= 0.0:
        return 0.0
    T = reaction_s
    return decel * (math.sqrt(T * T + 2.0 * d / decel) - T)


class Guard:
    """Soft limits and the envelope trip (module docstring). One per bridge; called from the bridge loop."""

    def __init__(self, settings: GuardSettings | None = None) -> None:
        self.s = settings or GuardSettings()
        self.tripped: str | None = None  #: why the rig is held safe now, or None
        self.trips = 0
        self.last_trip: str | None = None
        self.last_trip_unix: float | None = None
        self._inside_since: float | None = None
        self.clamps = {"torque": 0, "speed": 0, "end_stop": 0}  #: cycles a command was limited, by limit

    def envelope(self, frame: P.SensorFrame, now: float | None = None) -> str | None:
        """The reason the rig must be held safe this cycle (angles outside the envelope, or the hold after), or
        None. `now`: a monotonic clock, s (time.monotonic() by default)."""
        s = self.s
        now = time.monotonic() if now is None else now
        for name, th in (("theta_p1", frame.theta_p1), ("theta_p2", frame.theta_p2)):
            if not abs(th) <= s.theta_max:  # NaN trips too
                reason = f"{name} = {th:.3f} rad outside +-{s.theta_max:g} rad"
                if self.tripped is None:
                    self.trips += 1
                    self.last_trip, self.last_trip_unix = reason, time.time()
                self.tripped = reason if self.tripped is None else self.tripped
                self._inside_since = None
                return self.tripped
        if self.tripped is None:
            return None
        back = max(abs(frame.theta_p1), abs(frame.theta_p2)) <= s.theta_max - s.hysteresis
        if not back:
            self._inside_since = None
        elif self._inside_since is None:
            self._inside_since = now
        if back and now - self._inside_since >= s.hold_s:
            self.tripped, self._inside_since = None, None
        return self.tripped

    def limit(self, tau_p1: float, tau_p2: float, v_s_cmd: float, p_s: float) -> tuple[float, float, float]:
        """The command within the rig's limits at the measured slider position p_s (m)."""
        s = self.s
        if abs(tau_p1) > s.tau_max or abs(tau_p2) > s.tau_max:
            self.clamps["torque"] += 1
            tau_p1 = min(max(tau_p1, -s.tau_max), s.tau_max)
            tau_p2 = min(max(tau_p2, -s.tau_max), s.tau_max)
        if abs(v_s_cmd) > s.v_max:
            self.clamps["speed"] += 1
            v_s_cmd = math.copysign(s.v_max, v_s_cmd)
        if v_s_cmd != 0.0:
            d = s.soft_limit - p_s if v_s_cmd > 0 else s.soft_limit + p_s  # distance left towards the end it heads to
            v_ok = stopping_speed(d, s.decel, s.reaction_s)
            if abs(v_s_cmd) > v_ok:
                self.clamps["end_stop"] += 1
                v_s_cmd = math.copysign(v_ok, v_s_cmd)
        return tau_p1, tau_p2, v_s_cmd

    def status(self) -> dict[str, object]:
        s = self.s
        return {
            "tripped": self.tripped,
            "trips": self.trips,
            "last_trip": self.last_trip,
            "last_trip_unix": self.last_trip_unix,
            "clamps": dict(self.clamps),
            "limits": {
                "tau_max": s.tau_max,
                "v_max": s.v_max,
                "soft_limit_m": s.soft_limit,
                "decel_m_s2": s.decel,
                "theta_max": s.theta_max,
            },
        }
