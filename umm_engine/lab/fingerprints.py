"""The residual's fingerprints of a missing force: Coulomb friction (velocity sign) and nonlinear stiffness.

They read a missing force directly only where the residual is close to the force's own effect: on K-step-ahead
residuals (`umm compare --horizon K`, K ~ 5 at 100 Hz); on a free run the force is filtered by the plant's
dynamics (on rig-sample-b, 0.01 N m pendulum Coulomb friction gives z ~ -8 on both pendulums with K = 5,
nothing significant free-running or on the nominal file). Both are partial regressions (Frisch-Waugh-Lovell)
whose significance uses the Bartlett correction of `umm_engine.lab.whiteness` with lags up to 2 s, so 100 Hz
residuals that are autocorrelated are not over-trusted; significant means |z| > 2.58.

- Velocity sign (Coulomb friction): the velocity of the channel (given, else a smoothed derivative of y, see
  `umm_engine.lab.compare`). Samples with |v| below `deadband` (0.05) times the RMS of v count as neither sign.
  Mean residual with v > 0 and with v < 0, half their difference (the amplitude c of a residual c sgn(v)), and
  the coefficient of sgn(v) in e ~ a + b v + c sgn(v): Coulomb beyond viscous.
- Amplitude (nonlinear stiffness): e ~ a + b y + c y^3 with y about zero (as the catalog's cubic terms are);
  `cubic` is c in unit / unit^3 and its z beyond the linear term; and the mean of e sgn(y) in `bins` (5)
  quantile bins of |y| (grows like |y|^3 for a cubic residual, like |y| for a linear stiffness error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.whiteness import Z99, bartlett_inflation


@dataclass(frozen=True)
class VelocitySign:
    """Residual against the sign of the channel's velocity: the fingerprint of Coulomb friction."""

    velocity: str  #: where the velocity came from: a key of `velocities`, or "d/dt <channel>"
    mean_positive: float  #: unit, mean residual with v > deadband (NaN if none)
    mean_negative: float  #: unit, mean residual with v < -deadband (NaN if none)
    amplitude: float  #: unit, (mean_positive - mean_negative) / 2
    coefficient: float  #: unit, c of sgn(v) in e ~ a + b v + c sgn(v)
    z: float  #: c's significance, autocorrelation-corrected
    significant: bool  #: |z| > 2.58
    n_positive: int
    n_negative: int


@dataclass(frozen=True)
class Amplitude:
    """Residual against the channel's amplitude: the fingerprint of nonlinear stiffness."""

    linear: float  #: b in e ~ a + b y + c y^3, unit / unit (= 1)
    cubic: float  #: c, 1 / unit^2
    z: float  #: c's significance beyond the linear term, autocorrelation-corrected
    significant: bool  #: |z| > 2.58
    bin_amplitude: tuple[float, ...]  #: mean |y| per quantile bin, unit
    bin_residual: tuple[float, ...]  #: mean e sgn(y) per bin, unit


def partial_regression(e: np.ndarray, base: np.ndarray, extra: np.ndarray, k_bart: int) -> tuple[float, float]:
    """Coefficient of `extra` in e ~ base + extra and its autocorrelation-corrected z (Frisch-Waugh-Lovell)."""
    er = e - base @ np.linalg.lstsq(base, e, rcond=None)[0]
    xr = extra - base @ np.linalg.lstsq(base, extra, rcond=None)[0]
    xx = float(xr @ xr)
    ee = float(er @ er)
    if xx <= 1e-12 * max(1.0, float(extra @ extra)) or ee == 0.0:
        return 0.0, 0.0
    coef = float(xr @ er) / xx
    rho = float(xr @ er) / math.sqrt(xx * ee)
    sd = math.sqrt(bartlett_inflation(er, xr, k_bart) / e.size)
    return coef, rho / sd


def velocity_sign(e: np.ndarray, v: np.ndarray, v_name: str, fs: float, deadband: float) -> VelocitySign:
    """How residual `e` follows sgn(v) beyond v (`v_name`: where v came from; `fs` Hz)."""
    dead = deadband * float(np.sqrt(np.mean(v**2)))
    pos, neg = v > dead, v < -dead
    mp = float(np.mean(e[pos])) if pos.any() else math.nan
    mn = float(np.mean(e[neg])) if neg.any() else math.nan
    s = pos.astype(float) - neg.astype(float)
    k_bart = min(e.size // 4, round(2.0 * fs))
    coef, z = partial_regression(e, np.column_stack([np.ones_like(v), v]), s, k_bart)
    return VelocitySign(v_name, mp, mn, 0.5 * (mp - mn), coef, z, bool(abs(z) > Z99), int(pos.sum()), int(neg.sum()))


def amplitude(e: np.ndarray, y: np.ndarray, fs: float, bins: int) -> Amplitude:
    """How residual `e` grows with the channel's amplitude y: the cubic term beyond the linear one."""
    scale = float(np.sqrt(np.mean(y**2))) or 1.0
    z_ = y / scale
    k_bart = min(e.size // 4, round(2.0 * fs))
    c3, z = partial_regression(e, np.column_stack([np.ones_like(y), z_]), z_**3, k_bart)
    X = np.column_stack([np.ones_like(y), z_, z_**3])
    coef, *_ = np.linalg.lstsq(X, e, rcond=None)
    a = np.abs(y)
    edges = np.quantile(a, np.linspace(0, 1, bins + 1))
    idx = np.clip(np.searchsorted(edges, a, side="right") - 1, 0, bins - 1)
    es = e * np.sign(y)
    bin_a = tuple(float(a[idx == b].mean()) if np.any(idx == b) else math.nan for b in range(bins))
    bin_e = tuple(float(es[idx == b].mean()) if np.any(idx == b) else math.nan for b in range(bins))
    return Amplitude(float(coef[1] / scale), c3 / scale**3, z, bool(abs(z) > Z99), bin_a, bin_e)
