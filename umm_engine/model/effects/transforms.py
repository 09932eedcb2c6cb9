"""Input transforms of the model lab: a ZOH input series delayed (`delay_series`) or lagged (`lag_series`).

`LabModel.transform_inputs` applies them (with the torque gain) to the measured inputs; see
umm_engine.lab.lab_model for how each maps a continuous effect onto the per-sample value that acts.
"""

from __future__ import annotations

import math

import numba
import numpy as np


def delay_series(t: np.ndarray, y: np.ndarray, delay: float) -> np.ndarray:
    """Per-sample value of a ZOH signal delayed by `delay`: linear interpolation at t - delay (exact mean)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if delay == 0:
        return y.copy()
    return np.interp(t - delay, t, y)  # before the first sample: the first value


@numba.njit(cache=True)
def _lag_loop(u, a, c):
    out = np.empty_like(u)
    y = u[0]
    for k in range(u.shape[0]):
        out[k] = u[k] + (y - u[k]) * c
        y = a * y + (1.0 - a) * u[k]
    return out


def lag_series(t: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """Per-sample mean of u (ZOH) through 1/(tau s + 1), exactly discretised; starts settled at u[0]."""
    u = np.ascontiguousarray(u, dtype=float)
    if tau <= 0:
        return u.copy()
    Ts = float(np.median(np.diff(t)))
    a = math.exp(-Ts / tau)
    return _lag_loop(u, a, tau / Ts * (1.0 - a))
