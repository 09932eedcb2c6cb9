"""The nonlinear model (eq 10) against physics: Appendix A, eq 16, energies computed independently,
energy conservation, Jacobians, slider modes, end effector and effects (umm_engine/model/dynamics.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.model import kernels as kern
from umm_engine.model.dynamics import C_OUT, Model, join, split
from umm_engine.model.effects.active import ActiveEffect
from umm_engine.model.effects.builtin import EPS_JOINT
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.effects.spec import EffectError
from umm_engine.model.params import Params, table1


@pytest.fixture(scope="module")
def params() -> Params:
    return table1()


@pytest.fixture(scope="module")
def model(params: Params) -> Model:
    return Model(params)


@pytest.fixture(scope="module")
def generic_params(params: Params) -> Params:
    """Not Table 1: every offset nonzero, unequal pendulums, off-centre platform, so no term hides behind a 0."""
    return params.replace(
        p_mx=-0.1,
        p_my=0.05,
        m_p=(0.60, 0.70),
        I_p=(6e-4, 8e-4),
        r_p01=(-0.17, -0.11, 0.02),
        r_p02=(0.18, -0.09, -0.01),
        r_pc0=(0.01, -0.05, 0.015),
        r_s0=(0.02, 0.134, -0.03),
        I_s=(1.3e-3, 3.7e-3, 4.1e-3),
    )


@pytest.fixture(scope="module", params=["table1", "generic"])
def any_params(request, params: Params, generic_params: Params) -> Params:
    return params if request.param == "table1" else generic_params


# ------------------------------------------------------------------------------------------------
# An independent implementation of MODEL.md's kinematics (eqs 1-5) and energies (eqs 6-7) in numpy.
# It shares nothing with derive.py: positions are written out, velocities come from finite
# differences along a trajectory q(t) = q0 + dq t, angular velocities from R' dR/dt.


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(b: float) -> np.ndarray:
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _bodies(q: np.ndarray, P: Params) -> dict[str, np.ndarray]:
    """Positions and orientations of every body at q (eqs 1, 3a-3c)."""
    p_mz, alpha, beta, th1, th2, p_s = q
    R = _rx(alpha) @ _ry(beta)  # eq 1 with gamma = 0
    p_m = np.array([P.p_mx, P.p_my, p_mz])
    out = {"p_m": p_m, "R_m": R}
    for k, (r_joint, th) in enumerate(((P.r_p01, th1), (P.r_p02, th2)), start=1):
        joint = p_m + R @ np.array(r_joint)  # eq 3a
        out[f"p_p{k}"] = joint + R @ _rx(th) @ np.array(P.r_pc0)  # eq 3b
        out[f"R_p{k}"] = R @ _rx(th)
    out["p_s"] = p_m + R @ (np.array(P.r_s0) + np.array([0.0, 0.0, p_s]))  # eq 3c
    return out


_STENCIL = ((-2.0, 1.0 / 12.0), (-1.0, -8.0 / 12.0), (1.0, 8.0 / 12.0), (2.0, -1.0 / 12.0))


def _rates(q0: np.ndarray, dq: np.ndarray, P: Params, h: float = 1e-4) -> dict[str, np.ndarray]:
    """d/dt of every body position and orientation at t = 0 along q(t) = q0 + dq t (4-point central)."""
    rates: dict[str, np.ndarray] = {}
    for s, w in _STENCIL:
        for name, value in _bodies(q0 + s * h * dq, P).items():
            rates[name] = rates.get(name, 0.0) + w * value / h
    return rates


def _body_omega(R: np.ndarray, dR: np.ndarray) -> np.ndarray:
    """Body angular velocity from R' dR/dt = [w]x."""
    W = R.T @ dR
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


