"""The symbolic derivation, the generated code and the compiled kernels agree (umm_engine/model/derive.py)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

sp = pytest.importorskip("sympy")

from umm_engine.model import _generated as gen  # noqa: E402
from umm_engine.model import derive  # noqa: E402
from umm_engine.model import kernels as kern  # noqa: E402
from umm_engine.model.dynamics import Model, linear_coefficients  # noqa: E402
from umm_engine.model.params import table1  # noqa: E402

N_SAMPLES = 8


@pytest.fixture(scope="module")
def sym() -> dict:
    return derive.derive()  # cached; ~8 s


def _random_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A random state, a random vector a and random (not Table 1) parameters, every entry nonzero."""
    q = np.concatenate([rng.uniform(-0.1, 0.1, 1), rng.uniform(-np.pi, np.pi, 4), rng.uniform(-0.3, 0.3, 1)])
    dq = rng.uniform(-3.0, 3.0, 6)
    a = rng.uniform(-5.0, 5.0, 6)
    p = table1().vector() * rng.uniform(0.5, 1.5, len(gen.PARAM_NAMES))
    # Table 1 has zero offsets (z_p0k, x_pc0, z_pc0, x_s0, z_s0, p_mx, p_my); make them generic.
    for name in ("r_p01_z", "r_p02_z", "r_pc0_x", "r_pc0_z", "r_s0_x", "r_s0_z", "p_mx", "p_my"):
        p[gen.PARAM_NAMES.index(name)] = rng.uniform(-0.1, 0.1)
    return q, dq, a, p


@pytest.fixture(scope="module")
def lambdified(sym: dict) -> dict:
    args = [*sym["q"], *sym["dq"], *sym["a"], *(sym["P"][n] for n in derive.PARAM_NAMES)]
    keys = ("kinetic", "potential", "M", "C", "G", "p_e", "dMa_dq", "dC_dq", "dC_ddq", "dG_dq")
    return {k: sp.lambdify(args, sym[k], modules="numpy", cse=True) for k in keys}


def _lam(lambdified: dict, key: str, q, dq, a, p) -> np.ndarray:
    return np.asarray(lambdified[key](*q, *dq, *a, *p), dtype=float)


def test_symbolic_model_parameter_names_match_generated() -> None:
    assert derive.PARAM_NAMES == gen.PARAM_NAMES
    assert derive.Q_NAMES == gen.Q_NAMES


def test_symbolic_mass_matrix_is_hessian_of_kinetic_energy(sym: dict) -> None:
    """KE is exactly quadratic in dq: KE == 1/2 dq' M dq symbolically (checked at a random point)."""
    rng = np.random.default_rng(7)
    q, dq, _, p = _random_case(rng)
    subs = dict(zip(sym["q"], q, strict=True)) | dict(zip(sym["dq"], dq, strict=True))
    subs |= {sym["P"][n]: v for n, v in zip(derive.PARAM_NAMES, p, strict=True)}
    ke = float(sym["kinetic"].xreplace(subs))
    M = np.array(sym["M"].xreplace(subs), dtype=float)
    assert ke == pytest.approx(0.5 * dq @ M @ dq, rel=1e-12)


def test_committed_generated_file_equals_generate() -> None:
    """_generated.py is exactly what `python -m umm_engine.model.derive` writes (slow: ~20 s)."""
    assert derive.generated_path().read_text() == derive.generate()


