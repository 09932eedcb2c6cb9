"""Output-error fitting of effect parameters (grey-box, like MATLAB's `nlgreyest`), with uncertainties.

The residual is the measured minus the replayed output on every measured channel, each channel divided by
||y - mean(y)|| so that the cost is the sum of the channels' squared NRMSE and metres and radians weigh
alike. `scipy.optimize.least_squares(method="trf")` fits within the catalog's bounds, in units of each
parameter's typical magnitude. Uncertainties come from the Jacobian at the optimum, inflated by
N / N_eff because 100 Hz residuals are autocorrelated (N_eff: effective sample size, see `effective_n`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from umm_engine.lab.catalog import ActiveEffect, CustomEffect, EffectSet, LabModel
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.replay import Replayer

#: Mode-frequency scales: their cost is not convex from a wrong start (over a long record the model drifts
#: out of phase with the data, a beat, and local search stops in a side minimum). They are seeded from
#: the spectra instead: the channel's resonance in the data vs in the model gives scale = (f_data/f_model)^2.
SPECTRAL = {
    ("stiffness_scale", "scale_z"): "p_mz",
    ("stiffness_scale", "scale_alpha"): "alpha_m",
    ("stiffness_scale", "scale_beta"): "beta_m",
}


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
        return {
            "effects": list(self.params),
            "params": self.params,
            "uncertainty": self.uncertainty,
            "nrmse_before": self.nrmse_before,
            "nrmse_after": self.nrmse_after,
            "fit_percent": self.fit_percent,
            "n_eval": self.n_eval,
        }


def channel_scales(meas: Measurement) -> dict[str, float]:
    """||y - mean(y)|| per output channel (the NRMSE denominators)."""
    out = {}
    for c in meas.output_channels:
        y = meas.columns[c]
        out[c] = float(np.linalg.norm(y - y.mean())) or 1.0
    return out


def residual_vector(
    meas: Measurement, replayer: Replayer, model: LabModel, scales: dict[str, float], x0: np.ndarray | str = "fit"
) -> np.ndarray:
    """Scaled output error of `model` on `meas`, all channels stacked (x0 as `Replayer.run` takes it)."""
    rep = replayer.run(model, x0=x0)
    return np.concatenate([(meas.columns[c] - rep.outputs[c]) / scales[c] for c in meas.output_channels])


def nrmse_of(residual: np.ndarray, n_channels: int) -> float:
    """Mean over channels of the NRMSE, from a stacked scaled residual."""
    parts = np.split(residual, n_channels)
    return float(np.mean([np.linalg.norm(p) for p in parts]))


def effective_n(residual: np.ndarray, max_lag: int = 200) -> float:
    """Effective sample size N / (1 + 2 sum rho_k) of one residual series (sum up to the first rho_k <= 0)."""
    e = np.asarray(residual, dtype=float) - np.mean(residual)
    n = len(e)
    var = float(np.einsum("i,i->", e, e))
    if var == 0.0 or n < 4:
        return float(n)
    lags = min(max_lag, n - 1)
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(e, nfft)
    acf = np.fft.irfft(spec * np.conj(spec), nfft)[1:lags] / var  # rho_k = sum e[:-k] e[k:] / var, k = 1..
    stop = np.flatnonzero(acf <= 0)
    total = float(np.sum(acf[: stop[0]] if stop.size else acf))
    return n / (1.0 + 2.0 * total)


def _peak(y: np.ndarray, fs: float, lo: float, hi: float) -> float:
    """Frequency of the largest spectral peak of y in [lo, hi] Hz (Hann periodogram, parabolic refinement)."""
    n = len(y)
    nfft = 8 * n
    spec = np.abs(np.fft.rfft((y - y.mean()) * np.hanning(n), nfft)) ** 2
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    band = np.flatnonzero((f >= lo) & (f <= hi))
    if band.size < 3:
        return float("nan")
    i = band[np.argmax(spec[band])]
    if 0 < i < len(spec) - 1:
        a, b, c = np.log(spec[i - 1 : i + 2] + 1e-300)
        den = a - 2 * b + c
        shift = 0.5 * (a - c) / den if den != 0 else 0.0
        return float(f[i] + shift * (f[1] - f[0]))
    return float(f[i])


def _modal_frequency(model: LabModel, channel: str) -> float:
    """The linearised model's natural frequency of the mode that moves `channel` most, Hz."""
    from umm_engine.model.dynamics import Model
    from umm_engine.model.linearize import linearize, modes

    m = Model(model.params())
    found = [
        md
        for md in modes(linearize(m, np.zeros(12), np.zeros(3)), m)
        if md.states and md.states[0] == channel and md.damping_ratio < 0.5
    ]
    return max(found, key=lambda md: md.frequency_hz).frequency_hz if found else float("nan")


