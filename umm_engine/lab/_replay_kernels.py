"""The replay's integration kernels: measured inputs through the lab model, sample by sample (numba).

One replay step (`advance`) takes the state from sample s to s + 1 by ``n_sub`` classical RK4 steps of
``h = Ts / n_sub``, the input u held over the sample (ZOH). In every RK4 stage:

- kinematic slider (mode 1): p_s, dp_s and ddp_s come from the cubic spline segment ``spl[s]``
  (``c0 + c1 tau + c2 tau^2 + c3 tau^3``, tau the time since sample s); the stage state takes p_s and dp_s
  from it and `_kernels.derivative` runs in SLIDER_KINEMATIC mode with ddp_s imposed; the drive force it
  returns is averaged over the sample;
- the compiled force-type effects (`builtin_effects.effect_forces`) are evaluated at the stage state and
  subtracted (left-hand side of eq 10).

`_kernels.rk4` is not used: it holds q_ext constant over the step and takes the slider acceleration from
the stepper law, where the replay re-evaluates the effects at every stage state and imposes the slider
from the spline at every stage time (and it is compiled with fused multiply-add, which the replay is not).

`run_free`, `run_horizon` and `run_observer` loop `advance` over a record; the user effects come in as a cfunc
of one fixed signature (`user`, its parameters `up`: umm_engine.model.effects.compiled), so these kernels are
compiled once for every user effect. `advance_python` (looped by `free_python`, `horizon_python`,
`observer_python`) is the slower Python path for user effects numba cannot compile; it mirrors `advance`
step for step (the tests hold them together).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np

from umm_engine.model import kernels as _k
from umm_engine.model.effects.builtin import effect_forces

if TYPE_CHECKING:
    from umm_engine.lab.lab_model import LabModel


@numba.njit(cache=True, nogil=True)
def _spline_state(spl, s, tau, xs):
    """Impose the kinematic slider at time tau into sample s: xs[10] = p_s, xs[11] = dp_s; returns ddp_s."""
    c0 = spl[s, 0]
    c1 = spl[s, 1]
    c2 = spl[s, 2]
    c3 = spl[s, 3]
    xs[10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
    xs[11] = c1 + tau * (2.0 * c2 + 3.0 * c3 * tau)
    return 2.0 * c2 + 6.0 * c3 * tau


@numba.njit(cache=True, nogil=True)
def _stage(xs, t, tau, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, dx, user, up, uu, xu):
    """dx at a stage: slider imposed from the spline (kinematic), effects' forces subtracted; returns f_s.

    The user effects (`user`, a cfunc of USER_SIGNATURE) see time t + tau, a copy of the stage state and the
    input uu (f_s NaN in kinematic mode), as the Python path gives them.
    """
    a = 0.0
    if mode == 1:
        a = _spline_state(spl, s, tau, xs)
    effect_forces(xs, fp, feff)
    for i in range(12):
        xu[i] = xs[i]
    user(t + tau, xu, uu, up, feff)
    for i in range(6):
        qext[i] = -feff[i]
    return _k.derivative(xs, u, qext, K_ext, mode, a, p, k, wm, wv, ddq, dx)


@numba.njit(cache=True, nogil=True)
def advance(x, s, t, u, mode, spl, fp, p, k, K_ext, h, n_sub, user, up, w):
    """Advance x in place from sample s (time t) to s + 1 (n_sub RK4 steps of h, u held); returns the mean f_s.

    w: the work arrays of `_scratch`.
    """
    wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs, uu, xu = w
    for j in range(3):
        uu[j] = u[j]
    if mode == 1:
        uu[2] = np.nan
    f_sum = 0.0
    for i in range(n_sub):
        t0 = i * h
        f1 = _stage(x, t, t0, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k1, user, up, uu, xu)
        for j in range(12):
            xs[j] = x[j] + 0.5 * h * k1[j]
        f2 = _stage(
            xs, t, t0 + 0.5 * h, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k2, user, up, uu, xu
        )
        for j in range(12):
            xs[j] = x[j] + 0.5 * h * k2[j]
        f3 = _stage(
            xs, t, t0 + 0.5 * h, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k3, user, up, uu, xu
        )
        for j in range(12):
            xs[j] = x[j] + h * k3[j]
        f4 = _stage(xs, t, t0 + h, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k4, user, up, uu, xu)
        for j in range(12):
            x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        f_sum += (f1 + 2.0 * f2 + 2.0 * f3 + f4) / 6.0
    if mode == 1:
        _spline_state(spl, s, n_sub * h, x)
    return f_sum / n_sub


@numba.njit(cache=True, nogil=True)
def _scratch():
    """Work arrays of `advance`: M (6x6), kernel scratch (5x6), ddq, F_eff, q_ext, four RK4 stages, stage state,
    the user effects' input and state copy."""
    return (
        np.empty((6, 6)),
        np.empty((5, 6)),
        np.empty(6),
        np.empty(6),
        np.empty(6),
        np.empty(12),
        np.empty(12),
        np.empty(12),
        np.empty(12),
        np.empty(12),
        np.empty(3),
        np.empty(12),
    )


@numba.njit(cache=True, nogil=True)
def run_free(x0, t, u, mode, spl, fp, p, k, K_ext, h, n_sub, user, up, out_x, out_f):
    """Free run over all samples; returns the number of samples with a finite state."""
    n = u.shape[0]
    w = _scratch()
    x = x0.copy()
    for s in range(n):
        for j in range(12):
            out_x[s, j] = x[j]
        if s == n - 1:
            break
        out_f[s] = advance(x, s, t[s], u[s], mode, spl, fp, p, k, K_ext, h, n_sub, user, up, w)
        for j in range(12):
            if not np.isfinite(x[j]):
                return s + 1
    out_f[n - 1] = out_f[n - 2] if n > 1 else 0.0
    return n