def independent_kinetic_energy(q: np.ndarray, dq: np.ndarray, P: Params) -> float:
    """Eq 6 from finite-difference velocities; I_p acts about the pendulum's own X axis only."""
    b = _bodies(q, P)
    d = _rates(q, dq, P)
    w_m = _body_omega(b["R_m"], d["R_m"])
    ke = 0.5 * P.m_m * d["p_m"] @ d["p_m"] + 0.5 * w_m @ np.diag(P.I_m) @ w_m
    for k in (1, 2):
        w_p = _body_omega(b[f"R_p{k}"], d[f"R_p{k}"])
        ke += 0.5 * P.m_p[k - 1] * d[f"p_p{k}"] @ d[f"p_p{k}"] + 0.5 * P.I_p[k - 1] * w_p[0] ** 2
    ke += 0.5 * P.m_s * d["p_s"] @ d["p_s"] + 0.5 * w_m @ np.diag(P.I_s) @ w_m  # slider turns with w_m
    return float(ke)


def independent_potential_energy(q: np.ndarray, P: Params) -> float:
    """Eq 7: V = g (m_m p_my + sum m_pk p_pck,y + m_s p_sc,y), gravity along -Y."""
    b = _bodies(q, P)
    return P.g * (P.m_m * b["p_m"][1] + P.m_p[0] * b["p_p1"][1] + P.m_p[1] * b["p_p2"][1] + P.m_s * b["p_s"][1])


def _random_q(rng: np.random.Generator, big: bool = True) -> np.ndarray:
    """Pendulums anywhere in ±pi; platform angles up to ±pi/2 (big) or ±0.05 rad; slider over its travel."""
    amp = math.pi / 2 if big else 0.05
    return np.array(
        [
            rng.uniform(-0.05, 0.05),
            rng.uniform(-amp, amp),
            rng.uniform(-amp, amp),
            rng.uniform(-math.pi, math.pi),
            rng.uniform(-math.pi, math.pi),
            rng.uniform(-0.295, 0.295),
        ]
    )


def _random_x(rng: np.random.Generator, big: bool = True) -> np.ndarray:
    return join(_random_q(rng, big), rng.uniform(-2.0, 2.0, 6))


# ------------------------------------------------------------------------------------------------
# Appendix A entries and eq 16


def test_appendix_a_mass_entries(params: Params, model: Model) -> None:
    P = params
    m_p, I_p, y_pc0, y_s0, m_s = P.m_p[0], P.I_p[0], P.r_pc0[1], P.r_s0[1], P.m_s
    rng = np.random.default_rng(1)
    # At alpha = beta = 0 (the configuration Appendix A linearises about), any pendulum angle and slider position.
    for _ in range(20):
        q = _random_q(rng)
        q[1] = q[2] = 0.0
        M = model.mass_matrix(q)
        assert M[0, 0] == pytest.approx(P.m_m + 2 * m_p + m_s, rel=1e-14)  # M11
        assert M[0, 5] == pytest.approx(m_s, rel=1e-14)  # M16
        assert M[5, 0] == pytest.approx(m_s, rel=1e-14)  # M61
        assert M[5, 5] == pytest.approx(m_s, rel=1e-14)  # M66
        assert M[5, 1] == pytest.approx(m_s * y_s0, rel=1e-13)  # M62
        assert M[3, 3] == pytest.approx(m_p * y_pc0**2 + I_p, rel=1e-13)  # M44
        assert M[4, 4] == pytest.approx(m_p * y_pc0**2 + I_p, rel=1e-13)  # M55


def test_appendix_a_mass_entries_exact_dependence_on_platform_angles(params: Params, model: Model) -> None:
    """Where Appendix A's entries are exact.

    - M11 = sum of masses and M66 = m_s, M44 = M55 = m_p y_pc0^2 + I_p hold at every q (p_mz is a world-Z
      translation; each pendulum COM turns on a circle of radius |y_pc0| about its own joint).
    - M16 = m_s (R e_z)_z = m_s cos(alpha) cos(beta): the slider moves along the platform's Z axis.
    - M62 = m_s (R e_z) . d(R r_s)/dalpha = m_s y_s0 cos(beta), independent of alpha, p_s and theta:
      M62 = m_s y_s0 is exact whenever beta = 0 (alpha arbitrary), not only at alpha = beta = 0.
    """
    P = params
    rng = np.random.default_rng(2)
    for _ in range(30):
        q = _random_q(rng)
        a, b = q[1], q[2]
        M = model.mass_matrix(q)
        assert M[0, 0] == pytest.approx(P.m_m + sum(P.m_p) + P.m_s, rel=1e-13)
        assert M[5, 5] == pytest.approx(P.m_s, rel=1e-13)
        assert M[3, 3] == pytest.approx(P.m_p[0] * P.r_pc0[1] ** 2 + P.I_p[0], rel=1e-12)
        assert M[0, 5] == pytest.approx(P.m_s * math.cos(a) * math.cos(b), rel=1e-12, abs=1e-14)
        assert M[5, 1] == pytest.approx(P.m_s * P.r_s0[1] * math.cos(b), rel=1e-12, abs=1e-14)
        q0 = q.copy()
        q0[2] = 0.0  # beta = 0, alpha large
        assert model.mass_matrix(q0)[5, 1] == pytest.approx(P.m_s * P.r_s0[1], rel=1e-13)


