"""Gain schedules over the slider travel (umm_engine/control/schedule.py): designs at the grid, linear blend in between.

The references are independent designs by `umm_engine.control.design` at the same operating points, eigenvalues of
the augmented closed loop (eqs 28-30) computed here, and the definition of linear interpolation.
"""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.control.design import analyze_controller, design
from umm_engine.control.law import AffineLaw
from umm_engine.control.presets import CONTROLLER_NAMES, get_preset
from umm_engine.control.schedule import DEFAULT_POINTS, GainSchedule, build_schedule, locate, operating_points
from umm_engine.control.tuning import apply_tuning
from umm_engine.model import equilibrium as _eq
from umm_engine.model.dynamics import Model
from umm_engine.model.linearize import linearize
from umm_engine.model.params import table1

LAW_FIELDS = ("x_r", "u_r", "r", "Kx", "Kz", "Ke", "u_min", "u_max")
#: mpc-i "ours" with K_fbi raised on the pendulum integrators: found by experiment to be unstable in the middle of
#: the travel only (rho 1.003-1.027 at the central 5 of 9 points, 0.9968 at the ends).
UNSTABLE_CHANGE = {"K_fbi": [20.0, 20.0, 200.0]}


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module")
def ops_lt(model: Model):
    return operating_points(model, "least-tilt")


@pytest.fixture(scope="module")
def ours(model: Model, ops_lt) -> dict[str, GainSchedule]:
    """Every shipped controller's "ours" schedule on the default grid (open loop: its own plumb grid)."""
    return {name: build_schedule(name, model, "ours", ops=ops_lt) for name in CONTROLLER_NAMES}


@pytest.fixture(scope="module")
def ops9(model: Model):
    return operating_points(model, "least-tilt", 9)


