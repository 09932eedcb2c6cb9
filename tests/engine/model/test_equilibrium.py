"""Static equilibria (eqs 15-20) on the exact nonlinear model (umm_engine/model/equilibrium.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import fsolve

from umm_engine.model.dynamics import Model
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.equilibrium import EquilibriumError, Policy, paper_theta, solve
from umm_engine.model.params import table1

POLICIES = [Policy.PAPER, Policy.LEAST_TILT, Policy.PLUMB]
GRID = np.linspace(-0.295, 0.295, 21)


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module")
def solutions(model: Model) -> dict:
    return {(pol, float(p)): solve(model, float(p), pol) for pol in POLICIES for p in GRID}


@pytest.fixture(scope="module")
def least_tilt_limit(model: Model) -> float:
    """|p_s_ref| up to which both pendulums at <= 60 deg carry the slider's moment alone (~0.026 m)."""
    P = model.params
    return math.sin(math.radians(60.0)) * (P.m_p[0] + P.m_p[1]) * abs(P.r_pc0[1]) / P.m_s


@pytest.mark.parametrize("policy", POLICIES)
def test_static_balance_on_grid(model: Model, solutions: dict, policy: Policy) -> None:
    for p_s_ref in GRID:
        e = solutions[(policy, float(p_s_ref))]
        q, dq = e.x_r[0::2], e.x_r[1::2]
        assert np.all(dq == 0.0)
        assert q[5] == p_s_ref and q[3] == q[4]
        force = model.static_force(q)
        assert np.max(np.abs(force[:3])) < 1e-9, f"{policy} p_s_ref={p_s_ref}: rows 1-3 {force[:3]}"
        np.testing.assert_allclose(e.u_r, force[3:], rtol=1e-12, atol=1e-14)  # u_r = rows 4-6
        assert e.residual < 1e-9 and e.residual == pytest.approx(np.max(np.abs(force[:3])), abs=1e-15)
        np.testing.assert_array_equal(e.r, [q[3], q[4], p_s_ref])
        # at rest with u = u_r, nothing moves
        dx = model.rhs(0.0, e.x_r, e.u_r)
        assert np.max(np.abs(dx)) < 1e-9, f"{policy} p_s_ref={p_s_ref}: rhs {dx}"


@pytest.mark.parametrize("policy", POLICIES)
def test_alpha_row_matches_eq16(solutions: dict, policy: Policy) -> None:
    """Independent of the solver: the alpha row linearised (eq 16, printed numbers) predicts alpha_r;
    the exact solution differs by small-angle terms only (alpha_r <= 0.04 rad)."""
    for p_s_ref in GRID:
        e = solutions[(policy, float(p_s_ref))]
        th = e.theta_r
        predicted = (20.8070 * p_s_ref - 0.6278 * math.sin(th)) / (143.4675 + 0.6278 * math.cos(th))
        assert e.alpha_r == pytest.approx(predicted, rel=2e-3, abs=1e-9)


def test_symmetric_rig_has_no_heave_or_yaw_tilt(solutions: dict) -> None:
    """Nothing pushes along Z or about Y at rest (identical pendulums at +-x, slider on the centre line)."""
    for e in solutions.values():
        assert abs(e.x_r[0]) < 1e-12 and abs(e.x_r[4]) < 1e-12


def test_paper_policy_reproduces_printed_reference(model: Model) -> None:
    e = solve(model, -0.15, "paper")
    assert round(math.degrees(e.theta_r), 2) == -30.45
    P = model.params
    # the paper's formula: the slider's *mass* where its weight belongs (MODEL.md)
    want = math.asin(-P.m_s * -0.15 / ((P.m_p[0] + P.m_p[1]) * P.r_pc0[1] * P.g))
    assert e.theta_r == pytest.approx(want, rel=1e-14)
    assert paper_theta(model, -0.15) == pytest.approx(want, rel=1e-14)
    assert e.dimensionally_consistent is False
    assert e.as_dict()["dimensionally_consistent"] is False


def test_paper_formula_without_solution_raises(model: Model) -> None:
    light = Model(table1().replace(m_p=(0.3, 0.3)))
    with pytest.raises(EquilibriumError, match="no solution"):
        solve(light, -0.29, "paper")
    solve(light, -0.29, "least-tilt")  # the consistent policy still has one


def test_plumb_policy_needs_no_pendulum_torque(solutions: dict) -> None:
    for p_s_ref in GRID:
        e = solutions[(Policy.PLUMB, float(p_s_ref))]
        assert np.max(np.abs(e.u_r[:2])) < 1e-12
        assert e.theta_r == pytest.approx(-e.alpha_r, abs=1e-15)  # hanging plumb: alpha + theta = 0
        assert e.dimensionally_consistent


def test_least_tilt_tilts_no_more_than_plumb(solutions: dict, least_tilt_limit: float) -> None:
    for p_s_ref in GRID:
        lt = solutions[(Policy.LEAST_TILT, float(p_s_ref))]
        pl = solutions[(Policy.PLUMB, float(p_s_ref))]
        assert abs(lt.alpha_r) <= abs(pl.alpha_r) + 1e-15
        assert abs(lt.theta_r) <= math.radians(60.0) + 1e-12
        if abs(p_s_ref) > least_tilt_limit:
            assert abs(lt.alpha_r) < abs(pl.alpha_r)  # strictly: the pendulums help
            assert abs(lt.theta_r) == pytest.approx(math.radians(60.0), abs=1e-12)  # at their limit


