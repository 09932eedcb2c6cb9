"""Linearised output sensitivities dy/dtheta of effect parameters along a replayed trajectory, and screening.

The sensitivity S = dx/dtheta of the replay's state obeys the sensitivity equation dS/dt = A(t) S + G(t),
with A = df/dx of eq 12 and G = df/dtheta at fixed state, both along the replayed trajectory (the model
linearised about the trajectory, eq 13 at every sample, not about one equilibrium). Over each sample A and G
are taken at the sample's midpoint (the mean of its end states, the kinematic slider from its spline) and
held, so the step is exact for that linear system: S_{k+1} = Phi S_k + Gamma G with Phi = exp(A Ts) and
Gamma = int_0^Ts exp(A s) ds (Taylor series; |lambda| Ts < 0.7 at 100 Hz). A and G are finite differences of
the engine's compiled derivative (`kernels.derivative`, with the effects' forces), so every kind of effect is
covered the same way: forces through fp, parameter effects through p, input effects through the acting input
series (B u), a kinematic p_s offset through the imposed slider, sensor offsets directly on the outputs.
The initial state is held (as `diagnose` holds it), so S(0) = 0. One numba pass prices all columns at once
(about one replay's cost); `linear_step` is the Gauss-Newton estimate of a candidate from its columns
(`umm_engine.lab.refine` iterates it on the nonlinear replay).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from scipy.interpolate import CubicSpline

from umm_engine.lab.catalog import CATALOG, CHANNEL_STATE_INDEX, EffectError, LabModel, effect_forces
from umm_engine.lab.measurement import Measurement
from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import linear_coefficients

#: Relative finite-difference step of a parameter (times its typical magnitude) and of a state.
PARAM_STEP = 1e-4
STATE_STEP = 1e-6
_TAYLOR_TERMS = 8


@numba.njit(cache=True, nogil=True)
def _f(x, u, mode, a, fp, p, k, K_ext, wm, wv, ddq, feff, qext, dx):
    """dx/dt of the replay at state x (effects' forces subtracted, the kinematic slider's ddp_s = a)."""
    effect_forces(x, fp, feff)
    for i in range(6):
        qext[i] = -feff[i]
    _k.derivative(x, u, qext, K_ext, mode, a, p, k, wm, wv, ddq, dx)


@numba.njit(cache=True, nogil=True)
def _slider(spl, s, tau, x):
    """Impose the kinematic slider of spline segment s at time tau into x; returns ddp_s."""
    c0, c1, c2, c3 = spl[s, 0], spl[s, 1], spl[s, 2], spl[s, 3]
    x[10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
    x[11] = c1 + tau * (2.0 * c2 + 3.0 * c3 * tau)
    return 2.0 * c2 + 6.0 * c3 * tau


@numba.njit(cache=True, nogil=True)
def _forcing(x, a, s, mode, U, fp, p, k, K_ext, UP, FPP, PP, KP, DPS, delta, n_free, G, f0, f1, xp, work):
    """G = df/dtheta (12, m) at state x by forward differences, every column's model perturbed alone."""
    wm, wv, ddq, feff, qext = work
    m = delta.shape[0]
    _f(x, U[s], mode, a, fp, p, k, K_ext, wm, wv, ddq, feff, qext, f0)
    for j in range(m):
        for r in range(12):
            xp[r] = x[r]
        if mode == 1:
            xp[10] += DPS[j] * delta[j]
        _f(xp, UP[j, s], mode, a, FPP[j], PP[j], KP[j], K_ext, wm, wv, ddq, feff, qext, f1)
        for r in range(12):
            G[r, j] = (f1[r] - f0[r]) / delta[j] if r < n_free else 0.0


@numba.njit(cache=True, nogil=True)
def _mm(a, b, out, nf):
    """out[:nf] = a[:nf, :nf] @ b[:nf] (no allocation; the rows and columns past nf are the imposed slider's)."""
    m = b.shape[1]
    for i in range(nf):
        for j in range(m):
            acc = 0.0
            for q in range(nf):
                acc += a[i, q] * b[q, j]
            out[i, j] = acc


@numba.njit(cache=True, nogil=True)
def _expv(At, V, T, W, nf):
    """V[:nf] <- exp(At) V[:nf] by the Taylor series (T, W scratch of V's shape)."""
    m = V.shape[1]
    for r in range(nf):
        for j in range(m):
            T[r, j] = V[r, j]
    for i in range(1, _TAYLOR_TERMS):
        _mm(At, T, W, nf)
        for r in range(nf):
            for j in range(m):
                T[r, j] = W[r, j] / i
                V[r, j] += T[r, j]


