"""Which physical effect is missing: screen every catalog candidate, fit the best fully, give an honest verdict.

1. Screening (all candidates at once, about two replays' time): the output sensitivities of every candidate
   parameter along the baseline's replay (`screening.output_sensitivities`, the model linearised about the
   trajectory) give each candidate's Gauss-Newton estimate by bounded linear least squares on the fit
   segment (the first 1 - `holdout_fraction` of the record) and the share of its squared error that step
   removes. Mode-frequency scales (`fitting.SPECTRAL`) are screened from their spectral seed instead (one
   more replay), where the beat of a wrong frequency makes the cost non-convex.
2. Output-error fits, best screened first (`screening.refine`: the nonlinear replay with the sensitivities
   as Jacobian, one replay per iteration; the initial state estimated with the start model and again for
   the fitted one), until a fitted candidate is significant and at the noise level, at most `max_refine`;
   candidates the linearisation cannot tell apart (`TIE`) are fitted together through `map_fn`. If none
   is, and `exhaustive`, the other candidates are fitted from their typical values (large effects defeat
   a linearisation): the verdict "no catalog effect explains it" is only given after every one was fitted.
3. Judging (`umm_engine.lab.verdicts`): a candidate is *significant* when on the held-out segment it lowers
   the mean NRMSE by `min_improvement_percent` and on the fit segment its information criterion beats the
   baseline's by `min_bic_gain` (`verdicts.judge_candidate`). The best significant fitted candidate is the
   missing effect only when, fitted, it leaves a residual at the noise level
   (`verdicts.residual_at_noise_level`: white, or within `noise_ratio` times the sensor noise, on every
   channel), or when it does so fitted together with the model's own effects (fitted earlier without it)
   or with one of the next two significant candidates (two effects at once: diagnose again after fitting it).
   Otherwise the verdict is *partial*: what the candidate explains (`explained_percent`: the share of the
   held-out squared error it removes, `verdicts.explained_percent`) and where the rest is
   (`verdicts.locate_unexplained`: channel and frequency). With no significant candidate: "within the
   noise", or unexplained on the baseline. `Diagnosis.cost` counts the whole-record replays and sensitivity
   passes used (the x0 estimates, a fraction of a replay each, are counted as one).
The result types live in `umm_engine.lab.diagnosis` and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.catalog import CATALOG, EffectError, LabModel
from umm_engine.lab.compare import CompareReport, measurement_report
from umm_engine.lab.diagnosis import Candidate, DiagnoseSettings, Diagnosis
from umm_engine.lab.fitting import SPECTRAL, channel_scales, spectral_seed
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.nrmse import fit_percent, mean_nrmse, nrmse
from umm_engine.lab.refine import refine
from umm_engine.lab.replay import Replayer
from umm_engine.lab.screening import Sensitivities, linear_step, output_sensitivities
from umm_engine.lab.verdicts import (
    baseline_n_eff,
    judge_candidate,
    locate_unexplained,
    residual_at_noise_level,
    segment_nrmse,
)

__all__ = ["Candidate", "DiagnoseSettings", "Diagnosis", "diagnose", "measurement_report"]

#: A screened candidate is fitted fully only if, linearised, it removes at least this share of the held-out
#: squared error, % (on a record the model explains, none does: nothing is fitted).
MIN_SCREENED_PERCENT = 1.0
#: Candidates whose screened share is within this ratio of the best's are fitted together (through map_fn):
#: the linearisation cannot tell them apart (input_delay and actuator_lag agree to first order).
TIE = 0.9
#: Evaluations per candidate in the exhaustive round (a check that it cannot reach the noise level; the
#: candidates the screening ranks first get `max_nfev`).
EXHAUSTIVE_NFEV = 6


@dataclass
class _Context:
    """What every candidate is judged against: the baseline's outputs and residuals."""

    meas: Measurement
    base: LabModel
    scales: dict[str, float]
    fit: slice
    hold: slice
    outputs0: dict[str, np.ndarray]
    r0: np.ndarray
    hold0: dict[str, float]
    base_fit: dict[str, float]
    settings: DiagnoseSettings
    n_eff: float = 0.0  #: effective sample size of r0 (verdicts.baseline_n_eff)

    def residual(self, outputs: dict[str, np.ndarray]) -> np.ndarray:
        m, f = self.meas, self.fit
        return np.concatenate([(m.columns[c][f] - outputs[c][f]) / self.scales[c] for c in self.scales])

    def candidate(self, name: str, values: dict, unc: dict, outputs: dict, fitted: bool) -> Candidate:
        meas, s = self.meas, self.settings
        hold = segment_nrmse(meas, outputs, self.hold)
        j = judge_candidate(
            self.hold0,
            hold,
            self.r0,
            self.residual(outputs),
            len(values),
            len(self.scales),
            s.min_improvement_percent,
            s.min_bic_gain,
            self.n_eff,
        )
        whole = {c: fit_percent(meas.columns[c], outputs[c]) for c in meas.output_channels}
        spec = CATALOG[name]
        gains = {c: whole[c] - self.base_fit[c] for c in whole}
        top = max(gains, key=gains.get)
        vals = ", ".join(f"{p} = {v:.4g} {spec.param(p).unit}" for p, v in values.items())
        how = "explains a significant part of the error" if j.significant else "does not explain the error beyond noise"
        if not fitted:
            how = f"(screened, linearised) {'may explain' if j.significant else 'does not explain'} part of the error"
        text = (
            f"{name} ({vals}) {how}: held-out error {j.improvement_percent:+.1f} % ({j.explained_percent:.1f} % of "
            f"the squared error), largest gain on {top} ({self.base_fit[top]:.2f} % -> {whole[top]:.2f} % fit). "
            f"Signature: {spec.signature}."
        )
        mean = mean_nrmse({c: nrmse(meas.columns[c], outputs[c]) for c in meas.output_channels}).value
        hold_mean = mean_nrmse(hold).value
        return Candidate(
            name,
            values,
            unc,
            mean,
            hold_mean,
            j.improvement_percent,
            j.bic_gain,
            j.significant,
            text,
            whole,
            j.explained_percent,
            fitted,
        )


