"""Is a residual white, and does it follow an input? Auto- and cross-correlation as MATLAB's `resid` draws them.

The residual, mean removed, has the normalised autocorrelation rho(k) = sum_t e(t) e(t-k) / sum_t e(t)^2 for
k = 0..L (L = CompareSettings.max_lag, 25); the 99 % bound for a white sequence is +-2.58 / sqrt(N);
`fraction_outside` is the share of lags 1..L outside it. Verdict "not white" when more lags fall outside than
chance explains (more than the 99th percentile of Binomial(L, 0.01), i.e. 2 of 25) or when one lag exceeds the
family-wise (Bonferroni) 99 % bound z(1 - 0.005 / L) / sqrt(N); a white residual is called "not white" about
2 % of the time.

Cross-correlation with each input u (tau_p1, tau_p2, dp_s in place of p_s, f_s if it varies; any other varying
input given): r(k) = sum_t e(t) u(t-k) / sqrt(sum e^2 sum u^2), both mean-removed, k = -L..L; a positive lag
means the residual follows the input k samples later. `bound` is the same +-2.58 / sqrt(N) as `resid` draws;
the verdict uses the standard deviation corrected for the autocorrelation of both sequences (Bartlett:
var r(k) = (1/N) sum_j rho_e(j) rho_u(j), which is 1/N for a white residual whatever the input) and the
family-wise bound over the 2L + 1 lags, so a coloured residual and a slow input (slider moves) do not raise
false alarms. The channel's verdict is e.g. "white" or "not white; correlated with input tau_p1 at lag 3
(0.030 s)".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.dsp import binom_ppf, norm_ppf

#: Two-sided 99 % normal quantile, as `resid` uses.
Z99 = 2.58


@dataclass(frozen=True, eq=False)
class CrossCorrelation:
    """Normalised cross-correlation of a residual with one input, lags -L..L (samples)."""

    input: str
    lags: np.ndarray  #: samples, -L..L
    values: np.ndarray  #: normalised, in [-1, 1]
    bound: float  #: 2.58 / sqrt(N), the band `resid` draws
    corrected_sd: float  #: Bartlett standard deviation of r(k) under "uncorrelated"
    threshold: float  #: family-wise 99 % threshold on |r|, corrected_sd times z(1 - 0.005 / (2L + 1))
    peak_lag: int  #: samples, lag of max |r|
    peak_value: float  #: r at peak_lag
    fraction_outside: float  #: share of lags with |r| > bound
    significant: bool  #: max |r| > threshold

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        out: dict[str, object] = {
            "input": self.input,
            "bound": self.bound,
            "corrected_sd": self.corrected_sd,
            "threshold": self.threshold,
            "peak_lag": self.peak_lag,
            "peak_value": self.peak_value,
            "fraction_outside": self.fraction_outside,
            "significant": self.significant,
        }
        if arrays:
            out["lags"] = self.lags.tolist()
            out["values"] = self.values.tolist()
        return out


@dataclass(frozen=True, eq=False)
class Whiteness:
    """Residual autocorrelation (lags 0..L) and cross-correlation with each input."""

    lags: np.ndarray  #: samples, 0..L
    autocorr: np.ndarray  #: normalised, autocorr[0] = 1
    bound: float  #: 2.58 / sqrt(N)
    fraction_outside: float  #: share of lags 1..L outside the bound
    white: bool
    cross: dict[str, CrossCorrelation]
    verdict: str  #: "white", "not white", "...; correlated with input X at lag k (s)"

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        out: dict[str, object] = {
            "bound": self.bound,
            "fraction_outside": self.fraction_outside,
            "white": self.white,
            "verdict": self.verdict,
            "cross": {k: c.as_dict(arrays) for k, c in self.cross.items()},
        }
        if arrays:
            out["lags"] = self.lags.tolist()
            out["autocorr"] = self.autocorr.tolist()
        return out


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised autocorrelation of a mean-removed x for lags 0..max_lag (biased estimator)."""
    x = x - x.mean()
    n = x.size
    m = min(max_lag, n - 1)
    nfft = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, nfft)
    r = np.fft.irfft(f * np.conj(f), nfft)[: m + 1]
    return r / r[0] if r[0] > 0 else np.zeros(m + 1)


def bartlett_inflation(a: np.ndarray, b: np.ndarray, max_lag: int) -> float:
    """1 + 2 sum_{j=1..K} rho_a(j) rho_b(j) (Bartlett-tapered), at least 1: variance inflation of corr(a, b)."""
    ra, rb = autocorrelation(a, max_lag), autocorrelation(b, max_lag)
    k = min(ra.size, rb.size)
    taper = 1.0 - np.arange(k) / k
    return max(1.0, 1.0 + 2.0 * float(np.sum((ra[1:k] * rb[1:k]) * taper[1:])))


def cross_correlation(e: np.ndarray, u: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Lags and r(k) = sum_t e(t) u(t-k) / sqrt(sum e^2 sum u^2), mean removed, k = -L..L."""
    e = e - e.mean()
    u = u - u.mean()
    n = e.size
    m = min(max_lag, n - 1)
    lags = np.arange(-m, m + 1)
    den = math.sqrt(float(e @ e) * float(u @ u))
    vals = np.array([float(e[k:] @ u[: n - k]) if k >= 0 else float(e[: n + k] @ u[-k:]) for k in lags])
    return lags, (vals / den if den > 0 else np.zeros_like(vals))


def whiteness(e: np.ndarray, inputs: Mapping[str, np.ndarray], dt: float, max_lag: int) -> Whiteness:
    """Whiteness of residual `e` (sample period `dt` s) and its correlation with each of `inputs`."""
    n = e.size
    big_l = min(max_lag, n - 2)
    bound = Z99 / math.sqrt(n)
    rho = autocorrelation(e, big_l)
    outside = int(np.sum(np.abs(rho[1:]) > bound))
    fw_auto = norm_ppf(1 - 0.005 / big_l) / math.sqrt(n)
    allowed = binom_ppf(0.99, big_l, 0.01)
    flat = bool(np.all(e == e[0]))
    white = flat or (outside <= allowed and float(np.max(np.abs(rho[1:]))) <= fw_auto)
    k_bart = min(n // 4, max(big_l, round(2.0 / dt)))
    z_fw = norm_ppf(1 - 0.005 / (2 * big_l + 1))
    cross: dict[str, CrossCorrelation] = {}
    for name, u in inputs.items():
        lags, r = cross_correlation(e, u, big_l)
        sd = math.sqrt(bartlett_inflation(e, u, k_bart) / n)
        i = int(np.argmax(np.abs(r)))
        cross[name] = CrossCorrelation(
            input=name,
            lags=lags,
            values=r,
            bound=bound,
            corrected_sd=sd,
            threshold=z_fw * sd,
            peak_lag=int(lags[i]),
            peak_value=float(r[i]),
            fraction_outside=float(np.mean(np.abs(r) > bound)),
            significant=bool(not flat and abs(r[i]) > z_fw * sd),
        )
    parts = ["white" if white else "not white"]
    parts += [
        f"correlated with input {c.input} at lag {c.peak_lag} ({c.peak_lag * dt:.3f} s)"
        for c in sorted(cross.values(), key=lambda c: -abs(c.peak_value) / c.threshold)
        if c.significant
    ]
    return Whiteness(np.arange(rho.size), rho, bound, outside / big_l, white, cross, "; ".join(parts))