def _law_of(design_) -> dict[str, np.ndarray]:
    return {f: getattr(design_.law, f) for f in LAW_FIELDS}


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_law_at_grid_points_is_the_design_there(model: Model, ours: dict[str, GainSchedule], name: str) -> None:
    s = ours[name]
    for i in (0, 7, DEFAULT_POINTS // 2, DEFAULT_POINTS - 1):
        p = float(s.p[i])
        d = design(name, model, p, preset="ours", policy=s.policy)
        got = s.law_at(p)
        for f in LAW_FIELDS:
            np.testing.assert_allclose(got[f], getattr(d.law, f), rtol=1e-12, atol=1e-12, err_msg=f"{name} {f} @ {p}")
        assert s.rho[i] == pytest.approx(d.spectral_radius, rel=1e-12, abs=1e-14)
        assert s.designs[i].p_s_ref == p
        np.testing.assert_array_equal(s.designs[i].equilibrium.x_r, d.equilibrium.x_r)


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_law_between_grid_points_is_the_linear_blend(ours: dict[str, GainSchedule], name: str) -> None:
    s = ours[name]
    rng = np.random.default_rng(5)
    for i in (0, 11, 30, DEFAULT_POINTS - 2):
        lo, hi = float(s.p[i]), float(s.p[i + 1])
        for w in (*rng.uniform(0.0, 1.0, 2), 0.5):
            p = lo + w * (hi - lo)
            w_p = (p - lo) / (hi - lo)
            got = s.law_at(p)
            for f in LAW_FIELDS:
                a, b = getattr(s.designs[i].law, f), getattr(s.designs[i + 1].law, f)
                np.testing.assert_allclose(
                    got[f], (1 - w_p) * a + w_p * b, rtol=1e-12, atol=1e-13, err_msg=f"{name} {f} @ {p}"
                )
    # Continuous across a grid point.
    k = 20
    for f in LAW_FIELDS:
        np.testing.assert_allclose(
            s.law_at(float(s.p[k]) - 1e-12)[f], s.law_at(float(s.p[k]) + 1e-12)[f], rtol=1e-9, atol=1e-9
        )


def test_interpolated_law_is_stable_between_grid_points(model: Model, ours: dict[str, GainSchedule]) -> None:
    """Physics of the grid: the blended law, judged on the exact linearisation half way between two designs,
    still has all augmented closed-loop eigenvalues inside the unit circle (the schedule is fine enough)."""
    for name in ("mpc-i", "mpc-pi", "lqr-i"):
        s = ours[name]
        for i in (2, 24, 40):
            p = float(0.5 * (s.p[i] + s.p[i + 1]))
            eq = _eq.solve(model, p, s.policy)
            lin_Ts = linearize(model, eq.x_r, eq.u_r).discretize(s.Ts)
            law = AffineLaw(**s.law_at(p), Ts=s.Ts)
            assert law.spectral_radius(lin_Ts.A, lin_Ts.B) < 1.0, (name, p)


def test_locate_clamps_and_inverts_the_blend() -> None:
    grid = np.array([-0.3, -0.1, 0.0, 0.25, 0.3])
    assert locate(grid, -1.0) == (0, 0.0)
    assert locate(grid, -0.3) == (0, 0.0)
    assert locate(grid, 0.3) == (3, 1.0)
    assert locate(grid, 7.0) == (3, 1.0)
    for p in np.linspace(-0.3, 0.3, 61)[1:-1]:
        i, w = locate(grid, float(p))
        assert 0 <= i <= len(grid) - 2 and 0.0 <= w <= 1.0
        assert grid[i] <= p <= grid[i + 1]
        assert (1 - w) * grid[i] + w * grid[i + 1] == pytest.approx(p, abs=1e-15)


def test_law_at_clamps_outside_the_travel(ours: dict[str, GainSchedule]) -> None:
    s = ours["mpc-i"]
    for outside, end in ((-1.0, 0), (-s.p[-1] - 1e-6, 0), (0.5, -1), (np.inf, -1)):
        got = s.law_at(float(outside))
        for f in LAW_FIELDS:
            np.testing.assert_array_equal(got[f], getattr(s, f)[end])


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_ours_schedule_is_stable_over_the_travel(model: Model, ours: dict[str, GainSchedule], name: str) -> None:
    s = ours[name]
    assert len(s.p) == DEFAULT_POINTS
    assert s.p[0] == -model.params.travel and s.p[-1] == model.params.travel
    assert np.all(np.diff(s.p) > 0)
    assert s.policy.value == ("plumb" if name in ("open-loop", "mpc-c") else "least-tilt")
    assert np.all(s.rho < 1.0), s.rho
    assert s.stable and s.max_spectral_radius == float(np.max(s.rho)) < 1.0
    assert s.unstable_points() == []
    # The stacked arrays are the per-point laws (shapes as AffineLaw's, one per grid point).
    for f, shape in zip(LAW_FIELDS, ((12,), (3,), (3,), (3, 12), (3, 3), (3, 3), (3,), (3,)), strict=True):
        assert getattr(s, f).shape == (DEFAULT_POINTS, *shape)


PAPER_CASES = [
    (name, preset, policy)
    for name in ("mpc-i", "mpc-pi")
    for preset in ("paper-sim", "paper-exp")
    for policy in ("least-tilt", "paper")
] + [("open-loop", "paper-sim", "plumb"), ("open-loop", "paper-exp", "plumb")]


@pytest.mark.parametrize(("name", "preset", "policy"), PAPER_CASES)
def test_paper_presets_have_the_spectral_radius_the_controllers_module_reports(
    model: Model, name: str, preset: str, policy: str
) -> None:
    s = build_schedule(name, model, preset, policy=policy, points=9)
    report = analyze_controller(name, model, 0.0, preset=preset, policy=policy, travel_points=9)
    assert s.preset == get_preset(name, preset) and s.policy.value == policy
    np.testing.assert_allclose(s.p, [row["p_s_ref"] for row in report["travel"]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(s.rho, [row["spectral_radius"] for row in report["travel"]], rtol=1e-12)
    assert [bool(r < 1) for r in s.rho] == [row["stable"] for row in report["travel"]]
    assert s.max_spectral_radius == pytest.approx(report["travel_max_spectral_radius"], rel=1e-12)


def test_unstable_tuning_reports_its_unstable_points_and_modes(model: Model, ops9) -> None:
    tuned = apply_tuning(get_preset("mpc-i", "ours"), UNSTABLE_CHANGE)
    s = build_schedule("mpc-i", model, tuned, ops=ops9)
    assert not s.stable and s.max_spectral_radius >= 1.0
    # Which points are unstable, judged independently by the controllers module at the same p_s_ref.
    expected = []
    for p in s.p:
        d = design("mpc-i", model, float(p), preset=tuned)
        if d.spectral_radius >= 1.0:
            expected.append((float(p), d))
    assert 0 < len(expected) < len(s.p), "the tuning should be unstable somewhere, not everywhere"
    bad = s.unstable_points()
    assert [b["p_s_ref"] for b in bad] == [p for p, _ in expected]
    for b, (_, d) in zip(bad, expected, strict=True):
        assert b["spectral_radius"] >= 1.0
        assert b["spectral_radius"] == pytest.approx(d.spectral_radius, rel=1e-12)
        modes = b["modes"]
        assert 1 <= len(modes) <= 4
        assert all(m["abs"] >= 1.0 for m in modes)
        # The worst mode is the spectral radius; its modulus is that of an eigenvalue of the closed loop.
        lin_Ts = linearize(model, d.equilibrium.x_r, d.equilibrium.u_r).discretize(d.law.Ts)
        lam = np.linalg.eigvals(d.law.closed_loop(lin_Ts.A, lin_Ts.B))
        assert max(m["abs"] for m in modes) == pytest.approx(b["spectral_radius"], rel=1e-9)
        outside = np.sort(np.abs(lam[(np.abs(lam) >= 1.0) & (lam.imag >= -1e-12)]))[::-1]
        np.testing.assert_allclose(sorted((m["abs"] for m in modes), reverse=True), outside[: len(modes)], rtol=1e-9)
        for m in modes:
            assert np.min(np.abs(lam - complex(m["re"], m["im"]))) < 1e-9
    assert len(s.unstable_points(modes=1)[0]["modes"]) == 1


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_reusing_operating_points_gives_the_fresh_schedule(model: Model, ops9, name: str) -> None:
    fresh = build_schedule(name, model, "ours", points=9)
    reused = build_schedule(name, model, "ours", ops=ops9, points=9)
    assert fresh.policy is reused.policy
    for f in ("p", "rho", *LAW_FIELDS):
        np.testing.assert_array_equal(getattr(fresh, f), getattr(reused, f), err_msg=f"{name} {f}")
    if name in ("open-loop", "mpc-c"):
        assert reused.linear is not ops9.linear  # the least-tilt grid does not apply to the plumb open loop, mpc-c
    else:
        assert reused.linear is ops9.linear
        tuned = build_schedule(
            name, model, apply_tuning(get_preset(name, "ours"), {"u_max": [2.0, 2.0, 8.0]}), ops=ops9
        )
        np.testing.assert_array_equal(tuned.u_max, np.tile([2.0, 2.0, 8.0], (9, 1)))
        np.testing.assert_array_equal(tuned.Kx, fresh.Kx)  # the bounds are no part of the design


@pytest.mark.parametrize("points", [1, 0, 2.5, "9"])
def test_operating_points_needs_an_integer_grid(model: Model, points) -> None:
    with pytest.raises(ValueError, match="points"):
        operating_points(model, "least-tilt", points)


def test_build_schedule_checks_controller_and_policy(model: Model, ops9) -> None:
    with pytest.raises(ValueError, match="controller"):
        build_schedule("pid", model, "ours", ops=ops9)
    with pytest.raises(ValueError, match="policy"):
        build_schedule("open-loop", model, "ours", policy="least-tilt", ops=ops9)
    with pytest.raises(ValueError, match="policy"):
        build_schedule("mpc-i", model, "ours", policy="upright", ops=ops9)
