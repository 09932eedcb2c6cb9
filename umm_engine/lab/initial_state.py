"""State estimation for the replay: the initial state x0 and the start states of K-step-ahead prediction.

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

Here: the local polynomial fits (`estimate_states`), the sensor noise levels (`noise_levels`), the box of
the x0 refinement (`x0_prior_width`) and its Gauss-Newton (`refine_initial_state`), and the observer's
steady-state Kalman gain (`observer_gain`). `umm_engine.lab.replay.Replayer` puts them together with the replay.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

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
#: The measured coordinates, in the order of q (x[2i] = q_i).
Q_CHANNELS = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s")


def _poly_weights(w: int, degree: int, at: int) -> np.ndarray:
    """Weights (2, w): value and first derivative (per sample step) at sample `at` of a degree fit over w."""
    tau = np.arange(w, dtype=float) - at
    V = np.vander(tau, degree + 1, increasing=True)
    return np.linalg.pinv(V)[:2]


def estimate_states(
    t: np.ndarray, q: np.ndarray, window: int = WINDOW, degree: int = DEGREE, causal: bool = True
) -> np.ndarray:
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
        X[w - 1 :, 0::2] = windows @ W[0]
        X[w - 1 :, 1::2] = windows @ W[1] / Ts
        for j in range(w - 1):
            Wj = _poly_weights(w, degree, j)
            X[j, 0::2] = q[:w].T @ Wj[0]
            X[j, 1::2] = q[:w].T @ Wj[1] / Ts
    else:
        c = w // 2
        W = _poly_weights(w, degree, c)
        X[c : n - (w - 1 - c), 0::2] = windows @ W[0]
        X[c : n - (w - 1 - c), 1::2] = windows @ W[1] / Ts
        for j in list(range(c)) + list(range(n - (w - 1 - c), n)):
            a = 0 if j < c else n - w
            Wj = _poly_weights(w, degree, j - a)
            X[j, 0::2] = q[a : a + w].T @ Wj[0]
            X[j, 1::2] = q[a : a + w].T @ Wj[1] / Ts
    return X


def noise_levels(q_meas: np.ndarray) -> np.ndarray:
    """Sensor noise std per coordinate (6,) of q_meas (N, 6), from second differences (white: var = 6 sigma^2).

    At least 1e-4 of the channel's std and NOISE_FLOOR (noise-free or constant channels, e.g. simulator
    output, would otherwise make the observer and the x0 weights ill-conditioned).
    """
    d2 = np.diff(q_meas, 2, axis=0)
    sig = np.sqrt(np.mean(d2**2, axis=0) / 6.0)
    floor = np.maximum(1e-4 * np.std(q_meas, axis=0), NOISE_FLOOR)
    return np.maximum(sig, floor)


def x0_prior_width(q: np.ndarray, noise: np.ndarray, degree: int, Ts: float) -> np.ndarray:
    """How far each of the 12 coordinates of x0 may move from its polynomial estimate (fitted on q (w, 6)).

    X0_PRIOR_WIDTH standard errors of the estimate: the sensor noise or the local fit's misfit, combined with
    the disagreement with a fit one degree higher.
    """
    w = q.shape[0]
    W = _poly_weights(w, degree, 0)
    # the estimate's error: sensor noise, or the local fit's misfit where the motion is not polynomial
    V = np.vander(np.arange(w, dtype=float), degree + 1, increasing=True)
    misfit = q - V @ np.linalg.lstsq(V, q, rcond=None)[0]
    spread = np.maximum(noise, np.sqrt(np.sum(misfit**2, axis=0) / max(w - degree - 1, 1)))
    # truncation: how much a fit one degree higher disagrees (large when the record starts mid-motion)
    W3 = _poly_weights(w, degree + 1, 0) if w > degree + 2 else W
    trunc_q = np.abs((W3[0] - W[0]) @ q)
    trunc_v = np.abs((W3[1] - W[1]) @ q) / Ts
    width = np.empty(12)
    width[0::2] = X0_PRIOR_WIDTH * np.hypot(spread * np.linalg.norm(W[0]), trunc_q)
    width[1::2] = X0_PRIOR_WIDTH * np.hypot(spread * np.linalg.norm(W[1]) / Ts, trunc_v)
    return width


def refine_initial_state(
    x0: np.ndarray, free: np.ndarray, width: np.ndarray, residual: Callable[[np.ndarray], np.ndarray | None]
) -> np.ndarray:
    """x0 refined by boxed Gauss-Newton on `residual(x)` (weighted output error, None if the replay diverged).

    Only the coordinates `free` move, each at most `width[free]` from x0 (a box, `scipy.optimize.lsq_linear`),
    so x0 cannot soak up a model error. The finite-difference Jacobian is computed once (x0 -> outputs is
    nearly linear over 0.5 s); step halving, at most X0_FIT_ITERATIONS steps.
    """
    width = width[free]
    step = 0.1 * width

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
        lb, ub = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
        dx = np.linalg.lstsq(J, -r, rcond=-1)[0]  # lsq_linear's own first step: its answer when inside the box
        if not (np.all((dx >= lb) & (dx <= ub)) and np.all(lb < ub)):
            from scipy.optimize import lsq_linear  # ~0.4 s to import: only when a bound binds

            dx = lsq_linear(J, -r, bounds=(lb, ub)).x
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


def observer_gain(
    f: Callable[[np.ndarray], np.ndarray],
    x_lin: np.ndarray,
    free: Sequence[int],
    out_idx: Sequence[int],
    noise: np.ndarray,
    sig_y: np.ndarray,
    Ts: float,
    kappa: float = OBSERVER_KAPPA,
) -> np.ndarray:
    """Steady-state Kalman gain L (12, n_outputs) of dx/dt = f(x) linearised at x_lin (module docstring).

    Only the states `free` are estimated (the others get zero gain); the outputs are the states `out_idx`
    with noise std `sig_y`; `noise` is the sensor noise per coordinate (6,).
    """
    from scipy.linalg import expm, solve_discrete_are

    free = list(free)
    outs = list(out_idx)
    A = np.empty((len(free), len(free)))
    for col, j in enumerate(free):
        d = 1e-7 * max(1.0, abs(x_lin[j]))
        xp, xm = x_lin.copy(), x_lin.copy()
        xp[j] += d
        xm[j] -= d
        A[:, col] = (f(xp) - f(xm))[free] / (2 * d)
    Ad = expm(A * Ts)
    C = np.zeros((len(outs), len(free)))
    for r, i in enumerate(outs):
        C[r, free.index(i)] = 1.0
    # scaled coordinates: states by their sensor noise (velocities by noise / Ts), outputs by their noise;
    # there the process noise is kappa^2 I and the measurement noise I (well conditioned).
    S = np.repeat(noise, 2)[free] / np.where(np.array(free) % 2 == 0, 1.0, Ts)
    Az = Ad * (1.0 / S)[:, None] * S[None, :]
    Cz = C * (1.0 / sig_y)[:, None] * S[None, :]
    Q = kappa**2 * np.eye(len(free))
    R = np.eye(len(outs))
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
    L = np.zeros((12, len(outs)))
    L[free] = Lf
    return L