def spectral_seed(
    meas: Measurement,
    replayer: Replayer | None,
    model: LabModel,
    start: np.ndarray,
    params: list,
    outputs: dict[str, np.ndarray] | None = None,
) -> np.ndarray:
    """Seed the SPECTRAL scales from the data's and the model's resonance frequencies.

    params: (effect, ParamSpec) per entry of `start`; outputs: `model`'s replay of `meas` if already run
    (else `replayer` runs it).
    """
    seed = np.array(start, dtype=float)
    todo = [j for j, (name, spec) in enumerate(params) if (name, spec.name) in SPECTRAL]
    if not todo:
        return seed
    if outputs is None:
        outputs = (replayer or Replayer(meas)).run(model).outputs
    fs = 1.0 / meas.Ts
    for j in todo:
        name, spec = params[j]
        channel = SPECTRAL[(name, spec.name)]
        f_lin = _modal_frequency(model, channel)
        if not f_lin == f_lin:
            continue
        f_model = _peak(outputs[channel], fs, 0.8 * f_lin, 1.25 * f_lin)
        f_data = _peak(meas.columns[channel], fs, 0.7 * f_model, 1.4 * f_model)
        if f_model == f_model and f_data == f_data:
            current = model.value(name, spec.name)
            seed[j] = float(np.clip(current * (f_data / f_model) ** 2, spec.lower, spec.upper))
    return seed


def _scan(
    start: np.ndarray, params: list, residual: Callable[[np.ndarray], np.ndarray], span: float = 0.25, points: int = 21
) -> np.ndarray:
    """Coordinate scan of the SPECTRAL scales over start x (1 +- span): the spectral seed can be fooled
    (mode frequencies move with the slider), the scan finds the basin the least-squares search needs."""
    best = start.copy()
    best_cost = float(np.sum(residual(best) ** 2))
    for j, (name, spec) in enumerate(params):
        if (name, spec.name) not in SPECTRAL:
            continue
        centre = best[j]
        for v in np.linspace(centre * (1 - span), centre * (1 + span), points):
            trial = best.copy()
            trial[j] = float(np.clip(v, spec.lower, spec.upper))
            cost = float(np.sum(residual(trial) ** 2))
            if cost < best_cost:
                best, best_cost = trial, cost
    return best


