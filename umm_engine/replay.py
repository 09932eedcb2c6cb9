"""Replay measured inputs through the model (free run or K-step-ahead prediction), fast enough to fit with.

The model lab re-simulates a 30 s, 100 Hz record hundreds of times while fitting, so the replay is one
numba kernel (`_run_free`, `_run_horizon`) calling the engine's public kernels:

- classical RK4 at ``Ts / n_sub`` (1 ms at 100 Hz: 10 substeps per sample);
- the pendulum torques (and f_s in force mode) held over each sample (ZOH, as the rig applies its
  commands), after the model's input transforms (delay, lag, gain: `LabModel.transform_inputs`);
- the compiled force-type catalog effects (`catalog.effect_forces`) added inside every RK4 stage;
- the slider either **kinematic** (the rig's stepper: the measured p_s is imposed) or **force** (f_s is the
  input of eq 10). Kinematic: a cubic spline through the measured p_s samples (scipy CubicSpline,
  not-a-knot ends) gives p_s, dp_s and ddp_s at every stage time; the stage state takes p_s and dp_s from
  it and `_kernels.accelerations` runs in SLIDER_KINEMATIC mode with ddp_s imposed (the slider DOF is not
  integrated freely); the drive force that mode returns is reported as `Replay.f_s` (mean over each sample).
  A p_s sensor bias (sensor_bias effect) is removed from the measured p_s before it is imposed.

Initial state (``x0="fit"``, the default): first every coordinate from a local polynomial fit (degree 2
over the first `window` = 9 samples) of its measured samples, sensor biases removed: the position is the
fit's value, the velocity its derivative at the first sample (``x0="poly"`` stops here). Nothing assumes
the record starts at rest. That velocity estimate is noisy (1 % sensor noise gives ~0.03 rad/s on a
pendulum), and the lightly damped p_mz and beta modes carry such an error for seconds, so it is refined
by output error, as MATLAB's `compare` estimates initial conditions: Gauss-Newton (finite-difference
sensitivities, at most 3 iterations) on the replay of the first `X0_FIT_SAMPLES` = 50 samples (0.5 s),
each channel weighted by its noise level, with every coordinate kept within 3 standard errors of its
polynomial estimate (its error from the sensor noise or the local fit's misfit, combined with its
disagreement with a fit one degree higher, which is large when the record starts mid-motion), so the
initial state cannot absorb a model error. On the shared rig files this lifts the fit from 96-98.9 % to the
noise floor (98.96-99.00 %, the files carry 1 % noise). In kinematic mode p_s and dp_s come from the spline.

K-step-ahead prediction (``horizon=K``): the prediction at sample j starts from the state estimated at
sample j - K and runs K samples with the measured inputs (samples j < K: from the initial state, j steps).
The measured state has no velocities, and smoothing differentiation cannot give them here: the beta_m
mode (about 7.7 Hz) is sampled 13 times a period, so any polynomial differentiator short enough to follow
it amplifies the noise, and one long enough to smooth it is biased (measured on noise-free simulator
data, a causal degree-2 fit over 9 samples predicts beta_m one step ahead with a fit of 6 %). So the start
states come, causally, from a fixed-gain observer (estimator="observer", the default): the nonlinear
model itself runs over the record (same kernel, same inputs) and after every sample its state is
corrected by ``x += L (y_k - C x)``, with L the steady-state Kalman gain of the model linearised at the
initial state (force-type effects included: near rest a Coulomb friction acts as its tanh slope, and a gain
designed without it made the observer chatter; slider states imposed in kinematic mode),
measurement noise = each channel's noise level, process noise per sample = `OBSERVER_KAPPA` (0.1) x that
noise on positions and x noise / Ts on velocities. The state at j uses samples up to j only. On noise-free
simulator data every horizon reproduces the outputs (fit 100.00 %); on the nominal rig file the 1-, 5-,
20-step fits are 98.6-98.9 % (noise floor 99 %). ``estimator="savgol"`` instead takes positions and
velocities from a centred Savitzky-Golay fit (degree 4 over 9 samples; non-causal: it sees 4 samples
after the start), for comparison.

User (Python) effects run on a slower Python path (`compiled=False` forces it for any model); it
mirrors the kernel step for step and the tests hold the two together.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.interpolate import CubicSpline

from umm_engine import _kernels as _k
from umm_engine.catalog import CHANNEL_STATE_INDEX, LabModel, effect_forces
from umm_engine.measurement import Measurement
from umm_engine.model import linear_coefficients

#: Default RK4 substeps per sample (1 ms at 100 Hz).
N_SUB = 10
#: Local polynomial fit for state estimation: samples and degree.
WINDOW = 9
DEGREE = 2
#: Initial-state refinement: samples of output error used and Gauss-Newton iterations.
X0_FIT_SAMPLES = 50
X0_FIT_ITERATIONS = 3
#: Smallest noise level assumed on any coordinate, m or rad (finer than any encoder on the rig).
NOISE_FLOOR = 1e-7
#: Centred Savitzky-Golay differentiator of the "savgol" K-step estimator: samples, degree.
SAVGOL_WINDOW = 9
SAVGOL_DEGREE = 4
#: Observer process noise: kappa x the sensor noise per sample on positions, kappa x noise / Ts on velocities.
OBSERVER_KAPPA = 0.1
#: How far x0 may move from the polynomial estimate, in standard errors of that estimate.
X0_PRIOR_WIDTH = 3.0
_Q_CHANNELS = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s")


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """NRMSE fit as MATLAB's `compare` defines it: 100 (1 - ||y - y_hat|| / ||y - mean(y)||)."""
    y = np.asarray(y, dtype=float)
    den = np.linalg.norm(y - y.mean())
    return float(100.0 * (1.0 - np.linalg.norm(y - np.asarray(y_hat, dtype=float)) / den)) if den > 0 else float("nan")


