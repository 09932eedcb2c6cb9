"""Where in frequency a residual lives: its Welch spectrum and the nearest model mode.

Welch PSD (`umm_engine.lab.dsp.welch`, scipy.signal.welch's definition: Hann window, segments of `segment_s`
(CompareSettings.welch_segment_s, 10 s), 50 % overlap, mean removed per segment) in unit^2/Hz; the peak is
the largest bin above 0 Hz, refined by a parabola through log PSD at the three bins around it; `peak_share`
is the fraction of the residual power within +-2 bins of it. The nearest model mode is the closest of
`modes` (positive, finite entries only; the free slider's 0 Hz pole is no vibration mode): distance in Hz
and in % of the mode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.dsp import welch


@dataclass(frozen=True, eq=False)
class Spectrum:
    """Welch PSD of one channel's residual and its peak against the model's modes."""

    freqs: np.ndarray  #: Hz
    psd: np.ndarray  #: unit^2 / Hz
    peak_hz: float  #: Hz, interpolated (NaN for a residual without power)
    peak_share: float  #: fraction of the residual power within +-2 bins of the peak
    resolution_hz: float  #: Hz, bin width
    nearest_mode_hz: float | None  #: Hz, None without modes
    mode_distance_hz: float | None  #: |peak - mode|, Hz
    mode_distance_percent: float | None  #: 100 |peak - mode| / mode
    matches_mode: bool  #: distance within `mode_tolerance_percent`

    def as_dict(self, arrays: bool = False) -> dict[str, object]:
        out: dict[str, object] = {
            "peak_hz": self.peak_hz,
            "peak_share": self.peak_share,
            "resolution_hz": self.resolution_hz,
            "nearest_mode_hz": self.nearest_mode_hz,
            "mode_distance_hz": self.mode_distance_hz,
            "mode_distance_percent": self.mode_distance_percent,
            "matches_mode": self.matches_mode,
        }
        if arrays:
            out["freqs"] = self.freqs.tolist()
            out["psd"] = self.psd.tolist()
        return out


def residual_spectrum(
    e: np.ndarray, fs: float, modes: Sequence[float], segment_s: float, mode_tolerance_percent: float
) -> Spectrum:
    """Welch PSD of residual `e` sampled at `fs` Hz, its peak and the nearest of `modes` (Hz, positive)."""
    nper = min(e.size, max(8, round(segment_s * fs)))
    f, p = welch(e, fs, nper)
    df = float(f[1] - f[0])
    i = 1 + int(np.argmax(p[1:])) if p.size > 1 else 0
    peak = float(f[i])
    if 1 <= i - 1 and i + 1 < p.size and np.all(p[i - 1 : i + 2] > 0):
        a, b, c = np.log(p[i - 1 : i + 2])
        den = a - 2 * b + c
        if den < 0:
            peak += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * df
    total = float(np.sum(p[1:]))
    share = float(np.sum(p[max(1, i - 2) : i + 3]) / total) if total > 0 else 0.0
    if total <= 0:  # a residual without power (a perfect model) has no peak
        return Spectrum(f, p, math.nan, 0.0, df, None, None, None, False)
    if modes:
        m = min(modes, key=lambda fm: abs(fm - peak))
        dist = abs(m - peak)
        pct = 100.0 * dist / m
        return Spectrum(f, p, peak, share, df, m, dist, pct, pct <= mode_tolerance_percent)
    return Spectrum(f, p, peak, share, df, None, None, None, False)