def test_appendix_a_gravity_entries(params: Params, model: Model) -> None:
    P = params
    g, m_p, y_pc0, m_s = P.g, P.m_p[0], P.r_pc0[1], P.m_s
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = _random_q(rng, big=False)
        q[2] = 0.0
        a, th1, th2 = q[1], q[3], q[4]
        G = model.gravity(q)
        # Exact at beta = 0: the pendulum hangs at angle alpha + theta from the vertical.
        assert G[3] == pytest.approx(-g * m_p * y_pc0 * math.sin(a + th1), rel=1e-12, abs=1e-15)
        assert G[4] == pytest.approx(-g * m_p * y_pc0 * math.sin(a + th2), rel=1e-12, abs=1e-15)
        # Appendix A's first-order forms; the error is O(alpha^2).
        assert abs(G[3] - (-g * m_p * y_pc0 * (math.sin(th1) + a * math.cos(th1)))) <= g * m_p * abs(y_pc0) * a**2
        assert abs(G[5] - (-g * m_s * a)) <= g * m_s * abs(a) ** 3
    # G6 = -g m_s sin(alpha) cos(beta) at any angles
    for _ in range(20):
        q = _random_q(rng)
        assert model.gravity(q)[5] == pytest.approx(-g * m_s * math.sin(q[1]) * math.cos(q[2]), rel=1e-12, abs=1e-14)


def test_eq16_check_values_from_model_G_and_F_K(model: Model) -> None:
    """Alpha row of G + F_K at rest, beta = p_mz = 0:
    (143.4675 + 0.6278 cos theta) alpha - 20.8070 p_s_ref + 0.6278 sin theta = 0 (eq 16, printed values)."""

    def row(alpha: float, theta: float, p_s: float) -> float:
        return float(model.static_force(np.array([0.0, alpha, 0.0, theta, theta, p_s]))[1])

    h = 1e-6
    thetas = np.linspace(-math.pi, math.pi, 13)
    d_alpha = np.array([(row(h, t, 0.0) - row(-h, t, 0.0)) / (2 * h) for t in thetas])
    # fit d/dalpha = c0 + c1 cos(theta); it must be exactly of this form
    basis = np.column_stack([np.ones_like(thetas), np.cos(thetas)])
    (c0, c1), *_ = np.linalg.lstsq(basis, d_alpha, rcond=None)
    np.testing.assert_allclose(basis @ [c0, c1], d_alpha, atol=1e-6)
    assert round(c0, 4) == 143.4675
    assert round(c1, 4) == 0.6278
    # d/dp_s at alpha = 0, any theta
    for t in thetas[::3]:
        d_ps = (row(0.0, t, h) - row(0.0, t, -h)) / (2 * h)
        assert round(d_ps, 4) == -20.8070
    # the theta term at alpha = p_s = 0: 0.6278 sin(theta)
    values = np.array([row(0.0, t, 0.0) for t in thetas])
    s1, *_ = np.linalg.lstsq(np.sin(thetas)[:, None], values, rcond=None)
    np.testing.assert_allclose(s1[0] * np.sin(thetas), values, atol=1e-12)
    assert round(s1[0], 4) == 0.6278


# ------------------------------------------------------------------------------------------------
# Mass matrix, energies, gravity vs the independent implementation