@dataclass(frozen=True, eq=False)
class Replay:
    """The model's replay of one measurement (arrays read-only)."""

    t: np.ndarray  #: (N,) s, the measurement's time
    x: np.ndarray  #: (N, 12) model state at each sample (true state: no sensor bias)
    outputs: dict[str, np.ndarray]  #: model outputs per measured channel, sensor bias applied
    #: (N,) slider force. Kinematic: the drive force of the imposed motion, mean over [t_k, t_k+1) (the last
    #: sample repeats the one before; NaN with a horizon). Force: the acting f_s input.
    f_s: np.ndarray
    u: np.ndarray  #: (N, 3) acting inputs [tau_p1, tau_p2, f_s] after the input transforms (f_s NaN if kinematic)
    x0: np.ndarray  #: (12,) initial state used
    horizon: int | None
    slider_mode: str
    compiled: bool
    model: LabModel = field(repr=False)

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.outputs)

    def residuals(self, meas: Measurement) -> dict[str, np.ndarray]:
        """measured - model per channel."""
        return {c: meas.columns[c] - y for c, y in self.outputs.items()}

    def fit_percent(self, meas: Measurement) -> dict[str, float]:
        """MATLAB `compare` fit % per channel."""
        return {c: fit_percent(meas.columns[c], y) for c, y in self.outputs.items()}

    def nrmse(self, meas: Measurement) -> float:
        """Mean over the channels of ||y - y_hat|| / ||y - mean(y)||."""
        return float(np.mean([1.0 - f / 100.0 for f in self.fit_percent(meas).values()]))