@pytest.mark.parametrize(
    ("name", "key", "args"),
    [
        ("kinetic_energy", "kinetic", ("q", "dq", "p")),
        ("potential_energy", "potential", ("q", "p")),
        ("mass_matrix", "M", ("q", "p")),
        ("coriolis", "C", ("q", "dq", "p")),
        ("gravity", "G", ("q", "p")),
        ("end_effector", "p_e", ("q", "p")),
        ("d_mass_a", "dMa_dq", ("q", "a", "p")),
        ("d_coriolis_dq", "dC_dq", ("q", "dq", "p")),
        ("d_coriolis_ddq", "dC_ddq", ("q", "dq", "p")),
        ("d_gravity_dq", "dG_dq", ("q", "p")),
    ],
)
def test_generated_function_matches_sympy(lambdified: dict, name: str, key: str, args: tuple) -> None:
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    fn = getattr(gen, name)
    for _ in range(N_SAMPLES):
        q, dq, a, p = _random_case(rng)
        values = {"q": q, "dq": dq, "a": a, "p": p}
        want = _lam(lambdified, key, q, dq, a, p)
        call = [values[n] for n in args]
        if want.ndim == 0:
            got = np.asarray(fn(*call))
        else:
            shape = want.shape if want.shape[-1] != 1 else (want.shape[0],)
            want = want.reshape(shape)
            got = fn(*call, np.full(shape, np.nan))
        scale = max(np.max(np.abs(want)), 1e-300)
        err = np.max(np.abs(got - want)) / scale
        assert err < 1e-12, f"{name}: relative error {err:.2e}"


# ---------------------------------------------------------------- compiled kernels vs .py_func


_GEN_KERNELS = [
    ("kinetic_energy", ("q", "dq", "p"), None),
    ("potential_energy", ("q", "p"), None),
    ("mass_matrix", ("q", "p"), (6, 6)),
    ("coriolis", ("q", "dq", "p"), (6,)),
    ("gravity", ("q", "p"), (6,)),
    ("end_effector", ("q", "p"), (3,)),
    ("d_mass_a", ("q", "a", "p"), (6, 6)),
    ("d_coriolis_dq", ("q", "dq", "p"), (6, 6)),
    ("d_coriolis_ddq", ("q", "dq", "p"), (6, 6)),
    ("d_gravity_dq", ("q", "p"), (6, 6)),
]


@pytest.mark.parametrize(("name", "args", "shape"), _GEN_KERNELS)
def test_generated_kernel_jit_matches_py_func(name: str, args: tuple, shape: tuple | None) -> None:
    rng = np.random.default_rng(11)
    kernel = getattr(kern, name)
    for _ in range(N_SAMPLES):
        q, dq, a, p = _random_case(rng)
        values = {"q": q, "dq": dq, "a": a, "p": p}
        call = [values[n] for n in args]
        if shape is None:
            got, want = kernel(*call), kernel.py_func(*call)
        else:
            got, want = kernel(*call, np.empty(shape)), kernel.py_func(*call, np.empty(shape))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))


def _random_state(rng: np.random.Generator) -> np.ndarray:
    q, dq, _, _ = _random_case(rng)
    x = np.empty(12)
    x[0::2], x[1::2] = q, dq
    return x


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