def test_mass_matrix_symmetric_positive_definite(any_params: Params) -> None:
    model = Model(any_params)
    rng = np.random.default_rng(4)
    for i in range(300):
        q = _random_q(rng)
        if i % 3 == 0:
            q[1:3] = rng.uniform(-math.pi, math.pi, 2)  # the platform upside down too
        M = model.mass_matrix(q)
        assert np.array_equal(M, M.T)
        lam = np.linalg.eigvalsh(M)
        assert lam[0] > 1e-6 * lam[-1], f"q = {q}: eigenvalues {lam}"


def test_kinetic_energy_matches_independent_computation(any_params: Params) -> None:
    model = Model(any_params)
    rng = np.random.default_rng(5)
    for _ in range(25):
        q = _random_q(rng)
        dq = rng.uniform(-2.0, 2.0, 6)
        want = independent_kinetic_energy(q, dq, any_params)
        via_M = 0.5 * dq @ model.mass_matrix(q) @ dq
        assert via_M == pytest.approx(want, rel=1e-10)
        assert float(kern.kinetic_energy(q, dq, model.p)) == pytest.approx(want, rel=1e-10)


def test_platform_angular_velocity_is_eq2(params: Params) -> None:
    """The finite-difference body rate of R = Rx(alpha) Ry(beta) is [dalpha cos b, dbeta, dalpha sin b]."""
    rng = np.random.default_rng(6)
    for _ in range(10):
        q, dq = _random_q(rng), rng.uniform(-2, 2, 6)
        w = _body_omega(_bodies(q, params)["R_m"], _rates(q, dq, params)["R_m"])
        np.testing.assert_allclose(w, [dq[1] * math.cos(q[2]), dq[2], dq[1] * math.sin(q[2])], atol=1e-9)


def test_gravity_is_gradient_of_independent_potential(any_params: Params) -> None:
    model = Model(any_params)
    rng = np.random.default_rng(7)
    h = 1e-5
    for _ in range(25):
        q = _random_q(rng)
        grad = np.empty(6)
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            V_plus = independent_potential_energy(q + e, any_params)
            V_minus = independent_potential_energy(q - e, any_params)
            grad[j] = (V_plus - V_minus) / (2 * h)
        G = model.gravity(q)
        np.testing.assert_allclose(G, grad, atol=1e-7 * max(1.0, np.abs(grad).max()))


def test_total_energy_matches_independent_computation(any_params: Params) -> None:
    model = Model(any_params)
    P = any_params
    rng = np.random.default_rng(8)
    for _ in range(10):
        x = _random_x(rng)
        q, dq = split(x)
        elastic = 0.5 * (P.K_z * q[0] ** 2 + P.K_a * q[1] ** 2 + P.K_b * q[2] ** 2)
        want = independent_kinetic_energy(q, dq, P) + independent_potential_energy(q, P) + elastic
        assert model.energy(x) == pytest.approx(want, rel=1e-8, abs=1e-9)


# ------------------------------------------------------------------------------------------------
# Energy balance in simulation