def _pnames(name: str) -> list[str]:
    return [p.name for p in CATALOG[name].params]


def _params_of(name: str) -> list[tuple[str, str]]:
    return [(name, p.name) for p in CATALOG[name].params]


def _screen(ctx: _Context, name: str, sens: Sensitivities, cols: list[int], theta: np.ndarray, base_out: dict):
    """The linearised estimate of one candidate from sensitivity columns `cols` about outputs `base_out`."""
    specs = [CATALOG[name].param(p) for _, p in _params_of(name)]
    lower = np.array([s.lower for s in specs])
    upper = np.array([s.upper for s in specs])
    typical = np.array([abs(s.scale) or 1.0 for s in specs])
    r = ctx.r0 if base_out is ctx.outputs0 else ctx.residual(base_out)
    J = sens.matrix(ctx.scales, ctx.fit, cols)
    new = linear_step(J, r, theta, lower, upper, typical)
    d = new - theta
    # einsum, not BLAS: these products are small, and a threaded BLAS costs more in start-up than it saves
    outputs = {c: base_out[c] + np.einsum("ij,j->i", sens.columns[c][:, cols], d) for c in ctx.scales}
    r1 = r - np.einsum("ij,j->i", J, d)
    ssr0 = float(np.einsum("i,i->", r, r))
    share = 100.0 * (1.0 - float(np.einsum("i,i->", r1, r1)) / ssr0) if ssr0 > 0 else 0.0
    return new, outputs, share


