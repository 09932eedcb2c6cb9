"""The checks a measurement's columns pass, cell by cell: numbers, time, gaps and units (SI, not degrees or mm).

`umm_engine.lab.measurement` describes what is refused and why (its module docstring); here are the checks
themselves, shared by the file reader and the in-memory constructor. Every refusal is a `MeasurementError`
naming the row (sample i, and the file line where there is a file) and the column.
"""

from __future__ import annotations

import math

import numpy as np

#: Longest run of missing samples that is bridged by interpolation.
MAX_GAP = 5
#: Largest allowed deviation of a time step from the median step (fraction).
SAMPLING_TOLERANCE = 0.01
#: Magnitudes beyond which a column is taken to be in degrees (or mm): |value| > limit anywhere.
DEGREE_LIMITS = {"theta_p1": 2 * math.pi, "theta_p2": 2 * math.pi, "alpha_m": 0.3, "beta_m": 0.3}
P_S_LIMIT = 1.0
_MISSING = {"", "nan", "-nan", "+nan", "na", "n/a"}


class MeasurementError(ValueError):
    """A measurement file (or array set) is refused; the message names the row and the column."""


def where(i: int, lines: list[int] | None) -> str:
    """How a message names sample i: "sample i", with its file line when read from a file."""
    return f"sample {i}" if lines is None else f"sample {i} (file line {lines[i]})"


def column_from_cells(name: str, col: str, values: list[str], lines: list[int], used: bool) -> np.ndarray:
    """A column from CSV cells: numbers, NaN for missing; an unused column with text in it is kept as text."""
    out = np.empty(len(values))
    for i, raw in enumerate(values):
        s = raw.strip()
        if s.lower() in _MISSING:
            out[i] = np.nan
            continue
        try:
            v = float(s)
        except ValueError:
            if not used:
                return np.array([v.strip() for v in values])  # a text column the lab does not use: kept
            raise MeasurementError(f"{name}: {where(i, lines)}, column {col!r}: {raw!r} is not a number") from None
        if used and not math.isfinite(v):
            raise MeasurementError(f"{name}: {where(i, lines)}, column {col!r}: {raw!r} is not a finite number")
        out[i] = v
    return out


def column_from_array(name: str, col: str, arr: np.ndarray, used: bool) -> np.ndarray:
    """A column from an array (copied): floats, NaN for missing; an unused non-numeric column is kept as it is."""
    try:
        out = np.array(arr, dtype=float)
    except (TypeError, ValueError):
        if not used:
            return np.array(arr).copy()
        for i, v in enumerate(arr):
            try:
                float(v)
            except (TypeError, ValueError):
                raise MeasurementError(f"{name}: sample {i}, column {col!r}: {v!r} is not a number") from None
        raise
    if used:
        bad = np.flatnonzero(np.isinf(out))
        if bad.size:
            i = int(bad[0])
            raise MeasurementError(f"{name}: sample {i}, column {col!r}: {out[i]!r} is not a finite number")
    return out


def check_time(name: str, t: np.ndarray, lines: list[int] | None) -> None:
    """Time present everywhere, strictly increasing, uniformly sampled (within SAMPLING_TOLERANCE)."""
    nan = np.flatnonzero(np.isnan(t))
    if nan.size:
        raise MeasurementError(f"{name}: {where(int(nan[0]), lines)}, column 't': time is missing")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise MeasurementError(
            f"{name}: {where(i, lines)}, column 't': time {t[i]!r} s does not increase "
            f"(previous sample {t[i - 1]!r} s); time must be strictly increasing"
        )
    Ts = float(np.median(dt))
    off = np.abs(dt - Ts) > SAMPLING_TOLERANCE * Ts
    bad = np.flatnonzero(off)
    if bad.size:
        i = int(bad[0]) + 1
        raise MeasurementError(
            f"{name}: {where(i, lines)}, column 't': step {dt[i - 1]:.6g} s from the previous sample differs from "
            f"the sampling period {Ts:.6g} s by {abs(dt[i - 1] - Ts) / Ts:.1%}; uniform sampling is required "
            f"(tolerance {SAMPLING_TOLERANCE:.0%})"
        )


def bridge_gaps(name: str, col: str, y: np.ndarray, lines: list[int] | None) -> tuple[np.ndarray, list]:
    """Linear interpolation over runs of <= MAX_GAP missing samples; longer runs are refused."""
    bad = np.isnan(y)
    if not bad.any():
        return y, []
    if bad.all():
        raise MeasurementError(f"{name}: column {col!r}: every value is missing")
    edges = np.diff(np.concatenate(([0], bad.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    gaps = []
    for a, b in zip(starts, stops, strict=True):
        length = int(b - a)
        if length > MAX_GAP:
            raise MeasurementError(
                f"{name}: {where(int(a), lines)}, column {col!r}: {length} missing values in a row "
                f"(samples {a}..{b - 1}); at most {MAX_GAP} are bridged by interpolation"
            )
        gaps.append((int(a), length, col))
    good = np.flatnonzero(~bad)
    out = y.copy()
    idx = np.flatnonzero(bad)
    out[idx] = np.interp(idx, good, y[good])  # ends: the nearest value (np.interp clamps)
    return out, gaps


def check_units(name: str, cols: dict[str, np.ndarray], lines: list[int] | None) -> None:
    """Angles in radians and p_s in metres: magnitudes beyond DEGREE_LIMITS / P_S_LIMIT are refused."""
    for col, limit in DEGREE_LIMITS.items():
        y = cols[col]
        i = int(np.argmax(np.abs(y)))
        if abs(y[i]) > limit:
            what = (
                "more than a full turn of the pendulum"
                if col.startswith("theta")
                else "far beyond any tilt the cables allow"
            )
            raise MeasurementError(
                f"{name}: {where(i, lines)}, column {col!r}: {y[i]!r} looks like degrees ({what}: "
                f"|{col}| > {limit:.4g} rad); angles must be in radians (SI)"
            )
    y = cols["p_s"]
    i = int(np.argmax(np.abs(y)))
    if abs(y[i]) > P_S_LIMIT:
        raise MeasurementError(
            f"{name}: {where(i, lines)}, column 'p_s': {y[i]!r} looks like millimetres (|p_s| > {P_S_LIMIT} m, "
            f"the rail is +-0.295 m); positions must be in metres (SI)"
        )
