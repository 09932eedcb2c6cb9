"""The lab's error figure: NRMSE per channel and the headline mean, one definition for compare, replay and fit.

Per channel, nrmse = ||y - y_hat|| / ||y - mean(y)|| and fit % = 100 (1 - nrmse), exactly MATLAB's `compare`.
A channel whose measurement is constant has no nrmse (NaN; None in JSON): nothing varies to be fitted.

The headline (`mean_nrmse`) is the mean over the channels that have an nrmse, and it names the ones it left out
(`MeanNrmse.skipped`). Not NaN: one constant channel (a pendulum at rest, a sensor that did not move) would
blank the figure of the whole record, and with it every comparison and ledger history on that dataset. Not
silently either: a mean over fewer channels is another figure, so the report says which channels it lacks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["MeanNrmse", "fit_percent", "mean_nrmse", "nrmse"]


def nrmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    """||y - y_hat|| / ||y - mean(y)||; NaN for a constant measurement y."""
    y = np.asarray(y, dtype=float)
    den = float(np.linalg.norm(y - y.mean()))
    return float(np.linalg.norm(y - np.asarray(y_hat, dtype=float))) / den if den > 0 else math.nan


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """NRMSE fit as MATLAB's `compare` defines it: 100 (1 - ||y - y_hat|| / ||y - mean(y)||); NaN if y is constant."""
    return 100.0 * (1.0 - nrmse(y, y_hat))


@dataclass(frozen=True)
class MeanNrmse:
    """The headline error: mean nrmse over the channels that have one, and the channels left out."""

    value: float  #: mean over `channels`; NaN when no channel has an nrmse
    channels: tuple[str, ...]  #: the channels averaged
    skipped: tuple[str, ...]  #: channels without an nrmse (constant measurement), not in the mean


def mean_nrmse(per_channel: Mapping[str, float]) -> MeanNrmse:
    """The headline of channel -> nrmse: the mean over the finite values, naming the channels skipped."""
    used = tuple(k for k, v in per_channel.items() if math.isfinite(v))
    skipped = tuple(k for k in per_channel if k not in used)
    value = float(np.mean([per_channel[k] for k in used])) if used else math.nan
    return MeanNrmse(value, used, skipped)
