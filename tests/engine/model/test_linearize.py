"""Linearisation at an equilibrium (eq 13), ZOH discretisation, modes and stability (umm_engine/model/linearize.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from umm_engine.model.dynamics import C_OUT, STATE_NAMES, Model
from umm_engine.model.equilibrium import solve
from umm_engine.model.linearize import LinearModel, linearize, modes, stability
from umm_engine.model.params import table1


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module", params=[(-0.15, "least-tilt"), (-0.15, "paper"), (0.0, "plumb"), (0.2, "plumb")])
def operating_point(request, model: Model):
    p_s_ref, policy = request.param
    return solve(model, p_s_ref, policy)


@pytest.fixture(scope="module")
def lin(model: Model):
    e = solve(model, -0.15, "least-tilt")
    return linearize(model, e.x_r, e.u_r)


def _fd(model: Model, x_r: np.ndarray, u_r: np.ndarray, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    A = np.column_stack(
        [(model.rhs(0.0, x_r + h * e, u_r) - model.rhs(0.0, x_r - h * e, u_r)) / (2 * h) for e in np.eye(12)]
    )
    B = np.column_stack(
        [(model.rhs(0.0, x_r, u_r + h * e) - model.rhs(0.0, x_r, u_r - h * e)) / (2 * h) for e in np.eye(3)]
    )
    return A, B


def test_linearisation_matches_central_differences(model: Model, operating_point) -> None:
    e = operating_point
    L = linearize(model, e.x_r, e.u_r)
    A_fd, B_fd = _fd(model, e.x_r, e.u_r)
    assert np.max(np.abs(L.A - A_fd)) < 1e-6 * np.max(np.abs(A_fd))
    assert np.max(np.abs(L.B - B_fd)) < 1e-6 * np.max(np.abs(B_fd))
    np.testing.assert_array_equal(L.C, C_OUT)
    np.testing.assert_array_equal(L.x_r, e.x_r)
    np.testing.assert_array_equal(L.u_r, e.u_r)
    assert L.dt == 0.0


def test_linear_model_error_is_second_order(model: Model, lin: LinearModel) -> None:
    """rhs(x_r + e dx, u_r + e du) - e (A dx + B du) shrinks like e^2 (A, B are the true first derivatives)."""
    rng = np.random.default_rng(1)
    dx = rng.normal(size=12) * 1e-2
    du = rng.normal(size=3) * 1e-1

    def err(eps: float) -> float:
        f = model.rhs(0.0, lin.x_r + eps * dx, lin.u_r + eps * du)
        return float(np.max(np.abs(f - eps * (lin.A @ dx + lin.B @ du))))

    assert np.max(np.abs(model.rhs(0.0, lin.x_r, lin.u_r))) < 1e-9
    e1, e2, e3 = err(1e-1), err(1e-2), err(1e-3)
    assert 50 < e1 / e2 < 200 and 50 < e2 / e3 < 200, (e1, e2, e3)


@pytest.mark.parametrize("dt", [0.01, 0.02])
def test_discretize_equals_expm_of_augmented_matrix(lin: LinearModel, dt: float) -> None:
    d = lin.discretize(dt)
    aug = np.zeros((15, 15))
    aug[:12, :12] = lin.A
    aug[:12, 12:] = lin.B
    E = scipy.linalg.expm(aug * dt)
    np.testing.assert_allclose(d.A, E[:12, :12], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d.B, E[:12, 12:], rtol=1e-10, atol=1e-13)
    np.testing.assert_array_equal(d.C, lin.C)
    assert d.dt == dt
    np.testing.assert_array_equal(d.x_r, lin.x_r)
    # the discrete poles are exp(lambda dt)
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(d.A)), np.sort_complex(np.exp(np.linalg.eigvals(lin.A) * dt)), atol=1e-10
    )


def test_discretize_rejects_bad_requests(lin: LinearModel) -> None:
    with pytest.raises(ValueError, match="dt"):
        lin.discretize(0.0)
    with pytest.raises(ValueError, match="dt"):
        lin.discretize(-0.01)
    with pytest.raises(ValueError, match="already discrete"):
        lin.discretize(0.01).discretize(0.01)


def test_reduced_model_is_a_slice(lin: LinearModel) -> None:
    r = lin.reduced(slice(0, 10), [0, 1])
    np.testing.assert_array_equal(r.A, lin.A[:10, :10])
    np.testing.assert_array_equal(r.B, lin.B[:10, :2])
    np.testing.assert_array_equal(r.C, lin.C[:, :10])
    np.testing.assert_array_equal(r.u_r, lin.u_r[:2])


def test_ss_is_the_same_system(lin: LinearModel) -> None:
    sys = lin.ss()
    np.testing.assert_array_equal(sys.A, lin.A)
    np.testing.assert_array_equal(sys.B, lin.B)
    np.testing.assert_array_equal(sys.D, np.zeros((3, 3)))


def test_modes_consistent_with_eigenvalues(model: Model, lin: LinearModel) -> None:
    lam = np.linalg.eigvals(lin.A)
    ms = modes(lin, model)
    for m in ms:
        ev = m.eigenvalue
        assert ev.imag >= 0.0
        assert np.min(np.abs(lam - ev)) < 1e-9
        assert m.frequency_hz == pytest.approx(abs(ev) / (2 * math.pi), rel=1e-12)
        assert m.damping_ratio == pytest.approx(-ev.real / abs(ev), rel=1e-12)
        assert m.states and set(m.states) <= set(STATE_NAMES[0::2])
    # each complex pair once, each real pole once: together with conjugates they are the spectrum
    full = []
    for m in ms:
        full.append(m.eigenvalue)
        if abs(m.eigenvalue.imag) > 1e-9:
            full.append(m.eigenvalue.conjugate())
    assert len(full) == 12
    np.testing.assert_allclose(np.sort_complex(np.array(full)), np.sort_complex(lam), atol=1e-9)
    n_pairs = int(np.sum(lam.imag > 1e-9))
    assert len(ms) == 12 - n_pairs
    assert n_pairs == 5  # p_mz, alpha_m, beta_m and the two pendulum modes oscillate


def test_beta_mode_is_identified(model: Model, lin: LinearModel) -> None:
    """The beta_m mode: an independent estimate from M and the static stiffness, and modes() names it."""
    q = lin.x_r[0::2]
    M = model.mass_matrix(q)
    h = 1e-6
    # d(G + F_K)_beta / d beta at the operating point, and the inertia about the platform's Y axis
    e3 = np.eye(6)[2]
    k_bb = (model.static_force(q + h * e3)[2] - model.static_force(q - h * e3)[2]) / (2 * h)
    f_est = math.sqrt(k_bb / M[2, 2]) / (2 * math.pi)
    beta = [m for m in modes(lin, model) if m.states[0] == "beta_m"]
    assert len(beta) == 1
    (b,) = beta
    assert b.eigenvalue.imag > 0
    assert b.frequency_hz == pytest.approx(f_est, rel=0.05)
    assert b.frequency_hz == max(m.frequency_hz for m in modes(lin, model))  # K_b = 710: the stiffest mode
    assert 0.0 < b.damping_ratio < 0.01  # B_b = 0.01 N m s/rad: very lightly damped


def test_platform_modes_are_named(model: Model, lin: LinearModel) -> None:
    names = {m.states[0] for m in modes(lin, model) if m.eigenvalue.imag > 0}
    assert {"p_mz", "alpha_m", "beta_m"} <= names
    assert names & {"theta_p1", "theta_p2"}


def test_free_slider_is_statically_unstable(model: Model, lin: LinearModel) -> None:
    """Physics: with the slider force-driven and no position feedback, the slider's weight tilts the
    compliant platform and the tilt pushes it further downhill. Quasi-static 1-DOF estimate:
    m_s s^2 + (B_s + mu_fs m_s g) s - m_s g cos(alpha_r) * 20.807 / (143.4675 + 0.6278 cos theta_r) = 0."""
    P = model.params
    lam = np.linalg.eigvals(lin.A)
    unstable = lam[lam.real > 1e-9]
    assert len(unstable) == 1 and abs(unstable[0].imag) < 1e-9
    k = P.m_s * P.g * math.cos(-0.0179) * 20.8070 / (143.4675 + 0.6278 * math.cos(math.radians(-60)))
    s = (-P.slider_drag + math.sqrt(P.slider_drag**2 + 4 * P.m_s * k)) / (2 * P.m_s)
    assert unstable[0].real == pytest.approx(s, rel=0.02)
    assert stability(lin) == "unstable"
    assert stability(lin.discretize(0.01)) == "unstable"


def _lm(A: np.ndarray, dt: float = 0.0) -> LinearModel:
    n = A.shape[0]
    return LinearModel(np.asarray(A, float), np.zeros((n, 1)), np.zeros((1, n)), np.zeros(n), np.zeros(1), dt)


def test_stability_verdicts_continuous() -> None:
    osc = np.array([[0.0, 1.0], [-4.0, -0.4]])  # damped oscillator
    assert stability(_lm(osc)) == "stable"
    assert stability(_lm(np.diag([-1.0, -2.0, -0.5]))) == "stable"
    assert stability(_lm(np.array([[0.0, 1.0], [-4.0, 0.4]]))) == "unstable"  # negative damping
    assert stability(_lm(np.diag([-1.0, 0.3]))) == "unstable"
    assert stability(_lm(np.array([[0.0, 1.0], [-4.0, 0.0]]))) == "marginal"  # undamped
    assert stability(_lm(np.array([[0.0, 1.0], [0.0, -1.0]]))) == "marginal"  # free mass with drag


def test_stability_verdicts_discrete() -> None:
    assert stability(_lm(np.diag([0.5, -0.9]), dt=0.01)) == "stable"
    assert stability(_lm(np.diag([0.5, 1.1]), dt=0.01)) == "unstable"
    assert stability(_lm(np.diag([0.5, -1.0]), dt=0.01)) == "marginal"
    rot = np.array([[math.cos(0.3), -math.sin(0.3)], [math.sin(0.3), math.cos(0.3)]])
    assert stability(_lm(rot, dt=0.01)) == "marginal"
    assert stability(_lm(0.99 * rot, dt=0.01)) == "stable"
    # a continuous-stable matrix read as discrete is unstable (|-2| > 1): dt decides the test
    assert stability(_lm(np.diag([-2.0]), dt=0.01)) == "unstable"


def test_stability_of_a_stable_damped_discretisation() -> None:
    d = _lm(np.array([[0.0, 1.0], [-4.0, -0.4]])).discretize(0.01)
    assert stability(d) == "stable"
    assert np.max(np.abs(np.linalg.eigvals(d.A))) < 1.0


def test_modes_reject_discrete_model(lin: LinearModel) -> None:
    with pytest.raises(ValueError, match="continuous"):
        modes(lin.discretize(0.01))


def _oscillators(w: list[float], zeta: list[float]) -> np.ndarray:
    """12x12 A of six decoupled second-order systems in the interleaved state order [q_i, dq_i]."""
    A = np.zeros((12, 12))
    for i, (wi, zi) in enumerate(zip(w, zeta, strict=True)):
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2 * i] = -(wi**2)
        A[2 * i + 1, 2 * i + 1] = -2 * zi * wi
    return A


def test_modes_of_known_matrix() -> None:
    w = [3.0, 5.0, 7.0, 11.0, 13.0, 2.0]
    zeta = [0.1, 0.02, 0.3, 0.05, 0.2, 2.0]  # the last is overdamped: two real poles
    ms = modes(_lm(_oscillators(w, zeta)))
    assert len(ms) == 7
    for i in range(5):
        (m,) = [m for m in ms if m.eigenvalue.imag > 0 and abs(m.frequency_hz - w[i] / (2 * math.pi)) < 1e-9]
        assert m.damping_ratio == pytest.approx(zeta[i], rel=1e-9)
        assert m.states == (STATE_NAMES[2 * i],)  # only that coordinate moves
    real = sorted((m for m in ms if m.eigenvalue.imag == 0), key=lambda m: m.eigenvalue.real)
    r = np.roots([1.0, 2 * zeta[5] * w[5], w[5] ** 2])
    np.testing.assert_allclose([m.eigenvalue.real for m in real], np.sort(r), rtol=1e-12)
    assert all(m.damping_ratio == pytest.approx(1.0) and m.states == ("p_s",) for m in real)


def test_modes_of_unstable_real_pole() -> None:
    A = _oscillators([3.0, 5.0, 7.0, 11.0, 13.0, 2.0], [0.1] * 6)
    A[11, 10] = +4.0  # p_s'' = 4 p_s: poles +-2
    A[11, 11] = 0.0
    (m,) = [m for m in modes(_lm(A)) if m.eigenvalue.real > 0]
    assert m.eigenvalue == pytest.approx(2.0)
    assert m.damping_ratio == pytest.approx(-1.0)  # -Re/|lambda|: negative for an unstable pole


def test_modes_keep_repeated_eigenvalues() -> None:
    ms = modes(_lm(_oscillators([3.0, 5.0, 7.0, 7.0, 13.0, 2.0], [0.1] * 6)))
    assert len(ms) == 6


def test_modes_of_reduced_model(model: Model, lin: LinearModel) -> None:
    r = lin.reduced(slice(0, 10), [0, 1])
    ms = modes(r)
    assert sum(1 if m.eigenvalue.imag == 0 else 2 for m in ms) == 10
