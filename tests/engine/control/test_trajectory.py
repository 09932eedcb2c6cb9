"""Slider reference trajectories (control/trajectory.py): boundary conditions, limits, shape, derivatives, stops.

Every expectation is derived here from the definition of the move (a quintic from (p0, v0, a0) to (p1, 0, 0)) or
from calculus (numeric derivatives), never from numbers the module prints.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.control.trajectory import MIN_DURATION, Quintic, move_duration, plan_move, plan_stop, quintic

TRAVEL = 0.295  #: the rig's slider travel, m (Table 1 / Fig. 4)


def _samples(q: Quintic, n: int = 20001, t_from: float | None = None, t_to: float | None = None) -> np.ndarray:
    """(n, 4): t, p, v, a sampled by `Quintic.sample` on a uniform grid over [t_from, t_to] (default the move)."""
    t = np.linspace(q.t0 if t_from is None else t_from, q.t_end if t_to is None else t_to, n)
    return np.array([(ti, *q.sample(float(ti))) for ti in t])


def _poly(q: Quintic, s: float) -> tuple[float, float, float]:
    """p, v, a of the polynomial itself at s = t - t0 (also at s = T, where `sample` returns the held end)."""
    c = np.asarray(q.c)
    dc = np.polynomial.polynomial.polyder(c)
    ddc = np.polynomial.polynomial.polyder(c, 2)
    pv = np.polynomial.polynomial.polyval
    return float(pv(s, c)), float(pv(s, dc)), float(pv(s, ddc))


# (t0, T, p0, p1, v0, a0): rest-to-rest, moving starts, accelerating starts, a zero-distance move with speed.
BOUNDARY_CASES = [
    (0.0, 1.2, 0.0, 0.15, 0.0, 0.0),
    (3.7, 0.8, 0.1, -0.2, 0.2, -0.5),
    (-1.0, 2.0, -0.29, 0.29, -0.1, 1.5),
    (10.0, 0.3, 0.05, 0.05, 0.3, 0.0),
    (0.5, 0.05, 0.0, 1e-4, 0.0, 2.0),
]


@pytest.mark.parametrize(("t0", "T", "p0", "p1", "v0", "a0"), BOUNDARY_CASES)
def test_quintic_meets_its_boundary_conditions(t0: float, T: float, p0: float, p1: float, v0: float, a0: float) -> None:
    q = quintic(t0, T, p0, p1, v0, a0)
    assert (q.t0, q.T, q.p0, q.p1, q.t_end) == (t0, T, p0, p1, t0 + T)
    scale = max(1.0, abs(p1 - p0) / T**2, abs(v0) / T, abs(a0))
    # Start: the sampled state is (p0, v0, a0) exactly (s = 0).
    np.testing.assert_allclose(q.sample(t0), (p0, v0, a0), rtol=0, atol=1e-15)
    # End: the polynomial itself reaches (p1, 0, 0) at s = T ...
    np.testing.assert_allclose(_poly(q, T), (p1, 0.0, 0.0), rtol=0, atol=1e-11 * scale)
    # ... so sampling just before the end is continuous with the held end state.
    np.testing.assert_allclose(q.sample(q.t_end - 1e-9), (p1, 0.0, 0.0), rtol=0, atol=1e-7 * scale)
    assert q.sample(q.t_end) == (p1, 0.0, 0.0)
    assert q.sample(q.t_end + 5.0) == (p1, 0.0, 0.0)
    # Before the start the sample is the start state (position held at p0).
    assert q.sample(t0 - 1.0)[0] == p0


@pytest.mark.parametrize(("t0", "T", "p0", "p1", "v0", "a0"), BOUNDARY_CASES)
def test_velocity_and_acceleration_are_the_derivatives_of_position(
    t0: float, T: float, p0: float, p1: float, v0: float, a0: float
) -> None:
    q = quintic(t0, T, p0, p1, v0, a0)
    S = _samples(q, 40001, t0, q.t_end - 1e-12)
    t, p, v, a = S.T
    h = t[1] - t[0]
    # Central differences on the interior: error h^2/6 |p'''| <= h^2/6 * (peak jerk), far below the tolerances.
    dv = (p[2:] - p[:-2]) / (2 * h)
    da = (v[2:] - v[:-2]) / (2 * h)
    jerk = np.max(np.abs(np.diff(a))) / h
    np.testing.assert_allclose(dv, v[1:-1], rtol=0, atol=1e-6 * max(np.max(np.abs(v)), 1e-3) + jerk * h**2)
    np.testing.assert_allclose(da, a[1:-1], rtol=0, atol=1e-6 * max(np.max(np.abs(a)), 1e-3) + jerk * h)


# (distance, max_speed, max_accel): both limits nearly together, speed-limited, acceleration-limited, slow and
# gentle backwards, and a sub-millimetre correction (MIN_DURATION).
LIMIT_CASES = [
    (0.15, 0.3, 1.0),
    (0.5, 0.3, 5.0),
    (0.02, 0.3, 0.1),
    (-0.3, 0.1, 0.2),
    (-0.59, 0.3, 1.0),
    (1e-5, 0.3, 1.0),
]


@pytest.mark.parametrize(("d", "v_max", "a_max"), LIMIT_CASES)
def test_rest_to_rest_move_respects_limits_and_is_the_shortest(d: float, v_max: float, a_max: float) -> None:
    q = plan_move(2.0, 0.1, 0.1 + d, v_max, a_max)
    assert q.T == move_duration(d, v_max, a_max)
    S = _samples(q)
    peak_v, peak_a = np.max(np.abs(S[:, 2])), np.max(np.abs(S[:, 3]))
    assert peak_v <= v_max * (1 + 1e-9), (peak_v, v_max)
    assert peak_a <= a_max * (1 + 1e-9), (peak_a, a_max)
    if q.T > MIN_DURATION:
        # One limit is active (the dense grid resolves the acceleration peak to ~1e-9) ...
        assert max(peak_v / v_max, peak_a / a_max) >= 1 - 1e-6, (peak_v / v_max, peak_a / a_max)
        # ... so any shorter minimum-jerk move over the same distance breaks a limit.
        faster = _samples(quintic(2.0, q.T * (1 - 1e-3), 0.1, 0.1 + d))
        assert (np.max(np.abs(faster[:, 2])) > v_max) or (np.max(np.abs(faster[:, 3])) > a_max)
    else:
        assert q.T == MIN_DURATION
        assert peak_v < v_max and peak_a < a_max


@pytest.mark.parametrize(("d", "v_max", "a_max"), LIMIT_CASES)
def test_rest_to_rest_move_is_monotone(d: float, v_max: float, a_max: float) -> None:
    p0 = -0.05
    q = plan_move(0.0, p0, p0 + d, v_max, a_max)
    S = _samples(q)
    sign = math.copysign(1.0, d)
    assert np.all(sign * np.diff(S[:, 1]) >= -1e-15)  # position never goes back
    assert np.all(sign * S[:, 2] >= -1e-15)  # velocity never changes sign
    assert np.min(S[:, 1]) >= min(p0, p0 + d) - 1e-15 and np.max(S[:, 1]) <= max(p0, p0 + d) + 1e-15
    # Minimum-jerk symmetry: half way in time is half way in distance, at peak speed, with zero acceleration.
    p_mid, v_mid, a_mid = q.sample(q.t0 + q.T / 2)
    assert p_mid == pytest.approx(p0 + d / 2, abs=1e-15)
    assert abs(v_mid) == pytest.approx(np.max(np.abs(S[:, 2])), rel=1e-12)
    assert a_mid == pytest.approx(0.0, abs=1e-9 * max(1.0, abs(d) / q.T**2))


# (p0, v0, a0, max_accel) inside the travel, where the stop point p0 + v0 T / 2 needs no clamping.
STOP_CASES = [
    (0.0, 0.3, 0.0, 1.0),
    (0.1, -0.2, 0.5, 1.0),
    (-0.2, 0.0, 0.0, 1.0),
    (0.0, 0.3, 1.0, 1.0),
    (0.05, -0.3, -1.0, 2.0),
    (-0.1, 0.15, -0.4, 0.5),
]


@pytest.mark.parametrize(("p0", "v0", "a0", "a_max"), STOP_CASES)
def test_plan_stop_comes_to_rest_within_travel(p0: float, v0: float, a0: float, a_max: float) -> None:
    t0 = 4.2
    q = plan_stop(t0, p0, v0, a0, a_max, -TRAVEL, TRAVEL)
    np.testing.assert_allclose(q.sample(t0), (p0, v0, a0), rtol=0, atol=1e-15)  # continuous with the move
    np.testing.assert_allclose(_poly(q, q.T), (q.p1, 0.0, 0.0), rtol=0, atol=1e-11)  # at rest at the end
    assert q.sample(q.t_end + 1.0) == (q.p1, 0.0, 0.0)
    S = _samples(q)
    assert np.all(np.abs(S[:, 1]) <= TRAVEL)
    # It stops ahead, not behind: the travel after t0 has the sign of v0 (never reverses).
    if v0 != 0.0:
        assert np.all(math.copysign(1.0, v0) * S[:, 2] >= -1e-12)
        assert math.copysign(1.0, v0) * (q.p1 - p0) > 0
    if a0 == 0.0:
        # From constant speed the deceleration peaks at 3/4 of the limit (a quintic with d = v0 T / 2).
        assert np.max(np.abs(S[:, 3])) <= a_max * (1 + 1e-9)


@pytest.mark.parametrize("a_max", [0.5, 1.0])
def test_plan_stop_stays_within_travel_when_cancelling_a_move_to_the_end(a_max: float) -> None:
    # Cancel a feasible move to the end of travel at every sample: the stop must stay inside [lo, hi].
    move = plan_move(0.0, 0.0, TRAVEL, 0.3, a_max)
    worst = -math.inf
    for tc in np.arange(0.0, move.T, 0.01):
        p, v, a = move.sample(float(tc))
        stop = plan_stop(float(tc), p, v, a, a_max, -TRAVEL, TRAVEL)
        S = _samples(stop, 2001)
        worst = max(worst, float(np.max(S[:, 1])))
        assert stop.sample(stop.t_end) == (stop.p1, 0.0, 0.0)
    assert worst <= TRAVEL + 1e-12, f"the stop reference reaches {worst:.6f} m > hi = {TRAVEL} m"


@pytest.mark.parametrize("T", [0.0, -1.0, math.nan, math.inf])
def test_quintic_rejects_a_bad_duration(T: float) -> None:
    with pytest.raises(ValueError, match=r"^T = "):
        quintic(0.0, T, 0.0, 0.1)


@pytest.mark.parametrize(
    ("v_max", "a_max", "field"),
    [
        (0.0, 1.0, "max_speed"),
        (-0.3, 1.0, "max_speed"),
        (math.nan, 1.0, "max_speed"),
        (0.3, 0.0, "max_accel"),
        (0.3, -1.0, "max_accel"),
        (0.3, math.nan, "max_accel"),
    ],
)
def test_move_limits_must_be_positive(v_max: float, a_max: float, field: str) -> None:
    for call in (lambda: move_duration(0.1, v_max, a_max), lambda: plan_move(0.0, 0.0, 0.1, v_max, a_max)):
        with pytest.raises(ValueError, match=field) as info:
            call()
        assert repr(v_max if field == "max_speed" else a_max) in str(info.value)


@pytest.mark.parametrize("field", ["p0", "p1", "v0", "a0"])
def test_plan_move_rejects_non_finite_states(field: str) -> None:
    args = {"p0": 0.0, "p1": 0.1, "v0": 0.0, "a0": 0.0, field: math.nan}
    with pytest.raises(ValueError, match=field):
        plan_move(0.0, args["p0"], args["p1"], 0.3, 1.0, args["v0"], args["a0"])


@pytest.mark.parametrize("a_max", [0.0, -1.0])
def test_plan_stop_rejects_a_bad_max_accel(a_max: float) -> None:
    with pytest.raises(ValueError, match="max_accel"):
        plan_stop(0.0, 0.0, 0.2, 0.0, a_max, -TRAVEL, TRAVEL)


def test_shaped_steps_are_staircases_ending_on_the_targets() -> None:
    from umm_engine.control.trajectory import shape_steps

    moves = ((0.0, 0.0), (0.5, -0.15), (3.0, 0.1))
    out = shape_steps(moves, (0.0, 0.35), (0.6, 0.4))
    assert out[0] == (0.0, 0.0)
    assert [t for t, _ in out] == [0.0, 0.5, 0.85, 3.0, 3.35]
    assert out[1][1] == pytest.approx(0.6 * -0.15, abs=1e-15)
    assert out[2][1] == -0.15 and out[4][1] == 0.1  # exactly the targets
    assert out[3][1] == pytest.approx(-0.15 + 0.6 * 0.25, abs=1e-15)
    # steps closer than the shaper's length superpose: the sum of the staircases
    close = shape_steps(((0.0, 0.0), (1.0, 0.1), (1.2, 0.2)), (0.0, 0.5), (0.5, 0.5))
    want = ((0.0, 0.0), (1.0, 0.05), (1.2, 0.1), (1.5, 0.15), (1.7, 0.2))
    assert np.allclose(np.array(close), np.array(want), rtol=0, atol=1e-15)
    assert shape_steps(moves, (0.0,), (1.0,)) == moves