@numba.njit(cache=True, nogil=True)
def _sensitivity_pass(X, U, mode, spl, Ts, fp, p, k, K_ext, UP, FPP, PP, KP, DPS, delta, simpson, out_S):
    """Propagate S (N, 12, m) along X (N, 12); column j's model: UP[j] (N, 3), FPP[j], PP[j], KP[j], DPS[j].

    Per sample (the input of the sample held): the midpoint state by cubic Hermite interpolation of the end
    states, A there, held (Phi = exp(A Ts)); the forcing G convolved by Simpson's rule,
    S+ = Phi S + Ts/6 (Phi G0 + 4 exp(A Ts/2) Gm + G1), with G at the start, midpoint and end (`simpson`)
    or at the midpoint alone (G0 = G1 = Gm: a third of the cost, for screening).
    """
    n = X.shape[0]
    m = delta.shape[0]
    work = (np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(6), np.empty(6))
    wm, wv, ddq, feff, qext = work
    f0, f1, xm, xp, xs, xe = np.empty(12), np.empty(12), np.empty(12), np.empty(12), np.empty(12), np.empty(12)
    fs, fe = np.empty(12), np.empty(12)
    A = np.zeros((12, 12))
    G0, Gm, G1 = np.zeros((12, m)), np.zeros((12, m)), np.zeros((12, m))
    S = np.zeros((12, m))
    S2, T1, T2 = np.zeros((12, m)), np.zeros((12, m)), np.zeros((12, m))
    At, term, term2, Ph, Phi = (
        np.empty((12, 12)),
        np.empty((12, 12)),
        np.empty((12, 12)),
        np.empty((12, 12)),
        np.empty((12, 12)),
    )
    n_free = 10 if mode == 1 else 12
    for j in range(m):
        if mode == 1:
            S[10, j] = DPS[j]
        for r in range(12):
            out_S[0, r, j] = S[r, j]
    for s in range(n - 1):
        for i in range(12):
            xs[i] = X[s, i]
            xe[i] = X[s + 1, i]
        a0 = _slider(spl, s, 0.0, xs) if mode == 1 else 0.0
        a1 = _slider(spl, s, Ts, xe) if mode == 1 else 0.0
        if simpson:
            _forcing(xs, a0, s, mode, U, fp, p, k, K_ext, UP, FPP, PP, KP, DPS, delta, n_free, G0, fs, f1, xp, work)
            _forcing(xe, a1, s, mode, U, fp, p, k, K_ext, UP, FPP, PP, KP, DPS, delta, n_free, G1, fe, f1, xp, work)
        else:
            _f(xs, U[s], mode, a0, fp, p, k, K_ext, wm, wv, ddq, feff, qext, fs)
            _f(xe, U[s], mode, a1, fp, p, k, K_ext, wm, wv, ddq, feff, qext, fe)
        for i in range(12):
            xm[i] = 0.5 * (xs[i] + xe[i]) + 0.125 * Ts * (fs[i] - fe[i])
        a = _slider(spl, s, 0.5 * Ts, xm) if mode == 1 else 0.0
        _forcing(xm, a, s, mode, U, fp, p, k, K_ext, UP, FPP, PP, KP, DPS, delta, n_free, Gm, f0, f1, xp, work)
        if not simpson:
            G0[:, :] = Gm
            G1[:, :] = Gm
        A[:, :] = 0.0
        for i in range(n_free):
            h = STATE_STEP * (1.0 + abs(xm[i]))
            for r in range(12):
                xp[r] = xm[r]
            xp[i] += h
            _f(xp, U[s], mode, a, fp, p, k, K_ext, wm, wv, ddq, feff, qext, f1)
            for r in range(n_free):
                A[r, i] = (f1[r] - f0[r]) / h
        # exp(A Ts / 2) by its Taylor series (|A Ts / 2| < 0.35 at 100 Hz), on the n_free integrated states (a
        # kinematic slider's rows and columns of A are zero): formed once (many columns) or applied to them.
        for r in range(n_free):
            for c in range(n_free):
                At[r, c] = A[r, c] * (0.5 * Ts)
        if m > 3:
            for r in range(n_free):
                for c in range(n_free):
                    term[r, c] = 1.0 if r == c else 0.0
                    Ph[r, c] = term[r, c]
            for i in range(1, _TAYLOR_TERMS):
                _mm(term, At, term2, n_free)
                for r in range(n_free):
                    for c in range(n_free):
                        term[r, c] = term2[r, c] / i
                        Ph[r, c] += term[r, c]
            _mm(Ph, Ph, Phi, n_free)
            _mm(Phi, S, S2, n_free)
            _mm(Phi, G0, T1, n_free)
            _mm(Ph, Gm, T2, n_free)
            for r in range(n_free):
                for j in range(m):
                    S[r, j] = S2[r, j] + (Ts / 6.0) * (T1[r, j] + 4.0 * T2[r, j] + G1[r, j])
        else:
            # S+ = Ph (Ph (S + Ts/6 G0) + 4 Ts/6 Gm) + Ts/6 G1, each Ph applied as its series to the columns.
            for r in range(n_free):
                for j in range(m):
                    S2[r, j] = S[r, j] + (Ts / 6.0) * G0[r, j]
            _expv(At, S2, T1, T2, n_free)
            for r in range(n_free):
                for j in range(m):
                    S2[r, j] += 4.0 * (Ts / 6.0) * Gm[r, j]
            _expv(At, S2, T1, T2, n_free)
            for r in range(n_free):
                for j in range(m):
                    S[r, j] = S2[r, j] + (Ts / 6.0) * G1[r, j]
        if mode == 1:
            for j in range(m):
                S[10, j] = DPS[j]
                S[11, j] = 0.0
        for j in range(m):
            for r in range(12):
                out_S[s + 1, r, j] = S[r, j]
    return n


