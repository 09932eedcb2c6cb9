"""Slider reference trajectories: quintic (minimum-jerk) moves with speed and acceleration limits.

The paper's moves are steps (Sec. 4.1), which saturate the slider force and kick the platform. A pick-and-place
move instead follows the quintic p(t) from (p0, v0, a0) to (p1, 0, 0) in time T, the minimum-jerk profile when
v0 = a0 = 0: peak speed 1.875 |d| / T and peak acceleration 5.7735 |d| / T^2, so T is the shortest time that
keeps both within the move's limits.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

#: Peak |v| and |a| of the rest-to-rest minimum-jerk profile per unit distance, in units of 1/T and 1/T^2.
_PEAK_V = 1.875
_PEAK_A = 10.0 / math.sqrt(3.0)
#: Shortest move, s (a sub-millimetre correction still takes a few samples).
MIN_DURATION = 0.05


@dataclass(frozen=True)
class Quintic:
    """p(t0 + s) = sum c_i s^i for 0 <= s <= T; held at p1 after T, at p0 before t0."""

    t0: float  #: start time, s
    T: float  #: duration, s
    p0: float  #: start position, m
    p1: float  #: end position, m (reached at rest)
    c: tuple[float, float, float, float, float, float]  #: polynomial coefficients in s = t - t0

    @property
    def t_end(self) -> float:
        return self.t0 + self.T

    def sample(self, t: float) -> tuple[float, float, float]:
        """(position m, velocity m/s, acceleration m/s^2) at time t."""
        s = min(max(t - self.t0, 0.0), self.T)
        if t >= self.t_end:
            return self.p1, 0.0, 0.0
        c0, c1, c2, c3, c4, c5 = self.c
        p = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
        v = c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))
        a = 2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))
        return p, v, a


def quintic(t0: float, T: float, p0: float, p1: float, v0: float = 0.0, a0: float = 0.0) -> Quintic:
    """The quintic from (p0, v0, a0) at t0 to (p1, 0, 0) at t0 + T."""
    if not (math.isfinite(T) and T > 0):
        raise ValueError(f"T = {T!r} s: must be > 0")
    for name, v in (("t0", t0), ("p0", p0), ("p1", p1), ("v0", v0), ("a0", a0)):
        if not math.isfinite(v):
            raise ValueError(f"{name} = {v!r}: must be a finite number")
    d = p1 - p0
    c3 = (20 * d - (12 * v0) * T - 3 * a0 * T * T) / (2 * T**3)
    c4 = (-30 * d + (16 * v0) * T + 3 * a0 * T * T) / (2 * T**4)
    c5 = (12 * d - (6 * v0) * T - a0 * T * T) / (2 * T**5)
    return Quintic(t0=t0, T=T, p0=p0, p1=p1, c=(p0, v0, a0 / 2, c3, c4, c5))


def move_duration(distance: float, max_speed: float, max_accel: float) -> float:
    """Shortest rest-to-rest minimum-jerk duration over |distance| m within the speed and acceleration limits."""
    if not (max_speed > 0 and max_accel > 0):
        raise ValueError(f"max_speed = {max_speed!r} m/s, max_accel = {max_accel!r} m/s^2: both must be > 0")
    if not math.isfinite(distance):
        raise ValueError(f"distance = {distance!r} m: must be finite (p0 and p1 finite)")
    d = abs(distance)
    return max(MIN_DURATION, _PEAK_V * d / max_speed, math.sqrt(_PEAK_A * d / max_accel))


def plan_move(
    t0: float, p0: float, p1: float, max_speed: float, max_accel: float, v0: float = 0.0, a0: float = 0.0
) -> Quintic:
    """A move from the current reference (p0, v0, a0) to p1 at rest within the limits (rest-to-rest sizing)."""
    return quintic(t0, move_duration(p1 - p0, max_speed, max_accel), p0, p1, v0, a0)


def plan_stop(t0: float, p0: float, v0: float, a0: float, max_accel: float, lo: float, hi: float) -> Quintic:
    """A smooth stop from a moving reference: come to rest v0 T / 2 further on (T = 2 |v0| / max_accel).

    Near the end of [lo, hi] the stop ends there instead, with the gentlest duration whose curve neither leaves
    [lo, hi] nor reverses (decelerating harder than max_accel rather than leaving the travel).
    """
    if not (math.isfinite(max_accel) and max_accel > 0):
        raise ValueError(f"max_accel = {max_accel!r} m/s^2: must be > 0")
    T = max(MIN_DURATION * 4, 2.0 * abs(v0) / max_accel)
    p1 = p0 + v0 * T / 2.0
    if lo <= p1 <= hi or v0 == 0.0:
        return quintic(t0, T, p0, min(max(p1, lo), hi), v0, a0)
    p1 = min(max(p1, lo), hi)
    base = max(abs(p1 - p0), 1e-6) / abs(v0)
    best = None
    candidates = np.unique(np.concatenate([np.linspace(0.2, 2.5, 47) * base, np.geomspace(0.002, 2.0, 80)]))
    for T in candidates[::-1]:  # gentlest (longest) first
        q = quintic(t0, float(T), p0, p1, v0, a0)
        if _monotone(q, v0):  # p runs from p0 to p1 without turning back, so it stays inside [lo, hi]
            return q
        best = q
    return best


def _monotone(q: Quintic, direction: float) -> bool:
    """The velocity keeps the sign of `direction` on (0, T): checked at the velocity's real roots, exactly."""
    c = q.c
    dv = np.array([5 * c[5], 4 * c[4], 3 * c[3], 2 * c[2], c[1]])  # highest power first
    roots = np.roots(dv) if np.any(dv[:-1]) else np.array([])
    cuts = sorted(r.real for r in roots if abs(r.imag) < 1e-9 and 0.0 < r.real < q.T)
    points = [0.0, *cuts, q.T]
    for a, b in itertools.pairwise(points):
        s = 0.5 * (a + b)
        v = q.sample(q.t0 + s)[1]
        if v * direction < 0:
            return False
    return True