def test_least_tilt_is_level_for_small_slider_offsets(model: Model, least_tilt_limit: float) -> None:
    assert 0.02 < least_tilt_limit < 0.03
    for p_s_ref in np.linspace(-0.99 * least_tilt_limit, 0.99 * least_tilt_limit, 11):
        e = solve(model, float(p_s_ref), "least-tilt")
        assert abs(e.alpha_r) < 1e-12
        # the pendulums alone balance the slider: g (2 m_p y_pc0 sin theta + m_s p_s_ref) = 0
        P = model.params
        assert (P.m_p[0] + P.m_p[1]) * P.r_pc0[1] * math.sin(e.theta_r) + P.m_s * p_s_ref == pytest.approx(
            0.0, abs=1e-15
        )
        # the holding torque is the pendulums' own weight moment
        np.testing.assert_allclose(e.u_r[:2], -P.g * P.m_p[0] * P.r_pc0[1] * math.sin(e.theta_r), rtol=1e-12)
    e = solve(model, 1.2 * least_tilt_limit, "least-tilt")
    assert abs(e.alpha_r) > 1e-5


def test_least_tilt_is_least_over_the_allowed_pendulum_range(model: Model) -> None:
    """Scan theta over [-60, 60] deg, solve rows 1-3 independently (scipy), compare |alpha|."""
    p_s_ref = -0.15
    best = abs(solve(model, p_s_ref, "least-tilt").alpha_r)

    def alpha_for(theta: float) -> float:
        def rows(z: np.ndarray) -> np.ndarray:
            return model.static_force(np.array([z[0], z[1], z[2], theta, theta, p_s_ref]))[:3]

        z, _info, ok, _ = fsolve(rows, np.zeros(3), full_output=True, xtol=1e-13)
        assert ok == 1 and np.max(np.abs(rows(z))) < 1e-9
        return abs(z[1])

    scanned = [alpha_for(t) for t in np.radians(np.linspace(-60.0, 60.0, 25))]
    assert best <= min(scanned) + 1e-12


def test_tilt_at_slider_minus_015_is_about_one_degree(model: Model) -> None:
    """MODEL.md: m_s g |p_s_ref| = 3.12 N m against at most 0.628 N m from both pendulums; the cables take the
    rest through a platform tilt of about 1 degree (whatever the pendulum policy)."""
    P = model.params
    assert P.m_s * P.g * 0.15 == pytest.approx(3.12, abs=0.005)
    assert (P.m_p[0] + P.m_p[1]) * P.g * abs(P.r_pc0[1]) == pytest.approx(0.628, abs=0.001)
    for pol in POLICIES:
        deg = math.degrees(solve(model, -0.15, pol).alpha_r)
        assert -1.3 < deg < -0.95, f"{pol}: {deg} deg"
    assert math.degrees(solve(model, -0.15, "least-tilt").alpha_r) == pytest.approx(-1.03, abs=0.01)
    assert math.degrees(solve(model, -0.15, "plumb").alpha_r) == pytest.approx(-1.25, abs=0.01)


def test_load_and_position_variants_balance() -> None:
    for P in (table1().with_load(0.7), table1().replace(p_mx=-0.1, p_my=0.05)):
        m = Model(P)
        for pol in POLICIES:
            e = solve(m, -0.15, pol)
            assert np.max(np.abs(m.rhs(0.0, e.x_r, e.u_r))) < 1e-9


def test_equilibrium_with_extra_stiffness_is_at_rest() -> None:
    K = np.zeros((6, 6))
    K[:3, :3] = [[30.0, 5.0, 0.0], [5.0, 8.0, 0.0], [0.0, 0.0, 20.0]]
    m = Model(table1(), PlantEffects(stiffness=K))
    e = solve(m, -0.15, "least-tilt")
    assert np.max(np.abs(m.rhs(0.0, e.x_r, e.u_r))) < 1e-9


@pytest.mark.parametrize("p_s_ref", [0.3, -0.3, 0.2951, math.nan, math.inf, -math.inf])
def test_slider_reference_outside_travel_raises(model: Model, p_s_ref: float) -> None:
    with pytest.raises(EquilibriumError) as err:
        solve(model, p_s_ref, "least-tilt")
    msg = str(err.value)
    assert "p_s_ref" in msg and "travel" in msg and "0.295" in msg, msg


def test_travel_limits_themselves_are_allowed(model: Model) -> None:
    for p in (-0.295, 0.295):
        solve(model, p, "plumb")


@pytest.mark.parametrize("policy", ["best", "", "PAPER", None])
def test_unknown_policy_raises(model: Model, policy: object) -> None:
    with pytest.raises(EquilibriumError) as err:
        solve(model, -0.15, policy)  # type: ignore[arg-type]
    msg = str(err.value)
    assert "policy" in msg and repr(policy) in msg and "least-tilt" in msg, msg


@pytest.mark.parametrize("theta_max", [0.0, -0.1, math.pi / 2, math.nan])
def test_invalid_theta_max_raises(model: Model, theta_max: float) -> None:
    with pytest.raises(EquilibriumError, match="theta_max"):
        solve(model, -0.15, "least-tilt", theta_max=theta_max)


def test_policy_strings_and_enum_are_equivalent(model: Model) -> None:
    a = solve(model, 0.1, "least-tilt")
    b = solve(model, 0.1, Policy.LEAST_TILT)
    np.testing.assert_array_equal(a.x_r, b.x_r)
    assert a.policy is Policy.LEAST_TILT
    d = a.as_dict()
    assert d["policy"] == "least-tilt" and d["alpha_r_deg"] == pytest.approx(math.degrees(a.alpha_r))