@dataclass(frozen=True, eq=False)
class Sensitivities:
    """dy/dtheta per output channel along one trajectory: `columns[c]` is (N, m), theta in SI units."""

    params: tuple[tuple[str, str], ...]  #: (effect, parameter) of each column
    theta: np.ndarray  #: (m,) the values they were taken at
    columns: dict[str, np.ndarray]

    def matrix(self, scales: dict[str, float], rows: slice = slice(None), cols: Sequence[int] | None = None):
        """Stacked scaled Jacobian of the residual's model part (channels in `scales`' order), (rows x channels, m)."""
        cols = list(range(len(self.params))) if cols is None else list(cols)
        return np.concatenate([self.columns[c][rows][:, cols] / scales[c] for c in scales])


def with_param(model: LabModel, effect: str, param: str, value: float) -> LabModel:
    """`model` with one parameter of `effect` set to `value` (the effect switched on if it is not)."""
    active = model.effect(effect)
    values = dict(active.values) if active is not None else {}
    values[param] = value
    return model.with_effect(effect, **values)


def output_sensitivities(
    meas: Measurement,
    model: LabModel,
    x: np.ndarray,
    params: Sequence[tuple[str, str]],
    accurate: bool = True,
) -> Sensitivities:
    """dy/dtheta (SI) of `meas`' output channels for catalog parameters `params` of `model` along its replay x.

    x: (N, 12) the replayed state of `model` on `meas` (free run, initial state held). Each parameter is
    perturbed by PARAM_STEP x its typical magnitude (towards the inside of its bounds); an effect that is not
    active in `model` is linearised about its off value. User (Python) effects active in `model` shape the
    trajectory x but are not differentiated (A leaves their forces out): the sensitivities are then
    approximate, which costs a fit using them iterations, not its answer. accurate=False: the forcing at
    each sample's midpoint only (about a third of the cost with many columns; a few per cent less exact),
    for screening.
    """
    x = np.ascontiguousarray(x, dtype=float)
    if x.ndim != 2 or x.shape != (meas.n, 12):
        raise ValueError(f"x: shape {x.shape}, must be ({meas.n}, 12), the replayed state of this record")
    c = meas.columns
    mode = 1 if meas.slider_mode == "kinematic" else 0
    u_meas = np.column_stack([c["tau_p1"], c["tau_p2"], c["f_s"] if mode == 0 else np.zeros(meas.n)]).astype(float)
    spl = np.ascontiguousarray(CubicSpline(meas.t, c["p_s"]).c[::-1].T) if mode == 1 else np.zeros((1, 4))
    spl = spl.copy()
    if mode == 1:
        spl[:, 0] -= model.bias().get("p_s", 0.0)

    def prep(mdl: LabModel) -> tuple:
        p_obj = mdl.params()
        u = np.ascontiguousarray(mdl.transform_inputs(meas.t, u_meas))
        return u, mdl.force_vector(), p_obj.vector(), linear_coefficients(p_obj)

    u0, fp0, p0, k0 = prep(model)
    m = len(params)
    UP = np.empty((m, meas.n, 3))
    FPP = np.empty((m, len(fp0)))
    PP = np.empty((m, len(p0)))
    KP = np.empty((m, len(k0)))
    DPS = np.zeros(m)
    delta = np.empty(m)
    theta = np.empty(m)
    direct: dict[int, str] = {}
    for j, (effect, param) in enumerate(params):
        active = model.effect(effect)
        spec = active.spec if active is not None else CATALOG.get(effect)
        if spec is None:
            raise EffectError(f"output_sensitivities: effect {effect!r} is not a catalog effect")
        ps = spec.param(param)
        value = model.value(effect, param)
        step = PARAM_STEP * abs(ps.scale) if ps.scale else PARAM_STEP
        if value + step > ps.upper:
            step = -step
        theta[j], delta[j] = value, step
        if effect == "sensor_bias":
            if param in meas.output_channels:
                direct[j] = param
            elif param == "p_s" and mode == 1:
                DPS[j] = -1.0  # the true slider is measured - offset
        new = with_param(model, effect, param, value + step)
        UP[j], FPP[j], PP[j], KP[j] = prep(new)
    # An offset on a measured channel moves that output only (the initial state is held): not propagated.
    dyn = np.array([j for j in range(m) if j not in direct], dtype=np.int64)
    S = np.zeros((meas.n, 12, m))
    if dyn.size:
        K_ext = np.ascontiguousarray(model.K_ext())
        Sd = np.zeros((meas.n, 12, dyn.size))
        UPd, FPd, PPd, KPd = (np.ascontiguousarray(a[dyn]) for a in (UP, FPP, PP, KP))
        _sensitivity_pass(
            x, u0, mode, spl, meas.Ts, fp0, p0, k0, K_ext, UPd, FPd, PPd, KPd, DPS[dyn], delta[dyn], accurate, Sd
        )
        S[:, :, dyn] = Sd
    cols = {}
    for ch in meas.output_channels:
        Y = S[:, CHANNEL_STATE_INDEX[ch], :].copy()
        for j, name in direct.items():
            if name == ch:
                Y[:, j] += 1.0
        cols[ch] = Y
    return Sensitivities(tuple(params), theta, cols)


