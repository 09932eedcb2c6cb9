"""mpc-c's QP (control/constrained.py, qp_condense.py): the condensed cost is the prediction model's cost, the
optimum is an independent solver's, the unconstrained case is the MPC-I law of the same weights, constraints hold,
an empty input box is refused and counted, warm equals cold, and the schedule survives a pickle round trip."""

from __future__ import annotations

import dataclasses
import math
import pickle
import re

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from umm_engine.control.constrained import ConstrainedMPC, QPResult
from umm_engine.control.design import design_from
from umm_engine.control.presets import CONTROLLER_NAMES, MPCCPreset, get_preset
from umm_engine.control.qp_condense import QPSchedule
from umm_engine.control.schedule import build_schedule, operating_points
from umm_engine.control.tuning import apply_tuning
from umm_engine.errors import FieldError
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1

POINTS = 9  #: a coarse grid keeps the module fast; the live grid (49) is exercised in tests/engine/live


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module")
def ops(model):
    return operating_points(model, "plumb", POINTS)


@pytest.fixture(scope="module")
def sched(model, ops):
    return build_schedule("mpc-c", model, "ours", ops=ops)


@pytest.fixture(scope="module")
def small(model, ops):
    """Np = Nc = 4: a QP small enough for SLSQP to be an exact independent check."""
    pre = dataclasses.replace(get_preset("mpc-c", "ours"), Np=4, Nc=4)
    return build_schedule("mpc-c", model, pre, ops=ops)


def _rest(q: QPSchedule, p: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = q.Np + 1
    return np.full(n, p), np.zeros(n), np.zeros(n)


def _objective(prob, y):
    return 0.5 * y @ prob.H @ y + prob.f @ y


def test_mpc_c_is_a_controller_with_presets() -> None:
    assert "mpc-c" in CONTROLLER_NAMES
    for name in ("ours", "paper-sim"):
        pre = get_preset("mpc-c", name)
        assert isinstance(pre, MPCCPreset)
        assert (pre.theta_max_deg, pre.v_max, pre.dT) == (60.0, 0.3, 0.02)
    assert get_preset("mpc-c").Np == 20


def test_schedule_carries_a_qp_only_for_mpc_c(model, ops, sched) -> None:
    assert isinstance(sched.qp, QPSchedule) and sched.stable
    q = sched.qp
    assert q.H.shape == (POINTS, 3 * q.Nc + 1, 3 * q.Nc + 1) and q.SPhi.shape == (POINTS, 4 * q.Np, 3 * q.Nc)
    np.testing.assert_allclose(q.bound, [math.radians(60.0), math.radians(60.0), model.params.travel, 0.3])
    assert build_schedule("mpc-i", model, "ours", ops=operating_points(model, "least-tilt", 3)).qp is None


def test_pickle_round_trip_solves_the_same(sched) -> None:
    back = pickle.loads(pickle.dumps(sched))
    for f in ("H", "G", "SPhi", "A", "B", "x_r", "u_r", "p", "bound"):
        np.testing.assert_array_equal(getattr(back.qp, f), getattr(sched.qp, f))
    x = sched.law_at(0.05)["x_r"].copy()
    x[[0, 6, 10]] += (2e-3, 0.3, 0.02)
    a = ConstrainedMPC(sched.qp).solve(x, np.zeros(3), *_rest(sched.qp, 0.05), 0.0)
    b = ConstrainedMPC(back.qp).solve(x, np.zeros(3), *_rest(back.qp, 0.05), 0.0)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.u, b.u)


