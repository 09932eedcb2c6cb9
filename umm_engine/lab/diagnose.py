"""Which physical effect is missing: fit every catalog candidate, rank by what it explains, give a verdict.

For each candidate visible in the measurement's slider mode the effect's parameters are fitted by output
error (`fitting.fit_effects`) on the first part of the record and judged on the held-out rest, so an
effect that only fits noise gains nothing. A candidate is *significant* when both
- on the held-out segment it lowers the mean NRMSE by at least `min_improvement_percent`, and
- on the fit segment its information criterion beats the baseline: N_eff ln(SSR / SSR_0) + k ln(N_eff) <
  -`min_bic_gain`, with N_eff the effective sample size of the autocorrelated 100 Hz residual (not N,
  which would reward over-fitting).
Verdict: the best significant candidate is the missing effect; with none, the model "explains the data to
within the noise" when the baseline residual is white on every channel, else the error is "unexplained"
and the channel with the largest non-white residual and its spectral peak are named.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.catalog import CATALOG, EffectError, LabModel
from umm_engine.lab.compare import CompareReport, compare_signals
from umm_engine.lab.fitting import FitResult, channel_scales, effective_n, fit_effects, residual_vector
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.nrmse import mean_nrmse, nrmse
from umm_engine.lab.replay import Replayer


@dataclass(frozen=True)
class DiagnoseSettings:
    """How candidates are fitted and judged."""

    holdout_fraction: float = 0.3  #: last share of the record kept for judging, -
    min_improvement_percent: float = 5.0  #: held-out mean-NRMSE improvement needed, %
    min_bic_gain: float = 10.0  #: information-criterion gain needed on the fit segment, -
    max_nfev: int = 12  #: least-squares evaluations per candidate (ranking; `umm fit` fits fully)
    #: A non-white residual counts as unexplained only when its RMS exceeds the noise level this many times.
    noise_ratio: float = 1.5

    def __post_init__(self) -> None:
        if not 0.05 <= self.holdout_fraction <= 0.6:
            raise ValueError(f"holdout_fraction = {self.holdout_fraction!r}: allowed [0.05, 0.6]")


@dataclass(frozen=True)
class Candidate:
    """One fitted candidate effect and the evidence for it."""

    effect: str
    params: dict[str, float]
    uncertainty: dict[str, float]
    nrmse: float  #: mean NRMSE over the whole record with the effect added
    holdout_nrmse: float  #: mean NRMSE on the held-out segment
    improvement_percent: float  #: held-out improvement over the baseline, %
    bic_gain: float  #: baseline minus candidate information criterion on the fit segment
    significant: bool
    explanation: str
    fit_percent: dict[str, float]

    def as_dict(self) -> dict[str, object]:
        return {
            "effect": self.effect,
            "params": self.params,
            "uncertainty": self.uncertainty,
            "nrmse": self.nrmse,
            "holdout_nrmse": self.holdout_nrmse,
            "improvement_percent": self.improvement_percent,
            "bic_gain": self.bic_gain,
            "significant": self.significant,
            "explanation": self.explanation,
            "fit_percent": self.fit_percent,
        }


@dataclass(frozen=True)
class Diagnosis:
    baseline_nrmse: float
    baseline_fit_percent: dict[str, float]
    baseline_report: CompareReport
    candidates: tuple[Candidate, ...]  #: best first
    missing_effect: str | None
    unexplained: dict[str, float | str] | None
    message: str

    def as_dict(self) -> dict[str, object]:
        return {
            "baseline": {
                "nrmse": self.baseline_nrmse,
                "fit_percent": self.baseline_fit_percent,
                "whiteness": {c: r.whiteness.verdict for c, r in self.baseline_report.channels.items()},
            },
            "candidates": [c.as_dict() for c in self.candidates],
            "verdict": {
                "missing_effect": self.missing_effect,
                "unexplained": self.unexplained,
                "message": self.message,
            },
        }


def _split(meas: Measurement, fraction: float) -> tuple[Measurement, slice]:
    """The fitting part (first 1 - fraction of the record) and the held-out rows."""
    n_fit = round(meas.n * (1.0 - fraction))
    return meas.slice(0, n_fit), slice(n_fit, meas.n)


def _segment_nrmse(meas: Measurement, outputs: dict[str, np.ndarray], rows: slice) -> float:
    """The headline error (`umm_engine.lab.nrmse`) on the samples `rows`."""
    return mean_nrmse({c: nrmse(meas.columns[c][rows], outputs[c][rows]) for c in meas.output_channels}).value


def _bic_gain(r0: np.ndarray, r1: np.ndarray, k: int, n_channels: int) -> float:
    n_eff = sum(effective_n(p) for p in np.split(r0, n_channels))
    ssr0, ssr1 = float(r0 @ r0), float(r1 @ r1)
    if ssr1 <= 0:
        return math.inf
    return -(n_eff * math.log(ssr1 / ssr0) + k * math.log(max(n_eff, 2.0)))


def _explain(effect: str, fit: FitResult, improvement: float, significant: bool, base_fit: dict[str, float]) -> str:
    spec = CATALOG[effect]
    gains = {c: fit.fit_percent[c] - base_fit[c] for c in fit.fit_percent}
    best = max(gains, key=gains.get)
    values = ", ".join(f"{p} = {v:.4g} {spec.param(p).unit}" for p, v in fit.params.get(effect, {}).items())
    verdict = "explains a significant part of the error" if significant else "does not explain the error beyond noise"
    return (
        f"{effect} ({values}) {verdict}: held-out error {improvement:+.1f} %, largest gain on {best} "
        f"({base_fit[best]:.2f} % -> {fit.fit_percent[best]:.2f} % fit). Signature: {spec.signature}."
    )


def measurement_report(meas: Measurement, outputs: dict[str, np.ndarray]) -> CompareReport:
    """`compare_signals` of a measurement against model outputs, with the nominal model's modes (Hz) to match."""
    from umm_engine.model.dynamics import Model
    from umm_engine.model.linearize import linearize, modes

    inputs = {k: meas.columns[k] for k in ("tau_p1", "tau_p2", "p_s", "f_s") if k in meas.columns}
    try:
        model = Model(LabModel.for_measurement(meas).params())
        x_r = np.zeros(12)
        hz = [m.frequency_hz for m in modes(linearize(model, x_r, np.zeros(3)), model) if m.frequency_hz > 0.2]
    except ValueError:
        hz = []
    return compare_signals(meas.t, {c: meas.columns[c] for c in meas.output_channels}, outputs, inputs, modes_hz=hz)