# --- compiled kernels ------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _stage(xs, tau, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, dx):
    """dx at a stage: slider imposed from the spline (kinematic), effects' forces subtracted; returns f_s."""
    a = 0.0
    if mode == 1:
        c0 = spl[s, 0]
        c1 = spl[s, 1]
        c2 = spl[s, 2]
        c3 = spl[s, 3]
        xs[10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
        xs[11] = c1 + tau * (2.0 * c2 + 3.0 * c3 * tau)
        a = 2.0 * c2 + 6.0 * c3 * tau
    effect_forces(xs, fp, feff)
    for i in range(6):
        qext[i] = -feff[i]
    return _k.derivative(xs, u, qext, K_ext, mode, a, p, k, wm, wv, ddq, dx)


@numba.njit(cache=True, nogil=True)
def _advance(x, s, u, mode, spl, fp, p, k, K_ext, h, n_sub, wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs):
    """Advance x in place from sample s to s + 1 (n_sub RK4 steps of h, u held); returns the mean f_s."""
    f_sum = 0.0
    for i in range(n_sub):
        t0 = i * h
        f1 = _stage(x, t0, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k1)
        for j in range(12):
            xs[j] = x[j] + 0.5 * h * k1[j]
        f2 = _stage(xs, t0 + 0.5 * h, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k2)
        for j in range(12):
            xs[j] = x[j] + 0.5 * h * k2[j]
        f3 = _stage(xs, t0 + 0.5 * h, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k3)
        for j in range(12):
            xs[j] = x[j] + h * k3[j]
        f4 = _stage(xs, t0 + h, s, u, mode, spl, fp, p, k, K_ext, wm, wv, ddq, feff, qext, k4)
        for j in range(12):
            x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        f_sum += (f1 + 2.0 * f2 + 2.0 * f3 + f4) / 6.0
    if mode == 1:
        tau = n_sub * h
        x[10] = spl[s, 0] + tau * (spl[s, 1] + tau * (spl[s, 2] + tau * spl[s, 3]))
        x[11] = spl[s, 1] + tau * (2.0 * spl[s, 2] + 3.0 * spl[s, 3] * tau)
    return f_sum / n_sub


@numba.njit(cache=True, nogil=True)
def _scratch():
    """Work arrays of `_advance`: M (6x6), kernel scratch (5x6), ddq, F_eff, q_ext, four RK4 stages, stage state."""
    return (np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(6), np.empty(6),
            np.empty(12), np.empty(12), np.empty(12), np.empty(12), np.empty(12))


@numba.njit(cache=True, nogil=True)
def _run_free(x0, u, mode, spl, fp, p, k, K_ext, h, n_sub, out_x, out_f):
    """Free run over all samples; returns the number of samples with a finite state."""
    n = u.shape[0]
    wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs = _scratch()
    x = x0.copy()
    for s in range(n):
        for j in range(12):
            out_x[s, j] = x[j]
        if s == n - 1:
            break
        out_f[s] = _advance(x, s, u[s], mode, spl, fp, p, k, K_ext, h, n_sub, wm, wv, ddq, feff, qext,
                            k1, k2, k3, k4, xs)
        for j in range(12):
            if not np.isfinite(x[j]):
                return s + 1
    out_f[n - 1] = out_f[n - 2] if n > 1 else 0.0
    return n


@numba.njit(cache=True, nogil=True)
def _run_horizon(X0, K, u, mode, spl, fp, p, k, K_ext, h, n_sub, out_x):
    """K-step-ahead prediction: out_x[j] = state after K samples from X0[j - K] (j < K: from X0[0], j steps)."""
    n = u.shape[0]
    wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs = _scratch()
    x = X0[0].copy()
    for j in range(min(K + 1, n)):
        for i in range(12):
            out_x[j, i] = x[i]
        if j < n - 1:
            _advance(x, j, u[j], mode, spl, fp, p, k, K_ext, h, n_sub, wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs)
    for j in range(K + 1, n):
        s0 = j - K
        for i in range(12):
            x[i] = X0[s0, i]
        for s in range(s0, j):
            _advance(x, s, u[s], mode, spl, fp, p, k, K_ext, h, n_sub, wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs)
        for i in range(12):
            out_x[j, i] = x[i]
    return n


@numba.njit(cache=True, nogil=True)
def _run_observer(x0, u, Y, out_idx, L, mode, spl, fp, p, k, K_ext, h, n_sub, out_x):
    """Fixed-gain observer: at each sample x += L (y - x[out_idx]), store, then advance the nonlinear model."""
    n = u.shape[0]
    ny = out_idx.shape[0]
    wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs = _scratch()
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
            _advance(x, s, u[s], mode, spl, fp, p, k, K_ext, h, n_sub, wm, wv, ddq, feff, qext, k1, k2, k3, k4, xs)
            for r in range(12):
                if not np.isfinite(x[r]):
                    return s + 1
    return n


# --- Python reference path (user effects) ----------------------------------------------------------------


def _advance_python(model: LabModel, t_s: float, x: np.ndarray, s: int, u: np.ndarray, mode: int,
                    spl: np.ndarray, fp: np.ndarray, p: np.ndarray, k: np.ndarray, K_ext: np.ndarray,
                    h: float, n_sub: int) -> float:
    customs = model.custom_effects
    u_custom = u.copy()
    if mode == 1:
        u_custom[2] = np.nan
    wm, wv, ddq, feff = np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(6)

    def stage(xs: np.ndarray, tau: float) -> tuple[np.ndarray, float]:
        a = 0.0
        if mode == 1:
            c0, c1, c2, c3 = spl[s]
            xs[10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
            xs[11] = c1 + tau * (2.0 * c2 + 3.0 * c3 * tau)
            a = 2.0 * c2 + 6.0 * c3 * tau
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
        tau = n_sub * h
        c0, c1, c2, c3 = spl[s]
        x[10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
        x[11] = c1 + tau * (2.0 * c2 + 3.0 * c3 * tau)
    return f_sum / n_sub


# --- state estimation --------------------------------------------------------------------------------


def _poly_weights(w: int, degree: int, at: int) -> np.ndarray:
    """Weights (2, w): value and first derivative (per sample step) at sample `at` of a degree fit over w."""
    tau = np.arange(w, dtype=float) - at
    V = np.vander(tau, degree + 1, increasing=True)
    return np.linalg.pinv(V)[:2]


def estimate_states(t: np.ndarray, q: np.ndarray, window: int = WINDOW, degree: int = DEGREE,
                    causal: bool = True) -> np.ndarray:
    """State estimates (N, 12) from measured coordinates q (N, 6) by local polynomial fits.

    causal=True: at sample j the fit uses samples j - window + 1 .. j (the first `window` samples for
    j < window - 1). causal=False: centred windows. Velocities are the fits' derivatives.
    """
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    w = int(min(window, n))
    if w < degree + 2:
        raise ValueError(f"window = {window}: needs at least degree + 2 = {degree + 2} samples")
    Ts = float(np.median(np.diff(t)))
    X = np.empty((n, 12))
    from numpy.lib.stride_tricks import sliding_window_view

    windows = sliding_window_view(q, w, axis=0)  # (n - w + 1, 6, w)
    if causal:
        W = _poly_weights(w, degree, w - 1)
        X[w - 1:, 0::2] = windows @ W[0]
        X[w - 1:, 1::2] = windows @ W[1] / Ts
        for j in range(w - 1):
            Wj = _poly_weights(w, degree, j)
            X[j, 0::2] = q[:w].T @ Wj[0]
            X[j, 1::2] = q[:w].T @ Wj[1] / Ts
    else:
        c = w // 2
        W = _poly_weights(w, degree, c)
        X[c:n - (w - 1 - c), 0::2] = windows @ W[0]
        X[c:n - (w - 1 - c), 1::2] = windows @ W[1] / Ts
        for j in list(range(c)) + list(range(n - (w - 1 - c), n)):
            a = 0 if j < c else n - w
            Wj = _poly_weights(w, degree, j - a)
            X[j, 0::2] = q[a:a + w].T @ Wj[0]
            X[j, 1::2] = q[a:a + w].T @ Wj[1] / Ts
    return X


# --- the replayer ---------------------------------------------------------------------------------------


class Replayer:
    """Everything about one measurement that does not depend on the model, prepared once; `run` is cheap."""

    def __init__(self, meas: Measurement, n_sub: int = N_SUB, window: int = WINDOW, degree: int = DEGREE):
        if n_sub < 1:
            raise ValueError(f"n_sub = {n_sub!r}: must be >= 1")
        self.meas = meas
        self.n_sub = int(n_sub)
        self.window = int(window)
        self.degree = int(degree)
        self.mode = 1 if meas.slider_mode == "kinematic" else 0
        self.Ts = meas.Ts
        self.h = self.Ts / self.n_sub
        c = meas.columns
        n = meas.n
        self.u_meas = np.column_stack([c["tau_p1"], c["tau_p2"],
                                       c["f_s"] if self.mode == 0 else np.zeros(n)]).astype(float)
        self.q_meas = np.column_stack([c[name] for name in _Q_CHANNELS]).astype(float)
        if self.mode == 1:
            cs = CubicSpline(meas.t, c["p_s"])
            self.spl_raw = np.ascontiguousarray(cs.c[::-1].T)  # (N-1, 4): c0 + c1 s + c2 s^2 + c3 s^3
        else:
            self.spl_raw = np.zeros((1, 4))
        self._est: dict[object, np.ndarray] = {}
        self._noise: np.ndarray | None = None

    def states(self, causal: bool = True) -> np.ndarray:
        """State estimates from the raw measured coordinates (no bias removed), cached."""
        if causal not in self._est:
            self._est[causal] = estimate_states(self.meas.t, self.q_meas, self.window, self.degree, causal)
        return self._est[causal]

    def _estimated(self, model: LabModel, spl: np.ndarray, rows: slice | None = None,
                   smoothing: bool = False) -> np.ndarray:
        """Polynomial state estimates with the model's sensor biases removed and the slider from the spline.

        smoothing=False: causal degree-`degree` fits over `window` samples (x0); True: centred
        Savitzky-Golay (SAVGOL_WINDOW, SAVGOL_DEGREE), the "savgol" estimator of K-step prediction.
        """
        if smoothing:
            if "savgol" not in self._est:
                self._est["savgol"] = estimate_states(self.meas.t, self.q_meas, SAVGOL_WINDOW, SAVGOL_DEGREE, False)
            est = self._est["savgol"]
        else:
            est = self.states(True)
        X = est.copy() if rows is None else est[rows].copy()
        for name, b in model.bias().items():
            X[:, 2 * _Q_CHANNELS.index(name)] -= b
        if self.mode == 1:
            m = X.shape[0]
            seg = np.minimum(np.arange(m), spl.shape[0] - 1)
            tau = np.where(np.arange(m) > spl.shape[0] - 1, self.Ts, 0.0)
            c0, c1, c2, c3 = spl[seg, 0], spl[seg, 1], spl[seg, 2], spl[seg, 3]
            X[:, 10] = c0 + tau * (c1 + tau * (c2 + tau * c3))
            X[:, 11] = c1 + tau * (2 * c2 + 3 * c3 * tau)
        return X

    def _spline(self, model: LabModel) -> np.ndarray:
        b = model.bias().get("p_s", 0.0)
        if self.mode == 0 or b == 0.0:
            return self.spl_raw
        spl = self.spl_raw.copy()
        spl[:, 0] -= b
        return spl

    def _prepare(self, model: LabModel) -> tuple:
        p_obj = model.params()
        u = np.ascontiguousarray(model.transform_inputs(self.meas.t, self.u_meas))
        return (u, self._spline(model), model.force_vector(), p_obj.vector(), linear_coefficients(p_obj),
                model.K_ext())

    def _simulate(self, model: LabModel, compiled: bool, x0: np.ndarray, prep: tuple, n: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, int]:
        """Free run of the first n samples (all by default): (x (n, 12), f_s (n,), samples done)."""
        u, spl, fp, p, k, K_ext = prep
        n = u.shape[0] if n is None else int(n)
        u = u[:n]
        spl_n = spl[:max(n - 1, 1)] if self.mode == 1 else spl
        out_x = np.zeros((n, 12))
        out_f = np.full(n, np.nan)
        if compiled:
            done = _run_free(x0, u, self.mode, spl_n, fp, p, k, K_ext, self.h, self.n_sub, out_x, out_f)
        else:
            done = self._free_python(model, x0, u, spl_n, fp, p, k, K_ext, out_x, out_f)
        return out_x, out_f, done

    def initial_state(self, model: LabModel, method: str = "fit", compiled: bool | None = None) -> np.ndarray:
        """x0 estimated from the data: "poly" (local polynomial fit) or "fit" (that, refined; module docstring)."""
        spl = self._spline(model)
        x0 = self._estimated(model, spl, slice(0, 1))[0]
        if method == "poly":
            return x0
        if method != "fit":
            raise ValueError(f"initial state method = {method!r}: allowed 'fit', 'poly' or an array of 12 numbers")
        use_compiled = model.compiled if compiled is None else bool(compiled)
        return self._refine_x0(model, x0, use_compiled, self._prepare(model))

    def noise_levels(self) -> np.ndarray:
        """Sensor noise std per coordinate (6,), from second differences (white noise: var = 6 sigma^2).

        At least 1e-4 of the channel's std and NOISE_FLOOR (noise-free or constant channels, e.g. simulator
        output, would otherwise make the observer and the x0 weights ill-conditioned).
        """
        if self._noise is None:
            d2 = np.diff(self.q_meas, 2, axis=0)
            sig = np.sqrt(np.mean(d2 ** 2, axis=0) / 6.0)
            floor = np.maximum(1e-4 * np.std(self.q_meas, axis=0), NOISE_FLOOR)
            self._noise = np.maximum(sig, floor)
        return self._noise

    def _refine_x0(self, model: LabModel, x0: np.ndarray, compiled: bool, prep: tuple) -> np.ndarray:
        """Initial state by output error over the first X0_FIT_SAMPLES samples, boxed around the poly estimate.

        Residuals are weighted by the sensor noise. Each coordinate may move at most X0_PRIOR_WIDTH standard
        errors of its polynomial estimate (a box, `scipy.optimize.lsq_linear`), so x0 cannot soak up a model
        error. Gauss-Newton with the finite-difference Jacobian computed once (x0 -> outputs is nearly
        linear over 0.5 s), step halving, at most X0_FIT_ITERATIONS steps.
        """
        from scipy.optimize import lsq_linear

        meas = self.meas
        L = min(X0_FIT_SAMPLES, meas.n)
        chans = meas.output_channels
        idx = [CHANNEL_STATE_INDEX[c] for c in chans]
        bias = model.bias()
        noise = self.noise_levels()
        Y = np.column_stack([meas.columns[c][:L] - bias.get(c, 0.0) for c in chans])
        sig = np.array([noise[_Q_CHANNELS.index(c)] for c in chans])
        free = np.array([i for i in range(12) if not (self.mode == 1 and i >= 10)])
        w = min(self.window, meas.n)
        W = _poly_weights(w, self.degree, 0)
        # the estimate's error: sensor noise, or the local fit's misfit where the motion is not polynomial
        V = np.vander(np.arange(w, dtype=float), self.degree + 1, increasing=True)
        misfit = self.q_meas[:w] - V @ np.linalg.lstsq(V, self.q_meas[:w], rcond=None)[0]
        spread = np.maximum(noise, np.sqrt(np.sum(misfit ** 2, axis=0) / max(w - self.degree - 1, 1)))
        # truncation: how much a fit one degree higher disagrees (large when the record starts mid-motion)
        W3 = _poly_weights(w, self.degree + 1, 0) if w > self.degree + 2 else W
        trunc_q = np.abs((W3[0] - W[0]) @ self.q_meas[:w])
        trunc_v = np.abs((W3[1] - W[1]) @ self.q_meas[:w]) / self.Ts
        width = np.empty(12)
        width[0::2] = X0_PRIOR_WIDTH * np.hypot(spread * np.linalg.norm(W[0]), trunc_q)
        width[1::2] = X0_PRIOR_WIDTH * np.hypot(spread * np.linalg.norm(W[1]) / self.Ts, trunc_v)
        width = width[free]
        step = 0.1 * width

        def residual(x: np.ndarray) -> np.ndarray | None:
            out_x, _, done = self._simulate(model, compiled, x, prep, L)
            if done < L:
                return None
            return ((out_x[:, idx] - Y) / sig).ravel()

        x = x0.copy()
        r = residual(x)
        if r is None:
            return x0
        cost = float(r @ r)
        J = np.empty((r.size, free.size))
        for col, i in enumerate(free):
            xp = x.copy()
            xp[i] += step[col]
            rp = residual(xp)
            if rp is None:
                return x0
            J[:, col] = (rp - r) / step[col]
        for _ in range(X0_FIT_ITERATIONS):
            offset = x[free] - x0[free]
            lo, hi = -width - offset, width - offset
            dx = lsq_linear(J, -r, bounds=(np.minimum(lo, 0.0), np.maximum(hi, 0.0))).x
            for _half in range(4):
                xn = x.copy()
                xn[free] += dx
                rn = residual(xn)
                if rn is not None and float(rn @ rn) < cost:
                    break
                dx = dx / 2
            else:
                break
            new_cost = float(rn @ rn)
            gain = cost - new_cost
            x, r, cost = xn, rn, new_cost
            if gain < 1e-4 * cost:
                break
        return x

    def observer_gain(self, model: LabModel, prep: tuple, x_lin: np.ndarray,
                      kappa: float | None = None) -> np.ndarray:
        """Steady-state Kalman gain L (12, n_outputs) of the model linearised at x_lin (see module docstring)."""
        from scipy.linalg import expm, solve_discrete_are

        kappa = OBSERVER_KAPPA if kappa is None else float(kappa)
        _, _, fp, p, k, K_ext = prep
        chans = self.meas.output_channels
        out_idx = [CHANNEL_STATE_INDEX[c] for c in chans]
        free = [i for i in range(12) if not (self.mode == 1 and i >= 10)]
        wm, wv, ddq, feff = np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(6)
        u0 = np.zeros(3)

        def f(x: np.ndarray) -> np.ndarray:
            x = np.ascontiguousarray(x)
            dx = np.empty(12)
            q_ext = -effect_forces(x, fp, feff)
            _k.derivative(x, u0, q_ext, K_ext, self.mode, 0.0, p, k, wm, wv, ddq, dx)
            return dx

        A = np.empty((len(free), len(free)))
        for col, j in enumerate(free):
            d = 1e-7 * max(1.0, abs(x_lin[j]))
            xp, xm = x_lin.copy(), x_lin.copy()
            xp[j] += d
            xm[j] -= d
            A[:, col] = (f(xp) - f(xm))[free] / (2 * d)
        Ad = expm(A * self.Ts)
        C = np.zeros((len(chans), len(free)))
        for r, i in enumerate(out_idx):
            C[r, free.index(i)] = 1.0
        noise = self.noise_levels()
        # scaled coordinates: states by their sensor noise (velocities by noise / Ts), outputs by their noise;
        # there the process noise is kappa^2 I and the measurement noise I (well conditioned).
        S = np.repeat(noise, 2)[free] / np.where(np.array(free) % 2 == 0, 1.0, self.Ts)
        sig_y = np.array([noise[_Q_CHANNELS.index(c)] for c in chans])
        Az = Ad * (1.0 / S)[:, None] * S[None, :]
        Cz = C * (1.0 / sig_y)[:, None] * S[None, :]
        Q = kappa ** 2 * np.eye(len(free))
        R = np.eye(len(chans))
        try:
            P = solve_discrete_are(Az.T, Cz.T, Q, R)
        except (ValueError, np.linalg.LinAlgError):
            P = np.eye(len(free))
            for _ in range(5000):  # the Riccati recursion, to convergence
                Pm = Az @ P @ Az.T + Q
                Pn = Pm - Pm @ Cz.T @ np.linalg.solve(Cz @ Pm @ Cz.T + R, Cz @ Pm)
                if np.max(np.abs(Pn - P)) < 1e-12 * max(1.0, np.max(np.abs(Pn))):
                    P = Pn
                    break
                P = Pn
            P = Az @ P @ Az.T + Q  # a priori covariance, as solve_discrete_are returns
        Lz = P @ Cz.T @ np.linalg.inv(Cz @ P @ Cz.T + R)
        Lf = S[:, None] * Lz / sig_y[None, :]
        L = np.zeros((12, len(chans)))
        L[free] = Lf
        return L

    def observed_states(self, model: LabModel, x0: np.ndarray | str = "fit", compiled: bool | None = None,
                        prep: tuple | None = None) -> np.ndarray:
        """Causal state estimates (N, 12): the fixed-gain observer's posterior at every sample."""
        use_compiled = model.compiled if compiled is None else bool(compiled)
        prep = prep or self._prepare(model)
        u, spl, fp, p, k, K_ext = prep
        x_init = self._initial(model, x0, use_compiled, prep)
        x_lin = x_init.copy()
        x_lin[1::2] = 0.0
        L = self.observer_gain(model, prep, x_lin)
        chans = self.meas.output_channels
        bias = model.bias()
        Y = np.ascontiguousarray(np.column_stack([self.meas.columns[c] - bias.get(c, 0.0) for c in chans]))
        out_idx = np.array([CHANNEL_STATE_INDEX[c] for c in chans], dtype=np.int64)
        X = np.zeros((self.meas.n, 12))
        if use_compiled:
            done = _run_observer(x_init, u, Y, out_idx, L, self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub, X)
        else:
            done = self._observer_python(model, x_init, u, Y, out_idx, L, spl, fp, p, k, K_ext, X)
        if done < self.meas.n:
            raise FloatingPointError(f"observer diverged at t = {self.meas.t[done]:.3f} s")
        return X

    def _initial(self, model: LabModel, x0: np.ndarray | str, compiled: bool, prep: tuple) -> np.ndarray:
        if isinstance(x0, str):
            x_init = self._estimated(model, prep[1], slice(0, 1))[0]
            if x0 == "fit":
                return self._refine_x0(model, x_init, compiled, prep)
            if x0 != "poly":
                raise ValueError(f"x0 = {x0!r}: allowed 'fit', 'poly' or an array of 12 numbers")
            return x_init
        x_init = np.array(x0, dtype=float).ravel()
        if x_init.shape != (12,) or not np.all(np.isfinite(x_init)):
            raise ValueError(f"x0: shape {x_init.shape}, must be 12 finite numbers")
        return x_init

    def run(self, model: LabModel, horizon: int | None = None, x0: np.ndarray | str = "fit",
            compiled: bool | None = None, estimator: str = "observer") -> Replay:
        """Replay the measured inputs through `model` (see `replay`)."""
        meas = self.meas
        n = meas.n
        use_compiled = model.compiled if compiled is None else bool(compiled)
        if use_compiled and not model.compiled:
            raise ValueError("compiled=True: the model has user (Python) effects; use compiled=False or None")
        prep = self._prepare(model)
        u, spl, fp, p, k, K_ext = prep
        x_init = self._initial(model, x0, use_compiled, prep)
        if horizon is None:
            out_x, out_f, done = self._simulate(model, use_compiled, x_init, prep)
            if done < n:
                raise FloatingPointError(f"replay diverged: non-finite state at t = {meas.t[done]:.3f} s")
        else:
            K = int(horizon)
            if K < 1:
                raise ValueError(f"horizon = {horizon!r}: must be a positive number of samples")
            if estimator == "observer":
                X0 = self.observed_states(model, x_init, use_compiled, prep)
                X0[0] = x_init  # samples j <= K are predicted from the initial state, as in the free run
            elif estimator == "savgol":
                X0 = self._estimated(model, spl, smoothing=True)
                X0[0] = x_init
            else:
                raise ValueError(f"estimator = {estimator!r}: allowed 'observer', 'savgol'")
            out_x = np.zeros((n, 12))
            out_f = np.full(n, np.nan)
            if use_compiled:
                _run_horizon(X0, K, u, self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub, out_x)
            else:
                self._horizon_python(model, X0, K, u, spl, fp, p, k, K_ext, out_x)
            if not np.all(np.isfinite(out_x)):
                raise FloatingPointError("replay diverged: non-finite predicted state")
        if self.mode == 0:
            out_f = u[:, 2].copy()
            u_acting = u
        else:
            u_acting = u.copy()
            u_acting[:, 2] = np.nan
        outputs = {c: out_x[:, CHANNEL_STATE_INDEX[c]].copy() for c in meas.output_channels}
        outputs = model.transform_outputs(outputs)
        for arr in (out_x, out_f, u_acting, x_init, *outputs.values()):
            arr.setflags(write=False)
        return Replay(t=meas.t, x=out_x, outputs=outputs, f_s=out_f, u=u_acting, x0=x_init, horizon=horizon,
                      slider_mode=meas.slider_mode, compiled=use_compiled, model=model)

    def _free_python(self, model, x0, u, spl, fp, p, k, K_ext, out_x, out_f) -> int:
        n = u.shape[0]
        x = x0.copy()
        t = self.meas.t
        for s in range(n):
            out_x[s] = x
            if s == n - 1:
                break
            out_f[s] = _advance_python(model, t[s], x, s, u[s], self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub)
            if not np.all(np.isfinite(x)):
                return s + 1
        out_f[n - 1] = out_f[n - 2] if n > 1 else 0.0
        return n

    def _observer_python(self, model, x0, u, Y, out_idx, L, spl, fp, p, k, K_ext, out_x) -> int:
        n = u.shape[0]
        t = self.meas.t
        x = x0.copy()
        for s in range(n):
            x += L @ (Y[s] - x[out_idx])
            out_x[s] = x
            if s < n - 1:
                _advance_python(model, t[s], x, s, u[s], self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub)
                if not np.all(np.isfinite(x)):
                    return s + 1
        return n

    def _horizon_python(self, model, X0, K, u, spl, fp, p, k, K_ext, out_x) -> None:
        n = u.shape[0]
        t = self.meas.t
        x = X0[0].copy()
        for j in range(min(K + 1, n)):
            out_x[j] = x
            if j < n - 1:
                _advance_python(model, t[j], x, j, u[j], self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub)
        for j in range(K + 1, n):
            x = X0[j - K].copy()
            for s in range(j - K, j):
                _advance_python(model, t[s], x, s, u[s], self.mode, spl, fp, p, k, K_ext, self.h, self.n_sub)
            out_x[j] = x


def replay(meas: Measurement, model: LabModel | None = None, horizon: int | None = None,
           x0: np.ndarray | str = "fit", compiled: bool | None = None, n_sub: int = N_SUB) -> Replay:
    """Replay `meas`'s inputs through `model` (default: `LabModel.for_measurement(meas)`, Table 1).

    horizon=None: free run from x0. horizon=K: K-step-ahead prediction from causally estimated states.
    x0: "fit" (default: polynomial estimate refined by output error on the first 0.5 s), "poly" (the
    polynomial estimate alone) or 12 numbers. In kinematic mode the slider entries of x0 are replaced by
    the imposed trajectory. compiled=None: the numba kernel unless the model has user effects.
    """
    model = model or LabModel.for_measurement(meas)
    return Replayer(meas, n_sub=n_sub).run(model, horizon=horizon, x0=x0, compiled=compiled)