def linear_step(
    J: np.ndarray, r: np.ndarray, theta: np.ndarray, lower: np.ndarray, upper: np.ndarray, typical: np.ndarray
) -> np.ndarray:
    """Gauss-Newton estimate theta + d minimising ||r - J d|| within [lower, upper] (columns scaled by typical).

    Bounded least squares by active sets on the normal equations (a candidate has 1-6 parameters): solve for
    the free parameters, pin the one furthest outside its bound, repeat; then release a pinned parameter whose
    gradient points inside. No BLAS call on the long dimension beyond forming J^T J once.
    """
    Js = np.asarray(J, dtype=float) * typical
    lo = np.minimum((lower - theta) / typical, 0.0)
    hi = np.maximum((upper - theta) / typical, 0.0)
    H = np.einsum("ij,ik->jk", Js, Js)
    g = np.einsum("ij,i->j", Js, r)
    k = len(g)
    x = np.zeros(k)
    pinned = np.zeros(k, dtype=bool)
    for _ in range(4 * k + 4):
        free = ~pinned
        x_try = x.copy()
        if np.any(free):
            Hf = H[np.ix_(free, free)] + 1e-12 * (np.trace(H) + 1e-300) * np.eye(int(free.sum()))
            x_try[free] = np.linalg.solve(Hf, g[free] - H[np.ix_(free, pinned)] @ x[pinned])
        over = np.maximum(x_try - hi, 0.0) + np.maximum(lo - x_try, 0.0)
        if np.any(over > 0):
            j = int(np.argmax(over))
            x = x_try
            x[j] = np.clip(x[j], lo[j], hi[j])
            pinned[j] = True
            continue
        x = x_try
        grad = g - H @ x  # descent direction of the cost for each parameter
        release = pinned & (((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0)))
        if not np.any(release):
            break
        pinned[int(np.flatnonzero(release)[0])] = False
    return theta + np.clip(x, lo, hi) * typical