def _noise_ratio(residual: np.ndarray, Ts: float) -> float:
    """RMS of the residual over the RMS of its white sensor-noise part.

    The noise level is read off the residual's spectrum above 30 Hz, where no mode of the machine lives
    (its fastest is the 8-10 Hz beta mode): white noise has the same density there as everywhere.
    """
    from scipy.signal import welch

    fs = 1.0 / Ts
    f, P = welch(residual - residual.mean(), fs=fs, nperseg=min(len(residual), 256))
    band = f >= min(30.0, 0.6 * fs / 2)
    noise_var = float(np.median(P[band])) * fs / 2 if np.any(band) else 0.0
    var = float(np.var(residual))
    return math.inf if noise_var <= 0 else math.sqrt(var / noise_var)


def _resonance(meas: Measurement, residual: np.ndarray, psd_peak_hz: float) -> tuple[float, str]:
    """Frequency of the unexplained dynamics: the peak of the input -> residual frequency response.

    A residual driven by the inputs peaks in its spectrum where the input has power (a multisine line
    near the resonance); dividing by the input's spectrum (H1 = S_ue / S_uu) and keeping frequencies where
    the coherence shows a real input-output relation puts the peak at the mode itself.
    """
    from scipy.signal import coherence, csd, welch

    fs = 1.0 / meas.Ts
    nper = min(len(residual), round(10.0 * fs))
    best = (0.0, math.nan, "")
    for name in ("tau_p1", "tau_p2"):
        u = meas.columns.get(name)
        if u is None or np.std(u) == 0:
            continue
        f, Puu = welch(u, fs=fs, nperseg=nper)
        _, Pue = csd(u, residual, fs=fs, nperseg=nper)
        _, Coh = coherence(u, residual, fs=fs, nperseg=nper)
        H = np.abs(Pue) / np.maximum(Puu, 1e-30)
        ok = (f > 0.3) & (f < 0.45 * fs) & (Coh > 0.5) & (Puu > 1e-2 * Puu.max())
        if not np.any(ok):
            continue
        i = np.flatnonzero(ok)[np.argmax(H[ok])]
        band = (f > 0.3) & (f < 0.45 * fs)
        score = float(np.mean(Coh[band]))  # the input that drives the residual is coherent with it broadly
        if score > best[0]:
            best = (score, float(f[i]), f"peak of the {name} -> residual response")
    if best[1] == best[1]:
        return best[1], best[2]
    return float(psd_peak_hz), "peak of the residual spectrum"