def test_condensed_cost_is_the_prediction_models_cost(small) -> None:
    """0.5 y'Hy + f'y differs from the rolled-out cost of eq 21a only by a constant (checked at random inputs)."""
    q, pre, i = small.qp, small.preset, 3
    p = float(q.p[i])  # a grid point: nothing interpolated
    n = q.Np + 1
    # a moving reference: the preview is not at rest and the feed-forward enters
    p_ref, dp_ref, ddp_ref = p + 0.01 * np.arange(n) * q.dT, np.full(n, 0.01), np.zeros(n)
    x = q.x_r[i].copy()
    x[[0, 2, 6, 10, 11]] += (1e-3, 2e-3, 0.1, 0.004, 0.02)
    z_term = np.array([0.01, -0.02, 0.3])
    prob = ConstrainedMPC(q).problem(x, z_term, p_ref, dp_ref, ddp_ref, 0.7)
    Q, R, P = np.diag(pre.Q), np.diag(pre.R), small.designs[i].mpc.P

    def at(table: np.ndarray, pk: float) -> np.ndarray:  # equilibria along the preview, interpolated
        return np.array([np.interp(pk, q.p, table[:, j]) for j in range(table.shape[1])])

    def rollout(v: np.ndarray) -> float:
        dx, J = x - q.x_r[i], 0.0
        for k in range(q.Np):
            ff = 0.7 if k == 0 else q.m_s * ddp_ref[k] + q.slider_drag * dp_ref[k]
            uref = at(q.u_r, p_ref[k]) + np.array([0.0, 0.0, ff])  # z_term shifts the bounds, not the prediction
            dx = q.A[i] @ dx + q.B[i] @ (uref - q.u_r[i] + v[3 * k : 3 * k + 3])
            xr = at(q.x_r, p_ref[k + 1])
            xr[10], xr[11] = p_ref[k + 1], dp_ref[k + 1]
            e = q.x_r[i] + dx - xr
            J += e @ (P if k == q.Np - 1 else Q) @ e + v[3 * k : 3 * k + 3] @ R @ v[3 * k : 3 * k + 3]
        return J

    rng = np.random.default_rng(0)
    vs = [rng.normal(0, 0.5, 3 * q.Nc) for _ in range(4)]
    qp_vals = [2 * _objective(prob, np.append(v, 0.0)) for v in vs]
    roll = [rollout(v) for v in vs]
    for a, b in zip(qp_vals[1:], roll[1:], strict=True):
        assert a - qp_vals[0] == pytest.approx(b - roll[0], rel=1e-9, abs=1e-9 * abs(roll[0]))


def _daqp_full(prob) -> np.ndarray:
    """The whole optimum y (ConstrainedMPC returns u only), from the same solver and settings."""
    import daqp

    y, _, flag, _ = daqp.solve(prob.H, prob.f, prob.A, prob.bu, prob.bl, np.zeros(len(prob.bu), dtype=np.int32))
    assert flag == 1
    return y


def test_optimum_matches_an_independent_solver(small) -> None:
    """Inputs at their bounds: DAQP's optimum is SLSQP's on the same QP (cost, and u(0) as applied)."""
    q = small.qp
    x = q.x_r[4].copy()
    x[[0, 6, 8, 10, 11]] += (4e-3, 0.9, -0.9, 0.05, 0.2)  # far off: the torques and f_s saturate
    mpc = ConstrainedMPC(q)
    prob = mpc.problem(x, np.zeros(3), *_rest(q, float(q.p[4])), 0.0)
    res = mpc.solve(x, np.zeros(3), *_rest(q, float(q.p[4])), 0.0)
    assert res.ok
    at_bound = np.isclose(res.u, q.u_min, atol=1e-9) | np.isclose(res.u, q.u_max, atol=1e-9)
    assert np.any(at_bound), "the case must saturate an input"
    y = _daqp_full(prob)
    assert y[-1] < 1e-12  # feasible: the slack stays 0, so the check may drop it
    n = len(prob.f) - 1
    A, bu = prob.A[:, :n], prob.bu[n + 1 :]
    H, f = prob.H[:n, :n], prob.f[:n]
    ref = scipy.optimize.minimize(
        lambda v: 0.5 * v @ H @ v + f @ v,
        np.zeros(n),
        jac=lambda v: H @ v + f,
        bounds=list(zip(prob.bl[:n], prob.bu[:n], strict=True)),
        constraints=[{"type": "ineq", "fun": lambda v: bu - A @ v, "jac": lambda v: -A}],
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 2000},
    )
    assert ref.success, ref.message
    np.testing.assert_allclose(res.u, prob.base0 + y[:3], rtol=0, atol=1e-12)
    ref_y = np.append(ref.x, 0.0)
    scale = abs(_objective(prob, ref_y)) + 1.0
    assert _objective(prob, y) <= _objective(prob, ref_y) + 1e-9 * scale  # DAQP is no worse ...
    assert _objective(prob, y) == pytest.approx(_objective(prob, ref_y), rel=1e-7)  # ... and the same optimum
    np.testing.assert_allclose(prob.base0 + ref.x[:3], res.u, atol=1e-4)