def _dynamics_both(fn, q: np.ndarray, dq: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, h) from `dynamics(q, dq, p, M, h)` or from `dynamics_state(x, p, M) -> h`."""
    M, h = np.full((6, 6), np.nan), np.full(6, np.nan)
    if fn.__name__ == "dynamics_state":
        x = np.empty(12)
        x[0::2], x[1::2] = q, dq
        h[:] = fn(x, p, M)
    else:
        fn(q, dq, p, M, h)
    return M, h


_DYNAMICS = [(name, jit) for name in ("dynamics", "dynamics_state") for jit in (True, False)]


@pytest.mark.parametrize(("name", "jit"), _DYNAMICS)
def test_dynamics_matches_mass_matrix_coriolis_gravity(name: str, jit: bool) -> None:
    """The hot path (`dynamics`, `dynamics_state`: projected Newton-Euler form, derive_structured) gives
    M and h = C + G of the expanded Lagrangian functions to 1e-12 of their size, at generic parameters
    and states far from the operating point: angles up to +-20 rad, rates up to +-20 rad/s."""
    fn = getattr(kern, name) if jit else getattr(kern, name).py_func
    rng = np.random.default_rng(12)
    for n in range(4 * N_SAMPLES):
        q, dq, _, p = _random_case(rng)
        if n % 2:
            q[1:5] = rng.uniform(-20.0, 20.0, 4)
            dq = rng.uniform(-20.0, 20.0, 6)
        M, h = _dynamics_both(fn, q, dq, p)
        M_ref = gen.mass_matrix(q, p, np.empty((6, 6)))
        h_ref = gen.coriolis(q, dq, p, np.empty(6)) + gen.gravity(q, p, np.empty(6))
        assert np.max(np.abs(M - M_ref)) <= 1e-12 * np.max(np.abs(M_ref))
        assert np.max(np.abs(h - h_ref)) <= 1e-12 * np.max(np.abs(h_ref))
        assert np.array_equal(M, M.T)
        # the pendulums and the slider do not couple with one another: exact zeros (`_spd_solve_arrow` relies on it)
        assert M[3, 4] == M[3, 5] == M[4, 5] == 0.0


def test_dynamics_matches_sympy_lagrangian(lambdified: dict) -> None:
    """`dynamics` and `dynamics_state` against the lambdified sympy M and C + G of `derive()` (Lagrange)."""
    rng = np.random.default_rng(13)
    for _ in range(N_SAMPLES):
        q, dq, a, p = _random_case(rng)
        M_ref = _lam(lambdified, "M", q, dq, a, p)
        h_ref = (_lam(lambdified, "C", q, dq, a, p) + _lam(lambdified, "G", q, dq, a, p)).reshape(6)
        for fn in (gen.dynamics, gen.dynamics_state):
            M, h = _dynamics_both(fn, q, dq, p)
            assert np.max(np.abs(M - M_ref)) <= 1e-12 * np.max(np.abs(M_ref)), fn.__name__
            assert np.max(np.abs(h - h_ref)) <= 1e-12 * np.max(np.abs(h_ref)), fn.__name__


@pytest.mark.parametrize("name", ["dynamics", "dynamics_state"])
def test_dynamics_jit_matches_py_func(name: str) -> None:
    kernel = getattr(kern, name)
    rng = np.random.default_rng(15)
    for _ in range(N_SAMPLES):
        q, dq, _, p = _random_case(rng)
        M1, h1 = _dynamics_both(kernel, q, dq, p)
        M2, h2 = _dynamics_both(kernel.py_func, q, dq, p)
        np.testing.assert_allclose(M1, M2, rtol=1e-12, atol=1e-12 * np.abs(M2).max())
        np.testing.assert_allclose(h1, h2, rtol=1e-12, atol=1e-12 * np.abs(h2).max())


def test_dynamics_state_is_dynamics_at_the_state() -> None:
    rng = np.random.default_rng(14)
    for _ in range(N_SAMPLES):
        q, dq, _, p = _random_case(rng)
        M1, h1 = _dynamics_both(kern.dynamics, q, dq, p)
        M2, h2 = _dynamics_both(kern.dynamics_state, q, dq, p)
        np.testing.assert_allclose(M2, M1, rtol=1e-14, atol=1e-15 * np.abs(M1).max())
        np.testing.assert_allclose(h2, h1, rtol=1e-13, atol=1e-14 * np.abs(h1).max())


def test_symbolic_mass_matrix_pendulum_slider_block_is_diagonal(sym: dict) -> None:
    """M[3:, 3:] is diagonal in the Lagrangian derivation too (the structure the fast solver uses)."""
    assert sym["M"][3, 4] == 0 and sym["M"][3, 5] == 0 and sym["M"][4, 5] == 0


def test_linear_forces_jit_matches_py_func(model: Model) -> None:
    rng = np.random.default_rng(3)
    for _ in range(N_SAMPLES):
        q, dq = rng.normal(size=6), rng.normal(size=6)
        np.testing.assert_allclose(
            kern.linear_forces(q, dq, model.k, np.empty(6)),
            kern.linear_forces.py_func(q, dq, model.k, np.empty(6)),
            rtol=1e-14,
        )


@pytest.mark.parametrize("n", [5, 6])
def test_spd_solve_arrow_matches_numpy_and_py_func(n: int) -> None:
    """The arrow-structure solver (M[3:, 3:] diagonal) on M(q) of random states, and in place (out = b)."""
    rng = np.random.default_rng(40 + n)
    for _ in range(N_SAMPLES):
        q, dq, _, p = _random_case(rng)
        M, _ = _dynamics_both(kern.dynamics, q, dq, p)
        M0 = M.copy()
        b = rng.normal(size=6)
        want = np.linalg.solve(M[:n, :n], b[:n])
        for fn in (kern._spd_solve_arrow, kern._spd_solve_arrow.py_func):
            out = np.full(6, np.nan)
            fn(M, b, n, out)
            np.testing.assert_allclose(out[:n], want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
            inplace = b.copy()
            fn(M, inplace, n, inplace)
            np.testing.assert_allclose(inplace[:n], want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
            assert np.array_equal(M, M0)  # M is not overwritten
    # a generic SPD matrix with that structure, badly scaled like M (kg next to kg m^2)
    L = rng.normal(size=(6, 6))
    A = L @ L.T + 6 * np.eye(6)
    A[3:, 3:] = np.diag(np.diag(A)[3:] + 10.0)
    S = np.diag([10.0, 1.0, 0.1, 0.01, 0.01, 1.0])
    A = S @ A @ S
    b = rng.normal(size=6)
    out = np.empty(6)
    kern._spd_solve_arrow(A, b, n, out)
    np.testing.assert_allclose(A[:n, :n] @ out[:n], b[:n], rtol=1e-12, atol=1e-13)


def test_cholesky_solve_jit_matches_py_func_and_numpy() -> None:
    rng = np.random.default_rng(4)
    for n in (5, 6):
        L = rng.normal(size=(n, n))
        a = L @ L.T + n * np.eye(n)
        b = rng.normal(size=n)
        got = kern._cholesky_solve(a.copy(), b, n, np.empty(n))
        ref = kern._cholesky_solve.py_func(a.copy(), b, n, np.empty(n))
        np.testing.assert_allclose(got, ref, rtol=1e-12)
        np.testing.assert_allclose(got, np.linalg.solve(a, b), rtol=1e-10)


@pytest.mark.parametrize("mode", [kern.SLIDER_FORCE, kern.SLIDER_KINEMATIC])
def test_derivative_jit_matches_py_func(model: Model, mode: int) -> None:
    rng = np.random.default_rng(5 + mode)
    K_ext = np.zeros((6, 6))
    for _ in range(N_SAMPLES):
        x = _random_state(rng)
        u = rng.uniform(-3, 3, 3)
        q_ext = rng.uniform(-1, 1, 6)
        acc = rng.uniform(-2, 2)
        outs = []
        for fn in (kern.derivative, kern.derivative.py_func):
            dx = np.empty(12)
            f = fn(x, u, q_ext, K_ext, mode, acc, model.p, model.k, np.empty((6, 6)), np.empty((5, 6)), np.empty(6), dx)
            outs.append((dx, f))
        np.testing.assert_allclose(outs[0][0], outs[1][0], rtol=1e-11, atol=1e-11)
        assert outs[0][1] == pytest.approx(outs[1][1], rel=1e-11, abs=1e-11)


def test_jacobians_jit_matches_py_func(model: Model) -> None:
    rng = np.random.default_rng(6)
    for _ in range(N_SAMPLES):
        x = _random_state(rng)
        u = rng.uniform(-3, 3, 3)
        res = []
        for fn in (kern.jacobians, kern.jacobians.py_func):
            A, B = np.empty((12, 12)), np.empty((12, 3))
            fn(x, u, np.zeros(6), np.zeros((6, 6)), model.p, model.k, A, B)
            res.append((A, B))
        np.testing.assert_allclose(res[0][0], res[1][0], rtol=1e-10, atol=1e-10 * np.abs(res[1][0]).max())
        np.testing.assert_allclose(res[0][1], res[1][1], rtol=1e-10, atol=1e-12)


def _rk4_textbook(x, u, mode, v_s_cmd, tau_v, a_max, p, k, dt, n_steps):
    """Classical RK4 written out stage by stage, calling `derivative` (the reference for `rk4`)."""
    x = x.copy()
    q_ext, K_ext = np.zeros(6), np.zeros((6, 6))
    f_sum = 0.0

    def f(xx):
        dx = np.empty(12)
        a = kern.stepper_acceleration(xx[11], v_s_cmd, tau_v, a_max)
        force = kern.derivative(xx, u, q_ext, K_ext, mode, a, p, k, np.empty((6, 6)), np.empty((5, 6)), np.empty(6), dx)
        return dx, force

    for _ in range(n_steps):
        k1, f1 = f(x)
        k2, f2 = f(x + 0.5 * dt * k1)
        k3, f3 = f(x + 0.5 * dt * k2)
        k4, f4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        f_sum += (f1 + 2.0 * f2 + 2.0 * f3 + f4) / 6.0
    return x, f_sum / n_steps


@pytest.mark.parametrize("mode", [kern.SLIDER_FORCE, kern.SLIDER_KINEMATIC])
def test_rk4_jit_matches_py_func(model: Model, mode: int) -> None:
    """`rk4` (compiled, one stage call site, per-mode specialisation) against its Python form and
    against RK4 written out stage by stage."""
    rng = np.random.default_rng(8)
    x0 = _random_state(rng) * 0.1
    u = np.array([0.2, -0.1, 1.0])
    out = []
    for fn in (kern.rk4, kern.rk4.py_func, kern._rk4_steps.py_func):
        x = x0.copy()
        f = fn(x, u, np.zeros(6), np.zeros((6, 6)), mode, 0.1, 0.05, 2.0, model.p, model.k, 1e-3, 20)
        out.append((x, f))
    out.append(_rk4_textbook(x0, u, mode, 0.1, 0.05, 2.0, model.p, model.k, 1e-3, 20))
    for x, f in out[1:]:
        np.testing.assert_allclose(out[0][0], x, rtol=1e-11, atol=1e-12)
        assert out[0][1] == pytest.approx(f, rel=1e-10, abs=1e-12)


def test_rk4_propagates_nan() -> None:
    """A non-finite state stays non-finite through the compiled step (the simulator's divergence check)."""
    model = Model(table1())
    for mode in (kern.SLIDER_FORCE, kern.SLIDER_KINEMATIC):
        for bad in (np.nan, np.inf):
            x = np.zeros(12)
            x[3] = bad
            kern.rk4(x, np.zeros(3), np.zeros(6), np.zeros((6, 6)), mode, 0.0, 0.05, 2.0, model.p, model.k, 1e-3, 2)
            assert not np.all(np.isfinite(x))


def test_end_effector_path_matches_end_effector(model: Model) -> None:
    rng = np.random.default_rng(9)
    X = np.array([_random_state(rng) for _ in range(N_SAMPLES)])
    got = kern.end_effector_path(X, model.p, np.empty((len(X), 3)))
    np.testing.assert_array_equal(got, [model.end_effector(x) for x in X])


def test_stepper_acceleration_jit_matches_py_func() -> None:
    for args in [(0.0, 0.3, 0.05, 2.0), (0.3, 0.0, 0.05, 2.0), (0.1, 0.12, 0.05, 2.0)]:
        assert kern.stepper_acceleration(*args) == kern.stepper_acceleration.py_func(*args)
    assert kern.stepper_acceleration(0.0, 0.3, 0.05, 2.0) == 2.0  # saturates at a_max
    assert kern.stepper_acceleration(0.3, 0.0, 0.05, 2.0) == -2.0
    assert kern.stepper_acceleration(0.1, 0.12, 0.05, 2.0) == pytest.approx(0.4)  # (v_s_cmd - v)/tau


def test_linear_coefficients_order(model: Model) -> None:
    p = model.params
    np.testing.assert_array_equal(
        linear_coefficients(p), [p.K_z, p.K_a, p.K_b, p.K_za, p.B_z, p.B_a, p.B_b, p.B_p, p.B_s + p.mu_fs * p.m_s * p.g]
    )
