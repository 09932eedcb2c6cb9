"""numpy forms of the few scipy.signal and scipy.stats functions the comparison uses, for a fast `umm compare`.

Importing scipy.signal (which pulls in scipy.stats) takes over a second, most of a whole `umm compare`; the
comparison needs four functions of them, written here with scipy's definitions (the tests hold each to
scipy's result to 1e-12):

- `welch`: Welch's PSD as ``scipy.signal.welch(x, fs, nperseg=n, detrend="constant", scaling="density")``
  (periodic Hann window, 50 % overlap, mean removed per segment, one-sided, mean over segments);
- `savgol_derivative`: ``scipy.signal.savgol_filter(x, w, polyorder, deriv=1, delta=dt, mode="interp")``
  (least-squares polynomial coefficients convolved inside, a polynomial fit to the end windows at the edges);
- `norm_ppf`: the standard normal quantile (``scipy.stats.norm.ppf``; the standard library's `NormalDist`);
- `binom_ppf`: the binomial quantile (``scipy.stats.binom.ppf``): the least k with P(X <= k) >= q;
- `cubic_spline`: the not-a-knot cubic spline through samples (``scipy.interpolate.CubicSpline``), whose
  import (with scipy.linalg) is the replay's other slow import.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np


def hann(n: int) -> np.ndarray:
    """The periodic Hann window of n points (scipy.signal.get_window("hann", n), computed as scipy does)."""
    fac = np.linspace(-np.pi, np.pi, n + 1)
    w = np.zeros(n + 1)
    w += 0.5 * np.cos(0.0 * fac)
    w += 0.5 * np.cos(fac)
    return w[:n]


def welch(x: np.ndarray, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    """(freqs Hz, PSD unit^2/Hz) of x by Welch's method: Hann segments of nperseg, half overlapping (module doc)."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.size < 1:
        raise ValueError(f"welch: x of shape {x.shape}; needs a 1-D signal")
    n = min(int(nperseg), x.size)
    if n < 1 or not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"welch: nperseg = {nperseg!r}, fs = {fs!r}; need nperseg >= 1 and fs > 0")
    win = hann(n)
    scale = 1.0 / (fs * float((win * win).sum()))
    step = n - n // 2
    count = (x.size - n // 2) // step
    starts = np.arange(count) * step
    seg = x[starts[:, None] + np.arange(n)]
    seg = seg - seg.mean(axis=1, keepdims=True)
    spec = np.fft.rfft(seg * win, n=n, axis=1)
    p = (np.conjugate(spec) * spec).real * scale
    if n % 2:
        p[:, 1:] *= 2
    else:
        p[:, 1:-1] *= 2
    return np.fft.rfftfreq(n, 1.0 / fs), p.mean(axis=0)


def savgol_derivative(x: np.ndarray, window: int, polyorder: int, delta: float) -> np.ndarray:
    """First derivative of x by a Savitzky-Golay filter (odd `window`, `polyorder` < window), edges by fit."""
    x = np.asarray(x, dtype=float)
    w, k = int(window), int(polyorder)
    if w % 2 == 0 or w < 1 or not 0 <= k < w or w > x.size:
        raise ValueError(f"savgol_derivative: window {window!r} (odd, <= {x.size}), polyorder {polyorder!r} (< window)")
    half = w // 2
    pos = np.arange(-half, w - half, dtype=float)[::-1]  # the convolution's order, as scipy's savgol_coeffs
    A = pos ** np.arange(k + 1).reshape(-1, 1)
    rhs = np.zeros(k + 1)
    if k >= 1:
        rhs[1] = 1.0 / delta
    coeffs = np.linalg.lstsq(A, rhs, rcond=None)[0]
    y = np.convolve(x, coeffs, mode="same")
    edges = np.arange(w, dtype=float)
    for start, lo, hi in ((0, 0, half), (x.size - w, x.size - half, x.size)):
        poly = np.polyder(np.polyfit(edges, x[start : start + w], k), 1)
        y[lo:hi] = np.polyval(poly, np.arange(lo - start, hi - start)) / delta
    return y


def norm_ppf(q: float) -> float:
    """The standard normal quantile at q in (0, 1)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"norm_ppf: q = {q!r}; allowed (0, 1)")
    return NormalDist().inv_cdf(q)


def binom_ppf(q: float, n: int, p: float) -> int:
    """The least k with P(X <= k) >= q for X ~ Binomial(n, p) (q in (0, 1), p in [0, 1])."""
    if not 0.0 < q < 1.0 or not 0.0 <= p <= 1.0 or n < 0:
        raise ValueError(f"binom_ppf: q = {q!r} in (0, 1), n = {n!r} >= 0, p = {p!r} in [0, 1] needed")
    if p in (0.0, 1.0):
        return 0 if p == 0.0 else n
    cdf = 0.0
    log_p, log_q = math.log(p), math.log1p(-p)
    for k in range(n + 1):
        cdf += math.exp(math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1) + k * log_p + (n - k) * log_q)
        if cdf >= q * (1 - 1e-12):
            return k
    return n


def cubic_spline(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Not-a-knot cubic spline through (x, y): (n-1, 4) rows c0 + c1 s + c2 s^2 + c3 s^3 (s = time into segment).

    scipy's construction (CubicSpline, bc_type "not-a-knot"): the knot slopes solve its tridiagonal system
    (here by elimination; n < 4 is scipy's special case and goes to scipy), then the Hermite coefficients.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = x.size
    if x.ndim != 1 or y.shape != x.shape or n < 2:
        raise ValueError(f"cubic_spline: x {x.shape} and y {y.shape} must be 1-D of one length >= 2")
    dx = np.diff(x)
    if not np.all(dx > 0):
        raise ValueError("cubic_spline: x must be strictly increasing")
    if n < 4:
        from scipy.interpolate import CubicSpline

        return np.ascontiguousarray(CubicSpline(x, y).c[::-1].T)
    slope = np.diff(y) / dx
    lower = np.zeros(n)  # A[i, i - 1]
    diag = np.zeros(n)
    upper = np.zeros(n)  # A[i, i + 1]
    b = np.zeros(n)
    diag[1:-1] = 2 * (dx[:-1] + dx[1:])
    upper[1:-1] = dx[:-1]
    lower[1:-1] = dx[1:]
    b[1:-1] = 3 * (dx[1:] * slope[:-1] + dx[:-1] * slope[1:])
    d = x[2] - x[0]
    diag[0], upper[0] = dx[1], d
    b[0] = ((dx[0] + 2 * d) * dx[1] * slope[0] + dx[0] ** 2 * slope[1]) / d
    d = x[-1] - x[-3]
    diag[-1], lower[-1] = dx[-2], d
    b[-1] = (dx[-1] ** 2 * slope[-2] + (2 * d + dx[-1]) * dx[-2] * slope[-1]) / d
    s = _tridiagonal(lower, diag, upper, b)
    t = (s[:-1] + s[1:] - 2 * slope) / dx
    return np.column_stack([y[:-1], s[:-1], (slope - s[:-1]) / dx - t, t / dx])


def _tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve the tridiagonal system (Thomas elimination; the spline's system is diagonally dominant inside)."""
    n = diag.size
    c = np.empty(n)
    d = np.empty(n)
    lo, di, up, bb = lower.tolist(), diag.tolist(), upper.tolist(), b.tolist()
    c[0] = up[0] / di[0]
    d[0] = bb[0] / di[0]
    cp, dp = c[0], d[0]
    cl, dl = [cp], [dp]
    for i in range(1, n):
        m = di[i] - lo[i] * cp
        cp = up[i] / m if i < n - 1 else 0.0
        dp = (bb[i] - lo[i] * dp) / m
        cl.append(cp)
        dl.append(dp)
    out = [0.0] * n
    out[-1] = dl[-1]
    for i in range(n - 2, -1, -1):
        out[i] = dl[i] - cl[i] * out[i + 1]
    return np.array(out)
