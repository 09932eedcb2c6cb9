"""Output-error fitting of effect parameters (grey-box, like MATLAB's `nlgreyest`), with uncertainties.

The residual is the measured minus the replayed output on every measured channel, each channel divided by
||y - mean(y)|| so that the cost is the sum of the channels' squared NRMSE and metres and radians weigh
alike. `scipy.optimize.least_squares(method="trf")` fits within the catalog's bounds, in units of each
parameter's typical magnitude. Uncertainties come from the Jacobian at the optimum, inflated by
N / N_eff because 100 Hz residuals are autocorrelated (N_eff: effective sample size, see `effective_n`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from umm_engine.catalog import ActiveEffect, LabModel, lookup
from umm_engine.measurement import Measurement
from umm_engine.replay import Replayer

#: Parameters whose cost is not convex from the typical start: a mode-frequency scale drifts the model
#: out of phase with the data over a long record (a beat), so local search from a wrong start stops in a
#: side minimum. They are seeded by a coordinate scan: (low, high, points) of the parameter's value.
SCANNED = {("stiffness_scale", "scale_z"): (0.75, 1.25, 21), ("stiffness_scale", "scale_alpha"): (0.75, 1.25, 21),
           ("stiffness_scale", "scale_beta"): (0.75, 1.25, 21)}


@dataclass(frozen=True)
class FitResult:
    """A fitted model and how well it explains the data it was fitted on."""

    model: LabModel
    params: dict[str, dict[str, float]]  #: effect -> parameter -> value (SI units)
    uncertainty: dict[str, dict[str, float]]  #: effect -> parameter -> standard deviation
    nrmse_before: float  #: mean NRMSE over channels of the starting model
    nrmse_after: float
    fit_percent: dict[str, float]  #: per channel, after
    n_eval: int  #: model replays used

    def as_dict(self) -> dict[str, object]:
        return {"effects": list(self.params), "params": self.params, "uncertainty": self.uncertainty,
                "nrmse_before": self.nrmse_before, "nrmse_after": self.nrmse_after,
                "fit_percent": self.fit_percent, "n_eval": self.n_eval}


def channel_scales(meas: Measurement) -> dict[str, float]:
    """||y - mean(y)|| per output channel (the NRMSE denominators)."""
    out = {}
    for c in meas.output_channels:
        y = meas.columns[c]
        out[c] = float(np.linalg.norm(y - y.mean())) or 1.0
    return out


def residual_vector(meas: Measurement, replayer: Replayer, model: LabModel, scales: dict[str, float]) -> np.ndarray:
    """Scaled output error of `model` on `meas`, all channels stacked."""
    rep = replayer.run(model)
    return np.concatenate([(meas.columns[c] - rep.outputs[c]) / scales[c] for c in meas.output_channels])


def nrmse_of(residual: np.ndarray, n_channels: int) -> float:
    """Mean over channels of the NRMSE, from a stacked scaled residual."""
    parts = np.split(residual, n_channels)
    return float(np.mean([np.linalg.norm(p) for p in parts]))


def effective_n(residual: np.ndarray, max_lag: int = 200) -> float:
    """Effective sample size N / (1 + 2 sum rho_k) of one residual series (sum up to the first rho_k <= 0)."""
    e = residual - residual.mean()
    n = len(e)
    var = float(e @ e)
    if var == 0.0 or n < 4:
        return float(n)
    total = 0.0
    for k in range(1, min(max_lag, n - 1)):
        rho = float(e[:-k] @ e[k:]) / var
        if rho <= 0:
            break
        total += rho
    return n / (1.0 + 2.0 * total)


def _scan_seed(start: np.ndarray, params: list, residual: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Coordinate scan over the SCANNED parameters from `start`; returns the best point found."""
    best = start.copy()
    todo = [j for j, (name, spec) in enumerate(params) if (name, spec.name) in SCANNED]
    if not todo:
        return best
    best_cost = float(np.sum(residual(best) ** 2))
    for j in todo:
        name, spec = params[j]
        lo, hi, n = SCANNED[(name, spec.name)]
        for v in np.linspace(max(lo, spec.lower), min(hi, spec.upper), n):
            trial = best.copy()
            trial[j] = v
            cost = float(np.sum(residual(trial) ** 2))
            if cost < best_cost:
                best, best_cost = trial, cost
    return best


def fit_effects(meas: Measurement, base: LabModel, effects: Sequence[str | ActiveEffect],
                replayer: Replayer | None = None, max_nfev: int = 40,
                progress: Callable[[str], None] | None = None, refit_existing: bool = True) -> FitResult:
    """Fit the parameters of `effects` (added to `base`, starting from their typical values) to `meas`.

    refit_existing: also refine the effects `base` already has (from their current values), so an effect
    fitted earlier without the one now added loses the bias it had taken on.
    """
    replayer = replayer or Replayer(meas)
    scales = channel_scales(meas)
    model = base
    for e in effects:
        if isinstance(e, ActiveEffect):
            model = model.with_effect(e)
        else:
            model = model.with_effect(e, **lookup(e).typical_values())
    free = model.free_parameters()
    fitted_names = {e if isinstance(e, str) else e.name for e in effects}
    if refit_existing:
        fitted_names |= {e.name for e in base.effects}
    index = [i for i, (name, _) in enumerate(free) if name in fitted_names]
    theta0 = model.vector()
    lower = np.array([free[i][1].lower for i in index])
    upper = np.array([free[i][1].upper for i in index])
    typical = np.array([abs(free[i][1].scale) for i in index])
    start = np.clip(theta0[index], lower, upper)
    count = {"n": 0}
    n_ch = len(meas.output_channels)

    def model_at(theta: np.ndarray) -> LabModel:
        full = theta0.copy()
        full[index] = theta
        return model.with_vector(full)

    def residual(theta: np.ndarray) -> np.ndarray:
        count["n"] += 1
        return residual_vector(meas, replayer, model_at(theta), scales)

    r_base = residual_vector(meas, replayer, base, scales)
    start = _scan_seed(start, [free[i] for i in index], residual)
    sol = least_squares(residual, start, bounds=(lower, upper), x_scale=typical, method="trf",
                        max_nfev=max_nfev, diff_step=1e-3)
    fitted = model_at(sol.x)
    r = sol.fun
    dof = max(len(r) - len(index), 1)
    sigma2 = float(r @ r) / dof
    n_eff = min(effective_n(p) for p in np.split(r, n_ch)) * n_ch
    inflation = len(r) / max(n_eff, 1.0)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2 * inflation
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        std = np.full(len(index), np.nan)
    params: dict[str, dict[str, float]] = {}
    unc: dict[str, dict[str, float]] = {}
    for j, i in enumerate(index):
        name, spec = free[i]
        params.setdefault(name, {})[spec.name] = float(sol.x[j])
        unc.setdefault(name, {})[spec.name] = float(std[j])
    if progress:
        progress(f"fitted {sorted(fitted_names)} in {count['n']} replays")
    rep = replayer.run(fitted)
    return FitResult(fitted, params, unc, nrmse_of(r_base, n_ch), nrmse_of(r, n_ch),
                     rep.fit_percent(meas), count["n"] + 2)