def diagnose(
    meas: Measurement,
    base: LabModel | None = None,
    candidates: Sequence[str] | None = None,
    settings: DiagnoseSettings | None = None,
    progress: Callable[[str], None] | None = None,
    map_fn: Callable[[Callable, Iterable], Iterable] = map,
) -> Diagnosis:
    """Fit each candidate effect on top of `base` and say which one (if any) is missing.

    candidates: catalog effect names (default: the whole catalog). User effects are not candidates (fit
    them with `fitting.fit_effects`); `base` may carry active ones. map_fn lets a caller fit candidates in
    parallel (the engine itself starts no threads).
    """
    settings = settings or DiagnoseSettings()
    base = base or LabModel.for_measurement(meas)
    unknown = [n for n in (candidates or ()) if n not in CATALOG]
    if unknown:
        raise EffectError(
            f"diagnose: candidate(s) {unknown} are not catalog effects; allowed {list(CATALOG)} "
            "(user effects are fitted with fit_effects, not diagnosed)"
        )
    present = {e.name for e in base.effects}
    names = [n for n in (candidates or list(CATALOG)) if n not in present and CATALOG[n].visible(meas.slider_mode)]
    full = Replayer(meas)
    rep0 = full.run(base)
    fit_meas, hold = _split(meas, settings.holdout_fraction)
    fit_rep = Replayer(fit_meas)
    scales = channel_scales(fit_meas)
    n_ch = len(meas.output_channels)
    r0 = residual_vector(fit_meas, fit_rep, base, scales, rep0.x0)
    base_hold = _segment_nrmse(meas, rep0.outputs, hold)
    base_fit = rep0.fit_percent(meas)

    def one(item: tuple[int, str]) -> Candidate:
        i, name = item
        if progress:
            progress(f"[{i + 1}/{len(names)}] fitting {name}")
        fit = fit_effects(
            fit_meas, base, [name], replayer=fit_rep, max_nfev=settings.max_nfev, refit_existing=False, x0=rep0.x0
        )
        rep = full.run(fit.model, x0=rep0.x0)
        hold_nrmse = _segment_nrmse(meas, rep.outputs, hold)
        improvement = 100.0 * (1.0 - hold_nrmse / base_hold) if base_hold > 0 else 0.0
        r1 = residual_vector(fit_meas, fit_rep, fit.model, scales, rep0.x0)
        gain = _bic_gain(r0, r1, len(CATALOG[name].params), n_ch)
        significant = improvement >= settings.min_improvement_percent and gain > settings.min_bic_gain
        whole = rep.fit_percent(meas)
        return Candidate(
            name,
            fit.params.get(name, {}),
            fit.uncertainty.get(name, {}),
            rep.nrmse(meas),
            hold_nrmse,
            improvement,
            gain,
            significant,
            _explain(
                name,
                FitResult(fit.model, fit.params, fit.uncertainty, fit.nrmse_before, fit.nrmse_after, whole, fit.n_eval),
                improvement,
                significant,
                base_fit,
            ),
            whole,
        )

    found = sorted(map_fn(one, list(enumerate(names))), key=lambda c: (not c.significant, -c.improvement_percent))
    report = measurement_report(meas, rep0.outputs)
    best = found[0] if found and found[0].significant else None
    unexplained = None
    if best is not None:
        message = f"missing effect: {best.effect} (held-out error down {best.improvement_percent:.1f} %)"
    elif not (
        bad := [
            ch
            for ch in report.channels.values()
            if not ch.whiteness.white
            and _noise_ratio(meas.columns[ch.name] - rep0.outputs[ch.name], meas.Ts) > settings.noise_ratio
        ]
    ):
        message = (
            "the model explains the data to within the noise: on every channel the residual is white or "
            f"within {settings.noise_ratio:g}x of the sensor-noise level"
        )
    else:
        worst = max(bad, key=lambda ch: ch.nrmse)
        hz, source = _resonance(meas, meas.columns[worst.name] - rep0.outputs[worst.name], worst.spectrum.peak_hz)
        unexplained = {"channel": worst.name, "frequency_hz": hz, "nrmse": float(worst.nrmse), "source": source}
        message = (
            f"unexplained error: no catalog effect explains it; it sits on {worst.name} at "
            f"{hz:.2f} Hz ({source}; fit {worst.fit_percent:.2f} %)"
        )
    return Diagnosis(
        rep0.nrmse(meas), base_fit, report, tuple(found), best.effect if best else None, unexplained, message
    )
