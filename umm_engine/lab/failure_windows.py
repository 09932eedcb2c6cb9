"""Where in time the model fails: the windows of largest residual energy and what the machine was doing then.

Each channel's squared residual is normalised by the channel's ||y - mean(y)||^2, so the normalised energies
of all channels add up to sum_c nrmse_c^2 and channels in m and rad compare. The `n_windows` non-overlapping
windows of length `window_s` with the largest summed normalised energy are picked greedily (largest first);
each carries its share of the whole record's normalised energy, its intensity (mean energy in the window /
mean energy over the record), the channel dominating it and what the machine was doing then, classified from
the inputs:

- "slider moving": max |dp_s| in the window > `slider_speed_threshold` (default 0.01 m/s; the rig's moves
  reach 0.3 m/s, its stepper's quantisation noise on a smoothed derivative stays below 1 mm/s); dp_s from
  `velocities` / `inputs` ("dp_s"), else the smoothed derivative of p_s (inputs, else measured);
- "after a pendulum impulse": max |tau_p1| or |tau_p2| over [start - `impulse_lookback_s`, end] >
  `torque_threshold` (default: max(0.01 N m, 3.5 sigma), sigma the robust standard deviation 1.4826 MAD of
  that torque, so an impulse stands out of a multisine excitation; lookback 1.0 s);
- "at rest" when neither applies (both can apply: "slider moving, after a pendulum impulse").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Window:
    """One of the time windows where the residual is largest."""

    start_s: float  #: s
    end_s: float  #: s (start + window length)
    share: float  #: fraction of the record's normalised residual energy in the window
    intensity: float  #: mean normalised energy in the window / mean over the record
    channel: str  #: the channel with the largest share in the window
    channel_shares: dict[str, float]  #: each channel's fraction of the window's energy
    activity: str  #: "slider moving", "after a pendulum impulse", both (", "), or "at rest"
    max_slider_speed: float  #: m/s, max |dp_s| in the window (NaN if unknown)
    impulse: str | None  #: the torque whose impulse counted ("tau_p1"/"tau_p2"), None if none
    impulse_time_s: float | None  #: s, onset of that impulse (first sample above the threshold)


def torque_threshold(tau: np.ndarray, fixed: float | None) -> float:
    """N m, the |torque| above which a sample is an impulse: `fixed`, else max(0.01, 3.5 x 1.4826 MAD)."""
    if fixed is not None:
        return float(fixed)
    sigma = 1.4826 * float(np.median(np.abs(tau - np.median(tau))))
    return max(0.01, 3.5 * sigma)


def failure_windows(
    t: np.ndarray,
    y: Mapping[str, np.ndarray],
    e: Mapping[str, np.ndarray],
    u: Mapping[str, np.ndarray],
    dp_s: np.ndarray | None,
    thresholds: Mapping[str, float],
    window_s: float,
    n_windows: int,
    slider_speed_threshold: float,
    impulse_lookback_s: float,
) -> list[Window]:
    """The `n_windows` windows of `window_s` s with the most normalised residual energy, largest first.

    y, e: measured output and residual per channel; u: inputs (the torques in `thresholds` are looked at);
    dp_s: the slider speed, m/s (None: unknown); thresholds: torque -> impulse threshold, N m.
    """
    n = t.size
    dt = float(t[1] - t[0])
    w = max(1, min(n, round(window_s / dt)))
    energy: dict[str, np.ndarray] = {}
    for k in e:
        den = float(np.sum((y[k] - y[k].mean()) ** 2))
        if den > 0:
            energy[k] = e[k] ** 2 / den
    if not energy:
        return []
    total_by = np.vstack(list(energy.values()))
    score = total_by.sum(axis=0)
    total = float(score.sum())
    if total <= 0:
        return []
    cums = np.concatenate([[0.0], np.cumsum(score)])
    win = cums[w:] - cums[:-w]  # energy of the window starting at each sample
    free = np.ones(win.size, dtype=bool)
    lookback = round(impulse_lookback_s / dt)
    out: list[Window] = []
    for _ in range(n_windows):
        if not free.any():
            break
        i = int(np.argmax(np.where(free, win, -np.inf)))
        free[max(0, i - w + 1) : i + w] = False
        sl = slice(i, i + w)
        per = {k: float(v[sl].sum()) for k, v in energy.items()}
        tot = sum(per.values())
        shares = {k: (x / tot if tot > 0 else 0.0) for k, x in per.items()}
        activities = []
        speed = float(np.max(np.abs(dp_s[sl]))) if dp_s is not None else math.nan
        if dp_s is not None and speed > slider_speed_threshold:
            activities.append("slider moving")
        imp, imp_t, best = None, None, 0.0
        lo = max(0, i - lookback)
        for k, thr in thresholds.items():
            seg = np.abs(u[k][lo : i + w])
            j = int(np.argmax(seg))
            if seg[j] > thr and seg[j] / thr > best:
                while j > 0 and seg[j - 1] > thr:  # the impulse's onset
                    j -= 1
                imp, imp_t, best = k, float(t[lo + j]), float(np.max(seg) / thr)
        if imp is not None:
            activities.append("after a pendulum impulse")
        out.append(
            Window(
                float(t[i]),
                float(t[i] + w * dt),
                tot / total,
                (tot / w) / (total / n),
                max(shares, key=shares.__getitem__),
                shares,
                ", ".join(activities) or "at rest",
                speed,
                imp,
                imp_t,
            )
        )
    return out
