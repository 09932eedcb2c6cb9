"""The lab's judging of a model against a record, shared by `diagnose` (and discovery): three questions.

- Is a residual at the noise level? (`residual_at_noise_level`): on every output channel it is white (the
  autocorrelation test of `whiteness`, lags 1..25, as `compare` reports it) or its RMS is within
  `noise_ratio` times its white sensor-noise part (`noise_ratio`: read off the spectrum above 30 Hz) or,
  on a quantised channel (an encoder without noise), within `noise_ratio` resolution steps (`quantum`).
- Where is the unexplained error? (`locate_unexplained`): the channel with the largest NRMSE among those
  that fail that test, and the frequency of the dynamics behind it (`resonance_frequency`).
- Does a candidate explain part of the error? (`judge_candidate`): on the held-out segment its mean NRMSE
  falls by at least `min_improvement_percent`, and on the fit segment its information criterion beats the
  baseline's by `min_bic_gain` (`bic_gain`, with the effective sample size of the autocorrelated residual);
  `explained_percent` is the share of the held-out squared error it removes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.fitting import effective_n
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.nrmse import mean_nrmse, nrmse
from umm_engine.lab.whiteness import whiteness

#: Lags of the whiteness test (samples), as `CompareSettings.max_lag`.
WHITENESS_LAGS = 25


def _check_ratio(noise_ratio_limit: float) -> None:
    if not (math.isfinite(noise_ratio_limit) and 1.0 <= noise_ratio_limit <= 100.0):
        raise ValueError(f"noise_ratio = {noise_ratio_limit!r}: allowed [1, 100] (RMS over the noise RMS)")


def noise_ratio(residual: np.ndarray, Ts: float) -> float:
    """RMS of the residual over the RMS of its white sensor-noise part.

    The noise level is read off the residual's spectrum above 30 Hz, where no mode of the machine lives
    (its fastest is the 8-10 Hz beta mode): white noise has the same density there as everywhere.
    """
    from scipy.signal import welch

    residual = np.asarray(residual, dtype=float)
    if residual.ndim != 1 or residual.size < 8:
        raise ValueError(f"residual: shape {residual.shape}, must be one series of >= 8 samples")
    if not Ts > 0:
        raise ValueError(f"Ts = {Ts!r}: must be > 0 s")
    fs = 1.0 / Ts
    f, P = welch(residual - residual.mean(), fs=fs, nperseg=min(len(residual), 256))
    band = f >= min(30.0, 0.6 * fs / 2)
    noise_var = float(np.median(P[band])) * fs / 2 if np.any(band) else 0.0
    var = float(np.var(residual))
    return math.inf if noise_var <= 0 else math.sqrt(var / noise_var)


def quantum(y: np.ndarray) -> float:
    """The resolution of a quantised channel (an encoder): the grid step its values lie on, else 0.

    A channel is taken as quantised when 99 % of its sample-to-sample changes are whole multiples of the
    smallest non-zero change (to 1 % of it). A noise-free encoder's residual is not white (its error is
    constant while the axis rests), so an RMS within `noise_ratio` steps also counts as the noise level.
    """
    y = np.asarray(y, dtype=float)
    d = np.abs(np.diff(y))
    nz = d[d > 1e-15 * max(float(np.max(np.abs(y))), 1e-300)]
    if nz.size < 10:
        return 0.0
    q = float(np.min(nz))
    k = nz / q
    return q if float(np.mean(np.abs(k - np.round(k)) < 0.01)) >= 0.99 else 0.0


@dataclass(frozen=True)
class NoiseLevel:
    """Per-channel evidence that a residual is (not) at the noise level."""

    at_noise: bool  #: every channel white or within the noise ratio
    channels: dict[str, dict[str, float | bool]]  #: channel -> white, noise_ratio, nrmse, fit_percent, ok
    noise_ratio_limit: float

    @property
    def failing(self) -> list[str]:
        """The channels whose residual is neither white nor within the noise ratio."""
        return [c for c, v in self.channels.items() if not v["ok"]]


def residual_at_noise_level(
    meas: Measurement, outputs: Mapping[str, np.ndarray], noise_ratio_limit: float = 1.5
) -> NoiseLevel:
    """Whether `meas` - `outputs` is at the noise level on every output channel (module docstring)."""
    _check_ratio(noise_ratio_limit)
    missing = [c for c in meas.output_channels if c not in outputs]
    if missing:
        raise ValueError(f"outputs: channel(s) {missing} missing; need {list(meas.output_channels)}")
    out: dict[str, dict[str, float | bool]] = {}
    for c in meas.output_channels:
        y = meas.columns[c]
        e = y - np.asarray(outputs[c], dtype=float)
        white = whiteness(e, {}, meas.Ts, WHITENESS_LAGS).white
        ratio = noise_ratio(e, meas.Ts)
        nr = nrmse(y, outputs[c])
        q = quantum(y)
        within_steps = bool(q > 0 and float(np.sqrt(np.mean(e**2))) <= noise_ratio_limit * q)
        out[c] = {
            "white": bool(white),
            "noise_ratio": float(ratio),
            "nrmse": float(nr),
            "fit_percent": float(100.0 * (1.0 - nr)),
            "quantum": float(q),
            "ok": bool(white or ratio <= noise_ratio_limit or within_steps),
        }
    return NoiseLevel(all(v["ok"] for v in out.values()), out, float(noise_ratio_limit))


def resonance_frequency(meas: Measurement, residual: np.ndarray) -> tuple[float, str]:
    """Frequency of the unexplained dynamics in `residual` (one channel), Hz, and how it was found.

    A residual driven by the inputs peaks in its spectrum where the input has power (a multisine line
    near the resonance); dividing by the input's spectrum (H1 = S_ue / S_uu) and keeping frequencies where
    the coherence shows a real input-output relation puts the peak at the mode itself. Without a coherent
    input: the peak of the residual's own spectrum (Welch, 10 s segments).
    """
    from scipy.signal import coherence, csd, welch

    residual = np.asarray(residual, dtype=float)
    if residual.shape != (meas.n,):
        raise ValueError(f"residual: shape {residual.shape}, must be ({meas.n},), one channel of the record")
    fs = 1.0 / meas.Ts
    nper = min(len(residual), round(10.0 * fs))
    best = (0.0, math.nan, "")
    for name in ("tau_p1", "tau_p2"):
        u = meas.columns.get(name)
        if u is None or np.std(u) == 0:
            continue
        f, Puu = welch(u, fs=fs, nperseg=nper)
        _, Pue = csd(u, residual, fs=fs, nperseg=nper)
        _, Coh = coherence(u, residual, fs=fs, nperseg=nper)
        H = np.abs(Pue) / np.maximum(Puu, 1e-30)
        ok = (f > 0.3) & (f < 0.45 * fs) & (Coh > 0.5) & (Puu > 1e-2 * Puu.max())
        if not np.any(ok):
            continue
        i = np.flatnonzero(ok)[np.argmax(H[ok])]
        band = (f > 0.3) & (f < 0.45 * fs)
        score = float(np.mean(Coh[band]))  # the input that drives the residual is coherent with it broadly
        if score > best[0]:
            best = (score, float(f[i]), f"peak of the {name} -> residual response")
    if best[1] == best[1]:
        return best[1], best[2]
    f, P = welch(residual - residual.mean(), fs=fs, nperseg=nper)
    keep = f > 0.05
    return float(f[keep][np.argmax(P[keep])]), "peak of the residual spectrum"


def locate_unexplained(meas: Measurement, outputs: Mapping[str, np.ndarray], level: NoiseLevel) -> dict | None:
    """{channel, frequency_hz, nrmse, fit_percent, source} of the worst failing channel; None if none fails."""
    failing = level.failing
    if not failing:
        return None
    worst = max(failing, key=lambda c: level.channels[c]["nrmse"])
    hz, source = resonance_frequency(meas, meas.columns[worst] - np.asarray(outputs[worst], dtype=float))
    return {
        "channel": worst,
        "frequency_hz": hz,
        "nrmse": float(level.channels[worst]["nrmse"]),
        "fit_percent": float(level.channels[worst]["fit_percent"]),
        "noise_ratio": float(level.channels[worst]["noise_ratio"]),
        "source": source,
    }


def baseline_n_eff(r0: np.ndarray, n_channels: int) -> float:
    """The effective sample size of a stacked baseline residual: sum over its channels of `effective_n`."""
    return float(sum(effective_n(p) for p in np.split(r0, n_channels)))


def bic_gain(r0: np.ndarray, r1: np.ndarray, k: int, n_channels: int, n_eff: float | None = None) -> float:
    """Baseline minus candidate information criterion N_eff ln(SSR) + k ln(N_eff) on stacked residuals.

    n_eff: `baseline_n_eff(r0, n_channels)` if already known (it is the same for every candidate).
    """
    if r0.shape != r1.shape or r0.size % max(n_channels, 1):
        raise ValueError(f"residuals of shapes {r0.shape}, {r1.shape}: must match and split into {n_channels}")
    n_eff = baseline_n_eff(r0, n_channels) if n_eff is None else float(n_eff)
    ssr0, ssr1 = float(np.einsum("i,i->", r0, r0)), float(np.einsum("i,i->", r1, r1))
    if ssr1 <= 0:
        return math.inf
    if ssr0 <= 0:
        return -math.inf
    return -(n_eff * math.log(ssr1 / ssr0) + k * math.log(max(n_eff, 2.0)))


def segment_nrmse(meas: Measurement, outputs: Mapping[str, np.ndarray], rows: slice) -> dict[str, float]:
    """NRMSE per output channel on the samples `rows` (each normalised on those samples)."""
    return {c: nrmse(meas.columns[c][rows], np.asarray(outputs[c])[rows]) for c in meas.output_channels}


def explained_percent(before: Mapping[str, float], after: Mapping[str, float]) -> float:
    """100 (1 - sum_c NRMSE_c,after^2 / sum_c NRMSE_c,before^2): the share of the squared error removed.

    Over the channels with a finite NRMSE in both; on the held-out segment this is the share of the
    baseline's (channel-normalised) held-out SSR that a candidate removes. 0 when there was no error.
    """
    keys = [c for c in before if c in after and math.isfinite(before[c]) and math.isfinite(after[c])]
    s0 = sum(before[c] ** 2 for c in keys)
    s1 = sum(after[c] ** 2 for c in keys)
    return 0.0 if s0 <= 0 else 100.0 * (1.0 - s1 / s0)


@dataclass(frozen=True)
class Judgement:
    """How much a candidate explains, and whether that is significant."""

    improvement_percent: float  #: held-out mean-NRMSE improvement, %
    explained_percent: float  #: share of the held-out squared error removed, %
    bic_gain: float
    significant: bool


def judge_candidate(
    hold_before: Mapping[str, float],
    hold_after: Mapping[str, float],
    r0: np.ndarray,
    r1: np.ndarray,
    k: int,
    n_channels: int,
    min_improvement_percent: float = 5.0,
    min_bic_gain: float = 10.0,
    n_eff: float | None = None,
) -> Judgement:
    """Significance of a candidate with k parameters (module docstring).

    hold_before/after: per-channel NRMSE on the held-out segment (`segment_nrmse`); r0/r1: the stacked
    scaled residuals on the fit segment without/with it; n_eff: `baseline_n_eff(r0, n_channels)` if known.
    """
    b = mean_nrmse(dict(hold_before)).value
    a = mean_nrmse(dict(hold_after)).value
    improvement = 100.0 * (1.0 - a / b) if b > 0 else 0.0
    gain = bic_gain(r0, r1, k, n_channels, n_eff)
    return Judgement(
        improvement,
        explained_percent(hold_before, hold_after),
        gain,
        bool(improvement >= min_improvement_percent and gain > min_bic_gain),
    )