@dataclass(frozen=True)
class Shaped:
    """A move through an input shaper: sum_i A_i q(t - t_i), the quintic convolved with the shaper's impulses.

    With amplitudes summing to 1 it runs from q.p0 to q.p1, arriving times[-1] later than q; its speed and
    acceleration stay within q's limits (a convex combination of delayed copies).
    """

    q: Quintic
    times: tuple[float, ...]  #: impulse times, s (times[0] = 0)
    amplitudes: tuple[float, ...]  #: impulse amplitudes (sum 1)

    @property
    def t0(self) -> float:
        return self.q.t0

    @property
    def T(self) -> float:
        return self.q.T + self.times[-1]

    @property
    def t_end(self) -> float:
        return self.q.t_end + self.times[-1]

    @property
    def p0(self) -> float:
        return self.q.p0

    @property
    def p1(self) -> float:
        return self.q.p1

    def sample(self, t: float) -> tuple[float, float, float]:
        """(position m, velocity m/s, acceleration m/s^2) at time t."""
        p = v = a = 0.0
        for ti, ai in zip(self.times, self.amplitudes, strict=True):
            pi, vi, acc = self.q.sample(t - ti)
            p += ai * pi
            v += ai * vi
            a += ai * acc
        return p, v, a


def shape_steps(
    moves: tuple[tuple[float, float], ...], times: tuple[float, ...], amplitudes: tuple[float, ...]
) -> tuple[tuple[float, float], ...]:
    """Step references (time s, target m) through an input shaper: each step becomes a staircase of
    len(times) steps of amplitudes[i] of its height at t + times[i] (staircases of close steps superpose).
    A level within 1e-12 m of a target is that target, so a staircase ends exactly where its step did."""
    if not moves:
        return moves
    events: list[tuple[float, float]] = []
    for (t, target), (_, prev) in zip(moves[1:], moves[:-1], strict=True):
        events.extend((t + ti, ai * (target - prev)) for ti, ai in zip(times, amplitudes, strict=True))
    events.sort(key=lambda e: e[0])
    targets = {float(p) for _, p in moves}
    out = [moves[0]]
    level = float(moves[0][1])
    for t, delta in events:
        level += delta
        snap = min(targets, key=lambda p: abs(p - level))
        level = snap if abs(snap - level) <= 1e-12 else level
        if out[-1][0] == t:
            out[-1] = (t, level)
        else:
            out.append((t, level))
    return tuple(out)