def fit_effects(
    meas: Measurement,
    base: LabModel,
    effects: Sequence[str | ActiveEffect | CustomEffect],
    replayer: Replayer | None = None,
    max_nfev: int = 40,
    progress: Callable[[str], None] | None = None,
    refit_existing: bool = True,
    x0: np.ndarray | str = "fit",
    customs: Iterable[CustomEffect] = (),
) -> FitResult:
    """Fit the parameters of `effects` (added to `base`, starting from their typical values) to `meas`.

    effects: catalog or user effect names (a user effect's name must be among `customs`, or already active
    in `base`), `CustomEffect`s (started at their typical values) or `ActiveEffect`s (started at their
    values). customs: the user effects the names may refer to (nothing is looked up globally).
    refit_existing: also refine the effects `base` already has (from their current values), so an effect
    fitted earlier without the one now added loses the bias it had taken on. x0: the initial state
    ("fit": estimated for every trial model; an array: held, which halves the cost of each replay and
    makes output offsets exactly linear, so sensor biases on measured channels are solved in closed form).
    """
    replayer = replayer or Replayer(meas)
    scales = channel_scales(meas)
    users = EffectSet.of(customs)
    model = base
    for e in effects:
        if isinstance(e, ActiveEffect):
            model = model.with_effect(e)
        elif isinstance(e, CustomEffect):
            model = model.with_effect(e.activate(**e.spec.typical_values()))
        else:
            active = model.effect(e)  # a user effect already in the model brings its CustomEffect
            custom = active.custom if active is not None else users.get(e)
            spec = custom.spec if custom is not None else users.lookup(e)  # unknown: raises, listing the allowed
            model = model.with_effect(ActiveEffect(e, spec.typical_values(), custom=custom))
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
        return residual_vector(meas, replayer, model_at(theta), scales, x0)

    r_base = residual_vector(meas, replayer, base, scales, x0)
    for j, i in enumerate(index):
        name, spec = free[i]
        if name == "sensor_bias" and spec.name in meas.output_channels and model.value(name, spec.name) == spec.typical:
            # An additive output offset: the least-squares value is the mean residual (closed form seed).
            c = meas.output_channels.index(spec.name)
            part = np.split(r_base, len(meas.output_channels))[c] * scales[spec.name]
            start[j] = float(np.clip(part.mean(), spec.lower, spec.upper))
        elif name == "sensor_bias" and spec.name not in meas.output_channels:
            start[j] = float(np.clip(spec.off, spec.lower, spec.upper))
    closed = [
        j
        for j, i in enumerate(index)
        if not isinstance(x0, str) and free[i][0] == "sensor_bias" and free[i][1].name in meas.output_channels
    ]
    j_index = list(index)
    if closed:
        # With x0 held the offsets are exactly linear: keep their closed-form values, fit the rest.
        theta0 = theta0.copy()
        theta0[[index[j] for j in closed]] = start[closed]
        keep = [j for j in range(len(index)) if j not in closed]
        index, lower, upper, typical, start = (
            [index[j] for j in keep],
            lower[keep],
            upper[keep],
            typical[keep],
            start[keep],
        )
    if any((free[i][0], free[i][1].name) in SPECTRAL for i in index):
        at_off = model_at(
            np.array(
                [free[i][1].off if (free[i][0], free[i][1].name) in SPECTRAL else start[j] for j, i in enumerate(index)]
            )
        )
        start = spectral_seed(meas, replayer, at_off, at_off.vector()[index], [free[i] for i in index])
        start = _scan(start, [free[i] for i in index], residual)
    if index:
        sol = least_squares(
            residual, start, bounds=(lower, upper), x_scale=typical, method="trf", max_nfev=max_nfev, diff_step=1e-3
        )
        x_fit, r, jac = sol.x, sol.fun, sol.jac
    else:
        x_fit, r, jac = start, residual(start), np.zeros((len(r_base), 0))
    fitted = model_at(x_fit)
    dof = max(len(r) - len(index), 1)
    sigma2 = float(r @ r) / dof
    n_eff = min(effective_n(p) for p in np.split(r, n_ch)) * n_ch
    inflation = len(r) / max(n_eff, 1.0)
    try:
        std = np.sqrt(np.maximum(np.diag(np.linalg.inv(jac.T @ jac) * sigma2 * inflation), 0.0))
    except np.linalg.LinAlgError:
        std = np.full(len(index), np.nan)
    params = {name: dict(fitted.effect(name).values) for name in fitted_names}
    unc: dict[str, dict[str, float]] = {name: {p: float("nan") for p in params[name]} for name in params}
    for j, i in enumerate(index):
        name, spec = free[i]
        unc[name][spec.name] = float(std[j])
    for j in closed:
        name, spec = free[j_index[j]]
        part = np.split(r, n_ch)[meas.output_channels.index(spec.name)] * scales[spec.name]
        unc[name][spec.name] = float(np.std(part) / np.sqrt(max(effective_n(part), 1.0)))
    if progress:
        progress(f"fitted {sorted(fitted_names)} in {count['n']} replays")
    rep = replayer.run(fitted, x0=x0)
    return FitResult(
        fitted, params, unc, nrmse_of(r_base, n_ch), nrmse_of(r, n_ch), rep.fit_percent(meas), count["n"] + 2
    )
