"""Excitation signals for model validation (Sec. 2.3): pendulum impulses, a torque multisine, slider moves.

The same kind of excitation as the independent rig data in `shared/data` (its README): minimum-jerk
pick-and-place moves of the slider at a top speed of 0.3 m/s, 50 ms torque impulses alternating between
the pendulums, and a low-level multisine on both pendulum torques to excite every mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Excitation:
    """Settings of a validation experiment; every amplitude in SI units."""

    duration: float = 30.0  #: s
    Ts: float = 0.01  #: sampling period, s
    targets: tuple[float, ...] = (0.0, -0.15, 0.0, 0.12, 0.0, -0.08, 0.05)  #: slider stops, m
    v_max: float = 0.3  #: slider top speed, m/s
    dwell: float = 1.2  #: rest between moves, s
    impulse_period: float = 1.7  #: s between impulses (alternating pendulums)
    impulse_duration: float = 0.05  #: s
    impulse_torque: tuple[float, float] = (0.04, 0.07)  #: range of impulse amplitudes, N m
    multisine_amplitude: float = 0.006  #: per component, N m
    multisine_band: tuple[float, float] = (0.7, 8.5)  #: Hz
    multisine_components: int = 12
    fade_in: float = 1.0  #: the multisine ramps up over this time, s (the record starts at rest)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and 0 < self.duration <= 3600):
            raise ValueError(f"duration = {self.duration!r} s: must be in (0, 3600]")
        if any(abs(p) > 0.295 for p in self.targets):
            raise ValueError(f"targets = {self.targets!r}: every stop must be within the slider travel +-0.295 m")
        if not self.v_max > 0:
            raise ValueError(f"v_max = {self.v_max!r} m/s: must be > 0")


def min_jerk(t: np.ndarray, t0: float, p0: float, p1: float, v_max: float) -> tuple[np.ndarray, float]:
    """Minimum-jerk move p0 -> p1 starting at t0 whose peak speed is v_max; returns (p(t), end time)."""
    T = max(1.875 * abs(p1 - p0) / v_max, 1e-9)  # peak speed of the quintic is 1.875 |dp| / T
    s = np.clip((t - t0) / T, 0.0, 1.0)
    return p0 + (p1 - p0) * (10 * s**3 - 15 * s**4 + 6 * s**5), t0 + T


def generate(exc: Excitation, seed: int = 0) -> dict[str, np.ndarray]:
    """Inputs of one experiment: {'t', 'tau_p1', 'tau_p2', 'p_s'} sampled at Ts (torques held per sample)."""
    rng = np.random.default_rng(seed)
    n = round(exc.duration / exc.Ts)
    t = np.arange(n) * exc.Ts
    # Slider: dwell, move, dwell, ... through the targets, repeating them if the run is long.
    p_s = np.full(n, exc.targets[0])
    t_move, k = exc.dwell, 0
    while t_move < exc.duration:
        p0, p1 = exc.targets[k % len(exc.targets)], exc.targets[(k + 1) % len(exc.targets)]
        seg, t_end = min_jerk(t, t_move, p0, p1, exc.v_max)
        on = t >= t_move
        p_s[on] = seg[on]
        t_move, k = t_end + exc.dwell, k + 1
    # Pendulums: alternating impulses with random amplitude and sign, plus a random-phase multisine.
    tau = np.zeros((n, 2))
    for i, t_imp in enumerate(np.arange(0.5, exc.duration, exc.impulse_period)):
        amp = rng.uniform(*exc.impulse_torque) * rng.choice((-1.0, 1.0))
        on = (t >= t_imp - 1e-9) & (t < t_imp + exc.impulse_duration - 1e-9)
        tau[on, i % 2] += amp
    freqs = np.geomspace(*exc.multisine_band, exc.multisine_components)
    ramp = np.clip(t / exc.fade_in, 0.0, 1.0) if exc.fade_in > 0 else np.ones(n)
    ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
    for j in range(2):
        phases = rng.uniform(0, 2 * np.pi, len(freqs))
        sines = np.sin(2 * np.pi * freqs[:, None] * t[None, :] + phases[:, None]).sum(0)
        tau[:, j] += exc.multisine_amplitude * ramp * sines
    return {"t": t, "tau_p1": tau[:, 0], "tau_p2": tau[:, 1], "p_s": p_s}