def diagnose(
    meas: Measurement,
    base: LabModel | None = None,
    candidates: Sequence[str] | None = None,
    settings: DiagnoseSettings | None = None,
    progress: Callable[[str], None] | None = None,
    map_fn: Callable[[Callable, Iterable], Iterable] = map,
) -> Diagnosis:
    """Screen each candidate effect on top of `base`, fit the best fully and say what (if anything) is missing.

    candidates: catalog effect names (default: the whole catalog). User effects are not candidates (fit
    them with `fitting.fit_effects`); `base` may carry active ones (then the replays run on the Python
    path). map_fn lets a caller fit the refined candidates in parallel (the engine itself starts no threads).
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
    say = progress or (lambda _msg: None)
    full = Replayer(meas)
    rep0 = full.run(base)
    x0 = np.asarray(rep0.x0)
    cost = {"replays": 1, "sensitivity_passes": 0}
    n_fit = round(meas.n * (1.0 - settings.holdout_fraction))
    fit, hold = slice(0, n_fit), slice(n_fit, meas.n)
    scales = channel_scales(meas.slice(0, n_fit))
    out0 = {c: np.asarray(rep0.outputs[c]) for c in meas.output_channels}
    ctx = _Context(meas, base, scales, fit, hold, out0, np.empty(0), segment_nrmse(meas, out0, hold), {}, settings)
    ctx.r0 = ctx.residual(out0)
    ctx.n_eff = baseline_n_eff(ctx.r0, len(scales))
    ctx.base_fit = rep0.fit_percent(meas)

    # 1. screening
    params = [pp for n in names for pp in _params_of(n)]
    say(f"screening {len(names)} candidates ({len(params)} parameters) from linearised sensitivities")
    sens = output_sensitivities(meas, base, rep0.x, params, accurate=False) if params else None
    cost["sensitivity_passes"] += 1 if params else 0
    screened: dict[str, tuple[np.ndarray, dict]] = {}
    for name in names:
        cols = [params.index(pp) for pp in _params_of(name)]
        theta = np.array([base.value(name, p) for _, p in _params_of(name)])
        if any((name, p) in SPECTRAL for _, p in _params_of(name)):
            specs = [(name, CATALOG[name].param(p)) for _, p in _params_of(name)]
            seed = spectral_seed(meas, None, base, theta, specs, outputs=out0)
            if np.max(np.abs(seed - theta) / np.maximum(np.abs(theta), 1e-12)) > 2e-3:
                seeded = base.with_effect(
                    name, **{p: float(v) for (_, p), v in zip(_params_of(name), seed, strict=True)}
                )
                rep_s = full.run(seeded, x0=x0)
                s_seed = output_sensitivities(meas, seeded, rep_s.x, _params_of(name), accurate=False)
                cost["replays"] += 1
                cost["sensitivity_passes"] += 1
                outs = {c: np.asarray(rep_s.outputs[c]) for c in meas.output_channels}
                screened[name] = _screen(ctx, name, s_seed, list(range(len(cols))), seed, outs)
                continue
        screened[name] = _screen(ctx, name, sens, cols, theta, out0)
    found = {
        n: ctx.candidate(n, dict(zip([p for _, p in _params_of(n)], map(float, th), strict=True)), {}, out, False)
        for n, (th, out, _) in screened.items()
    }
    # Ranked by the squared error the linear step removes on the fit segment (the held-out prediction
    # of a large effect is where linearisation errs most), fitted fully from the best.
    order = sorted(names, key=lambda n: -screened[n][2])

    # 2. full output-error fits, best screened first, until one leaves the noise level (or max_refine)
    queue = [n for n in order if screened[n][2] >= MIN_SCREENED_PERCENT]
    total = max(len(names), 1)
    fits: dict[str, tuple] = {}

    def fit_one(names: Sequence[str], start: np.ndarray, max_nfev: int = settings.max_nfev) -> tuple:
        """Fit the effects `names` together on top of `base` from `start`: (RefinedFit, outputs, NoiseLevel)."""
        say(f"[{min(len(fits) + 1, total)}/{total}] fitting {' + '.join(names)} by output error")
        pp = [q for n in names for q in _params_of(n)]
        # The initial state estimated for every trial model ("fit"), as the judging replays it: one estimated
        # with a model that lacks the effect is biased, and biases the fit (a friction by per cents).
        rf = refine(meas, full, base, pp, start, "fit", scales, fit, max_nfev)
        cost["replays"] += rf.replays
        cost["sensitivity_passes"] += rf.sensitivity_passes
        return rf, rf.outputs, residual_at_noise_level(meas, rf.outputs, settings.noise_ratio)

    def record(name: str, result: tuple) -> None:
        fits[name] = result
        rf, outputs, _ = result
        keep = [i for i, (n, _) in enumerate(rf.params) if n == name]
        found[name] = ctx.candidate(
            name,
            {rf.params[i][1]: float(rf.theta[i]) for i in keep},
            {rf.params[i][1]: float(rf.uncertainty[i]) for i in keep},
            outputs,
            True,
        )

    def done() -> bool:
        return any(found[n].significant and f[2].at_noise for n, f in fits.items())

    while queue and len(fits) < settings.max_refine and not done():
        lead = screened[queue[0]][2]
        batch = [n for n in queue if screened[n][2] >= TIE * lead][: settings.max_refine - len(fits)]
        queue = [n for n in queue if n not in batch]
        for name, result in map_fn(lambda n: (n, fit_one([n], screened[n][0])), batch):
            record(name, result)
    if settings.exhaustive and not done() and (fits or queue):
        # The linearisation misjudges large effects (a stiffness that shifts a mode, a friction that makes the
        # slider stick): before saying that no catalog effect explains the data, fit the others from their
        # typical values, best screened first.
        rest = [n for n in order if n not in fits]
        for name in rest:
            if done():
                break
            typical = np.array([CATALOG[name].param(p).typical for p in _pnames(name)])
            record(name, fit_one([name], typical, min(settings.max_nfev, EXHAUSTIVE_NFEV)))
    at_noise = {n for n, f in fits.items() if f[2].at_noise}
    ranked = sorted(
        found.values(),
        key=lambda c: (not c.fitted, not c.significant, c.effect not in at_noise, -c.improvement_percent),
    )
    also = None
    best = ranked[0] if ranked and ranked[0].fitted and ranked[0].significant else None
    if best is not None and best.effect not in at_noise:
        # The best, fitted alone, may leave the error of the model's own effects (fitted earlier without it)
        # or of a second missing effect. It is the (first) missing effect when, fitted together with the
        # model's effects (and one more significant candidate), the residual comes to the noise level.
        existing = [e.name for e in base.effects if e.custom is None]
        values = {e.name: dict(e.values) for e in base.effects}
        values[best.effect] = best.params
        pairs = [[]] if existing else []
        pairs += [[c.effect] for c in ranked[1:] if c.fitted and c.significant][:2]
        for extra in pairs:
            for c in ranked:
                if c.effect in extra:
                    values[c.effect] = c.params
            group = [best.effect, *extra, *existing]
            start = np.array([values[n][p] for n in group for p in _pnames(n)])
            if fit_one(group, start)[2].at_noise:
                also = extra[0] if extra else ""
                break
    return _verdict(ctx, rep0, ranked, fits, also, cost)


def _verdict(ctx: _Context, rep0, ranked: list[Candidate], fits: dict, also: str | None, cost: dict) -> Diagnosis:
    """Step 3 of the module docstring."""
    meas, s = ctx.meas, ctx.settings
    outputs0 = ctx.outputs0

    def report() -> CompareReport:
        return measurement_report(meas, outputs0)

    best = ranked[0] if ranked and ranked[0].fitted and ranked[0].significant else None
    partial = unexplained = None
    missing = None
    if best is None:
        level = residual_at_noise_level(meas, ctx.outputs0, s.noise_ratio)
        unexplained = locate_unexplained(meas, ctx.outputs0, level)
        if unexplained is None:
            message = (
                "the model explains the data to within the noise: on every channel the residual is white or "
                f"within {s.noise_ratio:g}x of the sensor-noise level"
            )
        else:
            message = (
                f"unexplained error: no catalog effect explains it; it sits on {unexplained['channel']} at "
                f"{unexplained['frequency_hz']:.2f} Hz ({unexplained['source']}; "
                f"fit {unexplained['fit_percent']:.2f} %)"
            )
        return Diagnosis(rep0.nrmse(meas), ctx.base_fit, report, tuple(ranked), None, unexplained, message, None, cost)
    out1, level = fits[best.effect][1], fits[best.effect][2]
    if level.at_noise or also is not None:
        missing = best.effect
        message = f"missing effect: {best.effect} (held-out error down {best.improvement_percent:.1f} %)"
        if also:
            message += f"; {also} explains the rest to within the noise (diagnose again with {best.effect} fitted)"
        elif also is not None:
            message += " (to within the noise once the model's effects are refitted with it)"
    else:
        partial = {
            "effect": best.effect,
            "explained_percent": best.explained_percent,
            "improvement_percent": best.improvement_percent,
            "params": best.params,
        }
        unexplained = locate_unexplained(meas, out1, level)
        message = (
            f"no catalog effect explains the data: the best, {best.effect}, explains {best.explained_percent:.1f} % "
            f"of the held-out squared error (held-out error down {best.improvement_percent:.1f} %); the rest is "
            f"unexplained, on {unexplained['channel']} at {unexplained['frequency_hz']:.2f} Hz "
            f"({unexplained['source']}; fit {unexplained['fit_percent']:.2f} % with {best.effect})"
        )
    return Diagnosis(
        rep0.nrmse(meas), ctx.base_fit, report, tuple(ranked), missing, unexplained, message, partial, cost
    )