def _integrate(
    model: Model, x0: np.ndarray, T: float, dt: float, n_out: int = 100, mode: int = kern.SLIDER_FORCE
) -> tuple[np.ndarray, np.ndarray]:
    """States at n_out equally spaced times over (0, T], u = 0, with the compiled RK4 (force mode)."""
    x = np.array(x0, dtype=float)
    n = round(T / dt)
    assert n % n_out == 0
    xs = []
    for _ in range(n_out):
        kern.rk4(x, np.zeros(3), np.zeros(6), model.K_ext, mode, 0.0, 0.05, 1e9, model.p, model.k, dt, n // n_out)
        xs.append(x.copy())
    return np.array(xs), np.array([model.energy(xi) for xi in xs])


#: pendulums swinging in opposite directions, platform vibrating in all three DOFs, slider moving
X0_NONTRIVIAL = np.array([0.004, 0.02, 0.01, -0.05, -0.004, 0.1, 0.8, -1.0, -0.5, 1.5, 0.05, 0.1])


def test_energy_conserved_without_damping_force_mode(params: Params) -> None:
    """No damping/friction, K_za = 0, u = 0: Model.energy stays constant over 10 s (RK4, dt = 1 ms).

    K_za is switched off because F_K = K q with K = [[K_z, 0, 0], [K_za, K_a, 0], [0, 0, K_b]]: the K_za term
    is a force in the alpha row proportional to p_mz with no counterpart K_za alpha in the p_mz row, so K is
    not symmetric, the force has no potential and it does work (K_za p_mz dalpha) around closed cycles.

    Physics note: with a force-driven, frictionless slider the rest state is statically unstable — the
    slider's weight tilts the compliant platform (alpha ~ m_s g p_s / 143.5) and the tilt pushes the slider
    further downhill (-G6 = m_s g sin alpha); linearised growth rate ~1.2 1/s. The model has no end stops,
    so within 10 s the slider runs far past its travel and the platform tilts by up to ~1 rad. That is a
    legitimate (and demanding, large-angle) conservative trajectory of the model; the check is on energy.
    Measured drift at dt = 1 ms is ~1e-8 of the injected energy, so RK4 at 1 ms is ample.
    """
    model = Model(params.undamped().replace(K_za=0.0))
    E0 = model.energy(X0_NONTRIVIAL)
    injected = E0 - model.energy(np.zeros(12))
    assert injected > 0.05  # J above the rest state: nontrivial
    xs, E = _integrate(model, X0_NONTRIVIAL, T=10.0, dt=1e-3)
    assert np.all(np.isfinite(xs))
    assert np.max(np.abs(xs[:, 2])) > 0.1  # large platform motion did happen
    drift = np.max(np.abs(E - E0)) / injected
    assert drift < 1e-6, f"relative energy drift {drift:.2e}"


def test_energy_conserved_without_damping_slider_held(params: Params) -> None:
    """Same check with the slider held at p_s = 0.1 m by the kinematic drive (dp_s = 0, imposed ddp_s = 0):
    the drive's force then does no work, the motion stays small and physical, energy is conserved."""
    model = Model(params.undamped().replace(K_za=0.0))
    x0 = X0_NONTRIVIAL.copy()
    x0[10], x0[11] = 0.1, 0.0
    E0 = model.energy(x0)
    injected = E0 - model.energy(join(np.array([0, 0, 0, 0, 0, 0.1]), np.zeros(6)))
    xs, E = _integrate(model, x0, T=10.0, dt=1e-3, mode=kern.SLIDER_KINEMATIC)
    np.testing.assert_allclose(xs[:, 10], 0.1, atol=1e-12)
    assert np.max(np.abs(xs[:, 2])) < 0.1
    assert np.max(np.abs(E - E0)) / injected < 1e-6


def test_energy_balance_is_sensitive_to_K_za(params: Params) -> None:
    """The conservation check can fail: with K_za = 100 on (and no damping) the energy changes by far more
    than 1e-6, proving K_za is what breaks conservation above."""
    model = Model(params.undamped())
    E0 = model.energy(X0_NONTRIVIAL)
    _, E = _integrate(model, X0_NONTRIVIAL, T=2.0, dt=1e-3)
    assert np.max(np.abs(E - E0)) / (E0 - model.energy(np.zeros(12))) > 1e-3


def test_energy_decreases_with_damping(params: Params) -> None:
    """Table 1 (damping on, K_za = 100): with the slider held, the vibration energy decays."""
    model = Model(params)
    x0 = X0_NONTRIVIAL.copy()
    x0[10], x0[11] = 0.0, 0.0
    E_rest = model.energy(np.zeros(12))
    E0 = model.energy(x0) - E_rest
    _, E = _integrate(model, x0, T=10.0, dt=1e-3, mode=kern.SLIDER_KINEMATIC)
    E = E - E_rest
    assert E[-1] < 0.2 * E0
    # decreasing on 1 s windows (K_za can feed energy briefly, damping wins on average)
    windows = E.reshape(10, 10).max(axis=1)
    assert np.all(np.diff(windows) < 0)


def test_energy_decreases_with_damping_force_mode(params: Params) -> None:
    """Force-driven slider, u = 0, Table 1: the energy at 10 s is below the start (sanity)."""
    model = Model(params)
    _, E = _integrate(model, X0_NONTRIVIAL, T=10.0, dt=1e-3)
    assert E[-1] < model.energy(X0_NONTRIVIAL)


# ------------------------------------------------------------------------------------------------
# Jacobians, slider modes


def _fd_jacobians(model: Model, x: np.ndarray, u: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    A = np.empty((12, 12))
    B = np.empty((12, 3))
    for j in range(12):
        e = np.zeros(12)
        e[j] = h
        A[:, j] = (model.rhs(0.0, x + e, u) - model.rhs(0.0, x - e, u)) / (2 * h)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        B[:, j] = (model.rhs(0.0, x, u + e) - model.rhs(0.0, x, u - e)) / (2 * h)
    return A, B


def _assert_close_rel(got: np.ndarray, want: np.ndarray, rel: float) -> None:
    err = np.max(np.abs(got - want)) / np.max(np.abs(want))
    assert err < rel, f"relative error {err:.2e}"


@pytest.mark.parametrize("big", [False, True])
def test_analytic_jacobians_match_central_differences(params: Params, big: bool) -> None:
    model = Model(params)
    rng = np.random.default_rng(9 + big)
    for _ in range(10):
        x = _random_x(rng, big)
        u = rng.uniform(-3.0, 3.0, 3) * [1, 1, 10]
        A, B = model.jacobians(x, u)
        A_fd, B_fd = _fd_jacobians(model, x, u)
        _assert_close_rel(A, A_fd, 1e-6)
        _assert_close_rel(B, B_fd, 1e-6)
        # the kinematic rows are exactly dq
        np.testing.assert_array_equal(A[0::2], np.eye(12)[1::2])
        np.testing.assert_array_equal(B[0::2], 0.0)


def test_input_matrix_is_inverse_mass_matrix(model: Model) -> None:
    """B's velocity rows are M^-1 [e4 e5 e6]: the inputs enter eq 10 as [0, 0, 0, tau_1, tau_2, f_s]."""
    rng = np.random.default_rng(10)
    x = _random_x(rng)
    _, B = model.jacobians(x, np.zeros(3))
    np.testing.assert_allclose(B[1::2], np.linalg.inv(model.mass_matrix(split(x)[0]))[:, 3:], rtol=1e-10)


def test_rhs_is_eq10(model: Model) -> None:
    """M ddq + C + G + F_K + F_B + F_fri = [0, 0, 0, tau_1, tau_2, f_s], F's written out from MODEL.md."""
    P = model.params
    rng = np.random.default_rng(11)
    for _ in range(10):
        x = _random_x(rng)
        u = rng.uniform(-3, 3, 3)
        q, dq = split(x)
        dx = model.rhs(0.0, x, u)
        np.testing.assert_array_equal(dx[0::2], dq)
        F_K = [P.K_z * q[0], P.K_a * q[1] + P.K_za * q[0], P.K_b * q[2], 0, 0, 0]
        F_B = [
            P.B_z * dq[0],
            P.B_a * dq[1] + P.B_p * (dq[3] + dq[4]),
            P.B_b * dq[2],
            P.B_p * dq[3],
            P.B_p * dq[4],
            P.B_s * dq[5],
        ]
        F_fri = [0, 0, 0, 0, 0, P.mu_fs * P.m_s * P.g * dq[5]]
        lhs = model.mass_matrix(q) @ dx[1::2] + model.coriolis(q, dq) + model.gravity(q)
        lhs += np.array(F_K) + np.array(F_B) + np.array(F_fri)
        np.testing.assert_allclose(lhs, [0, 0, 0, *u], atol=1e-9 * max(1.0, np.abs(lhs).max()))


def test_kinematic_slider_mode_matches_force_mode(model: Model) -> None:
    rng = np.random.default_rng(12)
    for _ in range(20):
        x = _random_x(rng)
        u = rng.uniform(-3, 3, 3) * [1, 1, 10]
        dx = model.rhs(0.0, x, u)
        dx_k, f = model.rhs_kinematic(0.0, x, u, dx[11])
        np.testing.assert_allclose(dx_k, dx, rtol=1e-10, atol=1e-10)
        assert f == pytest.approx(u[2], rel=1e-9, abs=1e-9)
        # and the other way round: an imposed acceleration's force reproduces that acceleration
        acc = rng.uniform(-2, 2)
        dx_k, f = model.rhs_kinematic(0.0, x, u, acc)
        assert dx_k[11] == acc
        np.testing.assert_allclose(model.rhs(0.0, x, [u[0], u[1], f]), dx_k, rtol=1e-10, atol=1e-10)


# ------------------------------------------------------------------------------------------------
# End effector, outputs


def test_end_effector_at_zero_state(params: Params) -> None:
    for p_mx, p_my in ((0.0, 0.0), (-0.1, 0.05), (-0.1, -0.05)):
        P = params.replace(p_mx=p_mx, p_my=p_my)
        np.testing.assert_allclose(Model(P).end_effector(np.zeros(12)), [p_mx, p_my + P.r_s0[1], 0.0], atol=1e-15)


def test_end_effector_moves_along_platform_z_with_slider(generic_params: Params) -> None:
    model = Model(generic_params)
    rng = np.random.default_rng(13)
    for _ in range(20):
        x = _random_x(rng)
        x0 = x.copy()
        x0[10] = 0.0
        R = _rx(x[2]) @ _ry(x[4])
        np.testing.assert_allclose(model.end_effector(x) - model.end_effector(x0), x[10] * R[:, 2], atol=1e-14)
        np.testing.assert_allclose(model.end_effector(x), _bodies(split(x)[0], generic_params)["p_s"], atol=1e-14)
    # at zero tilt p_s moves the end effector along world Z only, one for one
    x = np.zeros(12)
    x[10] = -0.15
    np.testing.assert_allclose(model.end_effector(x) - model.end_effector(np.zeros(12)), [0, 0, -0.15], atol=1e-15)


def test_output_matrix_selects_pendulum_angles_and_slider() -> None:
    x = np.arange(12.0)
    np.testing.assert_array_equal(C_OUT @ x, [x[6], x[8], x[10]])


# ------------------------------------------------------------------------------------------------
# Effects


def test_pendulum_coulomb_friction_adds_the_stated_torque(params: Params) -> None:
    """The catalog's friction (left-hand side F_eff) in the physical model: -F_eff on the right, dissipative."""
    T, w_s = 0.02, EPS_JOINT
    fric = ActiveEffect("pendulum_coulomb_friction", {"torque": T})
    plain, with_fric = Model(params), Model(params, effects=(fric,))
    assert not with_fric.compiled and plain.compiled
    rng = np.random.default_rng(14)
    for _ in range(10):
        x = _random_x(rng)
        x[7], x[9] = rng.uniform(-0.05, 0.05, 2)
        u = rng.uniform(-1, 1, 3)
        q, dq = split(x)
        force = np.array([0, 0, 0, -T * math.tanh(dq[3] / w_s), -T * math.tanh(dq[4] / w_s), 0])  # right-hand side
        np.testing.assert_allclose(with_fric.effects.generalized_force(0.0, x, u), -force, rtol=1e-14, atol=1e-16)
        d0, d1 = plain.rhs(0.0, x, u), with_fric.rhs(0.0, x, u)
        np.testing.assert_array_equal(d1[0::2], d0[0::2])
        # M (ddq_with - ddq_without) is exactly the friction torque, in rows 4 and 5 only
        np.testing.assert_allclose(plain.mass_matrix(q) @ (d1[1::2] - d0[1::2]), force, atol=1e-12)
        np.testing.assert_allclose(d1, plain.rhs(0.0, x, u, q_ext=force), rtol=1e-13, atol=1e-13)
        assert force @ dq <= 0.0  # dissipative
        # an external force (right-hand side) adds to it: minus the friction cancels it
        np.testing.assert_allclose(with_fric.rhs(0.0, x, u, q_ext=-force), d0, rtol=1e-13, atol=1e-13)
        # kinematic slider path sees it too
        dk1, f1 = with_fric.rhs_kinematic(0.0, x, u, 0.3)
        dk0, f0 = plain.rhs_kinematic(0.0, x, u, 0.3, q_ext=force)
        np.testing.assert_allclose(dk1, dk0, rtol=1e-13, atol=1e-13)
        assert f1 == pytest.approx(f0, rel=1e-12, abs=1e-12)
    # the smooth sign saturates at the friction torque (left-hand side: it has the sign of the velocity)
    x = np.zeros(12)
    x[7], x[9] = 10.0, -10.0
    np.testing.assert_allclose(
        with_fric.effects.generalized_force(0.0, x, np.zeros(3)), [0, 0, 0, T, -T, 0], atol=1e-15
    )


def test_torque_gain_error_scales_only_pendulum_torques(params: Params) -> None:
    """The catalog's torque gain acts on the sampled command (the input stream); rhs takes the acting input."""
    gain = 0.8
    plain, scaled = Model(params), Model(params, effects=(ActiveEffect("torque_gain_error", {"gain": gain}),))
    assert scaled.compiled and scaled.effects.per_sample  # dynamics compiled, the input effect per sample
    stream = scaled.input_stream(0.01)
    rng = np.random.default_rng(15)
    for _ in range(10):
        x = _random_x(rng)
        u = rng.uniform(-3, 3, 3)
        q, _ = split(x)
        acting = stream.step(u)
        np.testing.assert_allclose(acting, [gain * u[0], gain * u[1], u[2]], rtol=1e-15)
        d0, d1 = plain.rhs(0.0, x, u), scaled.rhs(0.0, x, acting)
        np.testing.assert_allclose(d1, plain.rhs(0.0, x, [gain * u[0], gain * u[1], u[2]]), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(
            plain.mass_matrix(q) @ (d1[1::2] - d0[1::2]), [0, 0, 0, (gain - 1) * u[0], (gain - 1) * u[1], 0], atol=1e-12
        )
    u = np.array([1.0, 2.0, 3.0])
    stream.step(u)
    np.testing.assert_array_equal(u, [1.0, 2.0, 3.0])  # the commanded input is not modified in place
    unity = Model(params, effects=(ActiveEffect("torque_gain_error", {}),))  # default gain 1
    assert unity.input_stream(0.01).step(u).tolist() == [1.0, 2.0, 3.0] and not unity.effects.per_sample


def test_extra_stiffness_adds_minus_K_q(params: Params) -> None:
    rng = np.random.default_rng(16)
    K = rng.uniform(-50, 50, (6, 6))
    stiff = Model(params, effects=PlantEffects(stiffness=K))
    plain = Model(params)
    assert stiff.compiled
    np.testing.assert_array_equal(stiff.K_ext, K)
    for _ in range(5):
        x = _random_x(rng)
        u = rng.uniform(-1, 1, 3)
        q, _ = split(x)
        np.testing.assert_allclose(stiff.rhs(0.0, x, u), plain.rhs(0.0, x, u, q_ext=-K @ q), rtol=1e-12, atol=1e-12)
        A, _ = stiff.jacobians(x, u)
        A_fd, _ = _fd_jacobians(stiff, x, u)
        _assert_close_rel(A, A_fd, 1e-6)


def test_effects_compose(params: Params) -> None:
    """Input, force and sensor effects together: each acts where it belongs; parameter effects are refused."""
    fric = ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})
    both = Model(params, effects=(ActiveEffect("torque_gain_error", {"gain": 0.5}), fric))
    plain = Model(params)
    x = _random_x(np.random.default_rng(17))
    u = np.array([1.0, -1.0, 2.0])
    acting = both.input_stream(0.01).step(u)
    np.testing.assert_array_equal(acting, [0.5, -0.5, 2.0])
    force = -both.effects.generalized_force(0.0, x, acting)
    np.testing.assert_allclose(both.rhs(0.0, x, acting), plain.rhs(0.0, x, acting, q_ext=force), rtol=1e-13)
    assert both.measure(0.0, x) is x  # neither effect changes the sensors
    biased = Model(params, effects=(ActiveEffect("sensor_bias", {"theta_p1": 2e-3, "p_s": -1e-4}),))
    expected = x.copy()
    expected[6] += 2e-3
    expected[10] -= 1e-4
    np.testing.assert_array_equal(biased.measure(0.0, x), expected)
    np.testing.assert_array_equal(biased.rhs(0.0, x, u), plain.rhs(0.0, x, u))  # the bias is not physics
    with pytest.raises(EffectError, match="payload_mass_error"):
        Model(params, effects=(ActiveEffect("payload_mass_error", {"delta_mass": 0.2}),))