def test_unconstrained_case_is_the_mpc_i_law(sched) -> None:
    """Constraints inactive, reference at rest at a grid point: u = u_r + K_mpc (x - x_r) + z_term, to 1e-9."""
    q = sched.qp
    for i in (1, 4, 7):
        law = sched.designs[i].law
        x = law.x_r.copy()
        x[[0, 2, 6, 10]] += (1e-4, 1e-4, 0.01, 0.002)
        z_term = np.array([0.01, -0.01, 0.2])
        res = ConstrainedMPC(q).solve(x, z_term, *_rest(q, float(q.p[i])), 0.0)
        assert res.ok and res.slack == 0.0
        np.testing.assert_allclose(res.u, law.u_r + law.Kx @ (x - law.x_r) + z_term, rtol=0, atol=1e-9)
        # the fallback law is that same unconstrained MPC-I (design_from returns it)
        np.testing.assert_array_equal(law.Kx, design_from("mpc-c", sched.preset, *_op(sched, i)).law.Kx)


def _op(sched, i):
    return sched.designs[i].equilibrium, sched.linear[i]


def test_constraints_hold_on_the_prediction(sched) -> None:
    """A state that drives the unconstrained law past its bounds: u within (u_L, u_U), and the optimal input
    sequence, rolled out through the prediction model, keeps the pendulum angles within 60 deg and the slider
    within its speed and travel at every step (slack 0: the constraints could be met)."""
    q = sched.qp
    i = 4
    x = q.x_r[i].copy()
    x[[6, 7, 8, 9, 11]] += (0.9, 10.0, -0.9, -10.0, 0.25)  # pendulums swinging past 60 deg, slider at speed
    law = sched.designs[i].law
    raw = law.u_r + law.Kx @ (x - law.x_r)
    assert np.any(np.abs(raw) > q.u_max), "the unconstrained law must leave the bounds here"
    mpc = ConstrainedMPC(q)
    prob = mpc.problem(x, np.zeros(3), *_rest(q, float(q.p[i])), 0.0)
    res = mpc.solve(x, np.zeros(3), *_rest(q, float(q.p[i])), 0.0)
    assert res.ok and res.slack < 1e-9
    assert np.all(res.u >= q.u_min - 1e-9) and np.all(res.u <= q.u_max + 1e-9)
    y = _daqp_full(prob)
    v = y[:-1].reshape(q.Nc, 3)
    dx, theta, speed, pos = x - q.x_r[i], [], [], []
    for k in range(q.Np):
        u = q.u_r[i] + v[k]
        assert np.all(u >= q.u_min - 1e-9) and np.all(u <= q.u_max + 1e-9)
        dx = q.A[i] @ dx + q.B[i] @ v[k]
        xk = q.x_r[i] + dx
        theta += [xk[6], xk[8]]
        speed.append(xk[11])
        pos.append(xk[10])
    assert np.max(np.abs(theta)) <= math.radians(60.0) + 1e-7
    assert np.max(np.abs(speed)) <= 0.3 + 1e-7 and np.max(np.abs(pos)) <= q.bound[2] + 1e-7
    # without the constraints the same prediction would leave them: the QP did something
    free = x - q.x_r[i]
    peak = 0.0
    for _ in range(q.Np):
        free = q.A[i] @ free + q.B[i] @ (law.Kx @ free)
        peak = max(peak, abs(q.x_r[i][6] + free[6]), abs(q.x_r[i][8] + free[8]))
    assert peak > math.radians(61.0)


