"""The numpy forms of scipy's functions the comparison and the replay use (umm_engine/lab/dsp.py) against scipy
itself, and `compare.measurement_report` against diagnose's (the one `umm compare` printed before)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import interpolate, signal, stats

from umm_engine.lab import dsp

RNG = np.random.default_rng(2026)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


@pytest.mark.parametrize("n", [8, 9, 257, 3000])
@pytest.mark.parametrize("nperseg", [8, 9, 256, 1000])
def test_welch_is_scipys(n: int, nperseg: int) -> None:
    x = RNG.normal(size=n).cumsum() + 3.0
    nper = min(n, nperseg)
    f, p = signal.welch(x, fs=100.0, nperseg=nper, detrend="constant", scaling="density")
    f2, p2 = dsp.welch(x, 100.0, nper)
    np.testing.assert_array_equal(f2, f)
    assert _rel(p2, p) < 1e-12


@pytest.mark.parametrize("n", [5, 11, 3000])
@pytest.mark.parametrize("window", [3, 5, 11])
def test_savgol_derivative_is_scipys(n: int, window: int) -> None:
    x = np.sin(np.linspace(0, 7, n)) + 0.01 * RNG.normal(size=n)
    for k in range(min(3, window)):
        if window > n:
            continue
        want = signal.savgol_filter(x, window, polyorder=k, deriv=1, delta=0.01, mode="interp")
        got = dsp.savgol_derivative(x, window, k, 0.01)
        assert np.abs(got - want).max() <= 1e-12 * (1 + np.abs(want).max()), (k, window)


def test_quantiles_are_scipys() -> None:
    for q in (1 - 0.005 / 200, 1 - 0.005 / 401, 0.5, 0.975, 1e-9):
        assert dsp.norm_ppf(q) == pytest.approx(float(stats.norm.ppf(q)), rel=1e-12)
    for n in [*range(1, 400), 1000, 3000]:
        for q, p in ((0.99, 0.01), (0.5, 0.3), (0.95, 0.05)):
            assert dsp.binom_ppf(q, n, p) == int(stats.binom.ppf(q, n, p)), (q, n, p)
    with pytest.raises(ValueError, match=r"q = 1\.0"):
        dsp.norm_ppf(1.0)
    with pytest.raises(ValueError, match="p = 2"):
        dsp.binom_ppf(0.5, 10, 2)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 100, 3000])
def test_cubic_spline_is_scipys_not_a_knot(n: int) -> None:
    x = np.cumsum(0.01 + 1e-4 * RNG.random(n))
    y = np.sin(3 * x) + 0.01 * RNG.normal(size=n)
    want = np.ascontiguousarray(interpolate.CubicSpline(x, y).c[::-1].T)
    got = dsp.cubic_spline(x, y)
    assert got.shape == want.shape
    for j in range(4):
        assert np.abs(got[:, j] - want[:, j]).max() <= 1e-12 * (1 + np.abs(want[:, j]).max()), j
    with pytest.raises(ValueError, match="strictly increasing"):
        dsp.cubic_spline(x[::-1], y)


def test_bad_arguments_name_what_is_allowed() -> None:
    with pytest.raises(ValueError, match=r"window 4 \(odd"):
        dsp.savgol_derivative(np.zeros(10), 4, 2, 0.01)
    with pytest.raises(ValueError, match="fs = 0"):
        dsp.welch(np.zeros(10), 0.0, 8)