@numba.njit(cache=True, nogil=True)
def run_horizon(X0, K, t, u, mode, spl, fp, p, k, K_ext, h, n_sub, user, up, out_x):
    """K-step-ahead prediction: out_x[j] = state after K samples from X0[j - K] (j < K: from X0[0], j steps)."""
    n = u.shape[0]
    w = _scratch()
    x = X0[0].copy()
    for j in range(min(K + 1, n)):
        for i in range(12):
            out_x[j, i] = x[i]
        if j < n - 1:
            advance(x, j, t[j], u[j], mode, spl, fp, p, k, K_ext, h, n_sub, user, up, w)
    for j in range(K + 1, n):
        s0 = j - K
        for i in range(12):
            x[i] = X0[s0, i]
        for s in range(s0, j):
            advance(x, s, t[s], u[s], mode, spl, fp, p, k, K_ext, h, n_sub, user, up, w)
        for i in range(12):
            out_x[j, i] = x[i]
    return n


@numba.njit(cache=True, nogil=True)
def run_observer(x0, t, u, Y, out_idx, L, mode, spl, fp, p, k, K_ext, h, n_sub, user, up, out_x):
    """Fixed-gain observer: at each sample x += L (y - x[out_idx]), store, then advance the nonlinear model."""
    n = u.shape[0]
    ny = out_idx.shape[0]
    w = _scratch()
    innov = np.empty(ny)
    x = x0.copy()
    for s in range(n):
        for i in range(ny):
            innov[i] = Y[s, i] - x[out_idx[i]]
        for r in range(12):
            acc = 0.0
            for i in range(ny):
                acc += L[r, i] * innov[i]
            x[r] += acc
        for r in range(12):
            out_x[s, r] = x[r]
        if s < n - 1:
            advance(x, s, t[s], u[s], mode, spl, fp, p, k, K_ext, h, n_sub, user, up, w)
            for r in range(12):
                if not np.isfinite(x[r]):
                    return s + 1
    return n


def advance_python(
    model: LabModel,
    t_s: float,
    x: np.ndarray,
    s: int,
    u: np.ndarray,
    mode: int,
    spl: np.ndarray,
    fp: np.ndarray,
    p: np.ndarray,
    k: np.ndarray,
    K_ext: np.ndarray,
    h: float,
    n_sub: int,
) -> float:
    """`advance` with the model's user effects added at every stage (t_s: the time of sample s)."""
    customs = model.custom_effects
    u_custom = u.copy()
    if mode == 1:
        u_custom[2] = np.nan
    wm, wv, ddq, feff = np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(6)

    def stage(xs: np.ndarray, tau: float) -> tuple[np.ndarray, float]:
        a = 0.0
        if mode == 1:
            a = _spline_state(spl, s, tau, xs)
        f_eff = effect_forces(xs, fp, feff).copy()
        for e in customs:
            f_eff += e.custom(t_s + tau, xs.copy(), u_custom.copy(), e.values)
        dx = np.empty(12)
        f = _k.derivative(xs, u, -f_eff, K_ext, mode, a, p, k, wm, wv, ddq, dx)
        return dx, f

    f_sum = 0.0
    for i in range(n_sub):
        t0 = i * h
        k1, f1 = stage(x, t0)
        k2, f2 = stage(x + 0.5 * h * k1, t0 + 0.5 * h)
        k3, f3 = stage(x + 0.5 * h * k2, t0 + 0.5 * h)
        k4, f4 = stage(x + h * k3, t0 + h)
        x += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        f_sum += (f1 + 2.0 * f2 + 2.0 * f3 + f4) / 6.0
    if mode == 1:
        _spline_state(spl, s, n_sub * h, x)
    return f_sum / n_sub


def free_python(model, x0, t, u, mode, spl, fp, p, k, K_ext, h, n_sub, out_x, out_f) -> int:
    """`run_free` on the Python path (the model's user effects in Python)."""
    n = u.shape[0]
    x = x0.copy()
    for s in range(n):
        out_x[s] = x
        if s == n - 1:
            break
        out_f[s] = advance_python(model, t[s], x, s, u[s], mode, spl, fp, p, k, K_ext, h, n_sub)
        if not np.all(np.isfinite(x)):
            return s + 1
    out_f[n - 1] = out_f[n - 2] if n > 1 else 0.0
    return n


def observer_python(model, x0, t, u, Y, out_idx, L, mode, spl, fp, p, k, K_ext, h, n_sub, out_x) -> int:
    """`run_observer` on the Python path."""
    n = u.shape[0]
    x = x0.copy()
    for s in range(n):
        x += L @ (Y[s] - x[out_idx])
        out_x[s] = x
        if s < n - 1:
            advance_python(model, t[s], x, s, u[s], mode, spl, fp, p, k, K_ext, h, n_sub)
            if not np.all(np.isfinite(x)):
                return s + 1
    return n


def horizon_python(model, X0, K, t, u, mode, spl, fp, p, k, K_ext, h, n_sub, out_x) -> None:
    """`run_horizon` on the Python path."""
    n = u.shape[0]
    x = X0[0].copy()
    for j in range(min(K + 1, n)):
        out_x[j] = x
        if j < n - 1:
            advance_python(model, t[j], x, j, u[j], mode, spl, fp, p, k, K_ext, h, n_sub)
    for j in range(K + 1, n):
        x = X0[j - K].copy()
        for s in range(j - K, j):
            advance_python(model, t[s], x, s, u[s], mode, spl, fp, p, k, K_ext, h, n_sub)
        out_x[j] = x
