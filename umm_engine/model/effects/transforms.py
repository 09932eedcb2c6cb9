"""The input effects' transforms (gain, lag, delay) in one implementation, as a series or as a stream.

`InputTransform` holds the three input effects and applies them to sampled (ZOH) commands
[tau_p1, tau_p2, slider command] in the order gain, lag, delay:

- gain: the pendulum torques times `gain` (the slider command untouched);
- lag tau: 1/(tau s + 1) discretised exactly for a ZOH input, ``y[k+1] = a y[k] + (1 - a) u[k]``,
  ``a = exp(-Ts / tau)``; the value held over sample k is the exact mean of the continuous lagged torque
  over it, ``u[k] + (y[k] - u[k]) (tau / Ts) (1 - a)`` (torques only);
- delay d: the value at ``t_k - d`` by linear interpolation of the samples; for a ZOH signal this is exactly
  the mean of the delayed signal over ``[t_k, t_k + Ts)``, so each sample's impulse is exact for any d
  (torques and the slider command: f_s in force mode, the stepper velocity on the emulated rig).

Two forms with the same coefficients (`lag_coefficients`, `delay_split`): `series(t, u)` for a whole record
(the lab's replay; compiled, before the first sample the record's first value) and `stream(Ts, initial)`, an
`InputStream` fed one sample at a time (the simulator and the rig emulator; before its first sample the
`initial` command, by default the first one fed). Fed the same samples with the same start they agree (the
tests hold them to 1e-12). `delay_series` and `lag_series` are the per-channel series functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np


def lag_coefficients(Ts: float, tau: float) -> tuple[float, float]:
    """(a, c) of the exact ZOH lag: state y <- a y + (1 - a) u, held value u + (y - u) c."""
    a = math.exp(-Ts / tau)
    return a, tau / Ts * (1.0 - a)


def delay_split(delay: float, Ts: float) -> tuple[int, float]:
    """(n, w): the delayed value at sample k is (1 - w) u[k - n] + w u[k - n - 1]."""
    steps = delay / Ts
    n = math.floor(steps)
    return n, steps - n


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
    return _lag_loop(u, *lag_coefficients(float(np.median(np.diff(t))), tau))


@dataclass(frozen=True)
class InputTransform:
    """The input effects torque_gain_error (gain), actuator_lag (tau, s) and input_delay (delay, s)."""

    gain: float = 1.0
    tau: float = 0.0
    delay: float = 0.0

    @property
    def identity(self) -> bool:
        """True when the acting input is the commanded one."""
        return self.gain == 1.0 and self.tau <= 0 and self.delay <= 0

    def series(self, t: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Acting per-sample inputs (N, 3) from the commanded ones at times t (a new array)."""
        u = np.array(inputs, dtype=float)
        t = np.asarray(t, dtype=float)
        if self.gain != 1.0:
            u[:, :2] *= self.gain
        if self.tau > 0:
            for j in (0, 1):
                u[:, j] = lag_series(t, u[:, j], self.tau)
        if self.delay > 0:
            for j in (0, 1, 2):
                u[:, j] = delay_series(t, u[:, j], self.delay)
        return u

    def stream(self, Ts: float, initial: np.ndarray | None = None) -> InputStream:
        """A streaming form at sample period Ts; before its first sample the command was `initial`."""
        return InputStream(self, Ts, initial)


class InputStream:
    """`InputTransform` one sample at a time: `step(u)` takes command k, returns the value acting over sample k."""

    def __init__(self, transform: InputTransform, Ts: float, initial: np.ndarray | None = None) -> None:
        if not Ts > 0:
            raise ValueError(f"Ts = {Ts!r} s: must be > 0")
        self.transform = transform
        self.Ts = float(Ts)
        self._a, self._c = lag_coefficients(self.Ts, transform.tau) if transform.tau > 0 else (0.0, 0.0)
        self._n, self._w = delay_split(transform.delay, self.Ts) if transform.delay > 0 else (0, 0.0)
        self._y = np.zeros(2)  #: lag state: the lagged torques at the start of the sample
        self._hist = np.zeros((self._n + 2, 3))  #: ring of the last n + 2 lagged commands
        self._k = 0  #: samples fed so far
        self._started = False
        if initial is not None:
            self._start(np.asarray(initial, dtype=float))

    def _start(self, u0: np.ndarray) -> None:
        g = self._gained(u0)
        self._y[:] = g[:2]
        self._hist[:] = g
        self._started = True

    def _gained(self, u: np.ndarray) -> np.ndarray:
        g = np.array(u[:3], dtype=float)
        g[:2] *= self.transform.gain
        return g

    def step(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The input acting over this sample (3,) for the command u (3,); written into `out` if given."""
        if not self._started:
            self._start(np.asarray(u, dtype=float))
        v = self._gained(u)
        if self.transform.tau > 0:
            y = self._y
            held = v[:2] + (y - v[:2]) * self._c
            y[:] = self._a * y + (1.0 - self._a) * v[:2]
            v[:2] = held
        out = np.empty(3) if out is None else out
        if self.transform.delay > 0:
            m = self._hist.shape[0]
            self._hist[self._k % m] = v
            newer, older = self._hist[(self._k - self._n) % m], self._hist[(self._k - self._n - 1) % m]
            out[:] = (1.0 - self._w) * newer + self._w * older
        else:
            out[:] = v
        self._k += 1
        return out