def test_a_failed_solve_is_refused_and_counted(sched) -> None:
    q = sched.qp
    mpc = ConstrainedMPC(q, iter_limit=1)  # a solve that needs more than one active-set step fails
    x = q.x_r[4].copy()
    x[[6, 7, 8, 9, 11]] += (0.9, 6.0, -0.9, -6.0, 0.25)
    res = mpc.solve(x, np.zeros(3), *_rest(q, float(q.p[4])), 0.0)
    assert isinstance(res, QPResult) and not res.ok and res.status == "iteration-limit"
    s = mpc.stats
    assert (s["solves"], s["infeasible"]) == (1, 1) and s["max_ms"] > 0
    mpc.count_fallback(late=False)
    mpc.count_fallback(late=True)
    assert (mpc.stats["fallbacks"], mpc.stats["late"]) == (2, 1)


def test_reference_shapes_are_checked(sched) -> None:
    mpc = ConstrainedMPC(sched.qp)
    p, v, a = _rest(sched.qp, 0.0)
    with pytest.raises(ValueError, match=r"dp_ref: shape \(3,\), need \(21,\)"):
        mpc.solve(sched.qp.x_r[4], np.zeros(3), p, v[:3], a, 0.0)
    np.testing.assert_allclose(mpc.preview_offsets, 0.02 * np.arange(21))


def test_warm_start_gives_the_cold_answer(sched) -> None:
    """Along a swinging, moving sequence of states the warm-started solver returns the cold one's u to 1e-9."""
    q = sched.qp
    warm, cold = ConstrainedMPC(q), ConstrainedMPC(q, warm=False)
    n = q.Np + 1
    rng = np.random.default_rng(3)
    x = q.x_r[4].copy()
    for k in range(60):
        t = k * q.Ts + np.arange(n) * q.dT
        p_ref = 0.02 + 0.1 * np.sin(t)
        x = x + rng.normal(0, 1, 12) * np.array([1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-3, 0.05, 0.3, 0.05, 0.3, 2e-3, 0.02])
        args = (x, np.array([0.0, 0.0, 0.1]), p_ref, 0.1 * np.cos(t), -0.1 * np.sin(t), 0.0)
        a, b = warm.solve(*args), cold.solve(*args)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)


def test_tuning_fields_of_mpc_c() -> None:
    pre = get_preset("mpc-c", "ours")
    t = apply_tuning(pre, {"theta_max_deg": 45.0, "v_max": 0.2, "Np": 25})
    assert (t.theta_max_deg, t.v_max, t.Np) == (45.0, 0.2, 25)
    for changes, frag in (
        ({"theta_max_deg": 0.0}, "theta_max_deg = 0.0: must be a number in (0, 90]"),
        ({"v_max": 0.5}, "v_max = 0.5: must be a number in (0, 0.3]"),
        ({"Np": 40}, "Np = 40: must be an integer in 1..30 (mpc-c solves a QP"),
    ):
        with pytest.raises(FieldError, match=re.escape(frag)):
            apply_tuning(pre, changes)


def test_paper_sim_is_convex_and_stable(model) -> None:
    """Table 2's MPC-I weights with P = Q at Np = 20: every QP Hessian positive definite, stable over the travel."""
    s = build_schedule("mpc-c", model, "paper-sim", ops=operating_points(model, "paper", 5))
    assert s.stable
    assert min(float(np.min(scipy.linalg.eigvalsh(H))) for H in s.qp.H) > 0
