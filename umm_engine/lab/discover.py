"""Discover terms outside the catalog: sparse regression of the residual generalised force, judged by output error.

1. Residual generalised force per row (eq 10): from the measured coordinates, centred Savitzky-Golay
   estimates of q, dq, ddq; R = M(q) (ddq_meas - ddq_model(q, dq, u)), the force the model lacks on the
   right-hand side (the slider row only with the slider force-driven; kinematic: ddp_s is the measured
   one in both, so that row's difference is zero). The same operator applied to the model's own replay
   (smoothed alike) is subtracted: the smoothing's bias on what the model already explains cancels.
2. Sparse regression of each row's R on the library (`term_library`: readable functions of state and
   inputs), the sparsity chosen on the held-out last part of the record.
3. Each row's terms, strongest row first, become ONE user effect (`terms.terms_effect`), refined by output
   error (`fitting.fit_effects`) on the fitting part and accepted only when they lower the held-out error
   as diagnose demands of a catalog effect (`DiagnoseSettings.min_improvement_percent` and the BIC gain).
4. "explained": the residual then is at the noise level on every channel (diagnose's rule). With nothing
   accepted and error left, it refuses to invent: no term, and the channel and frequency of what remains.
PySINDy is not used: our rows are generalised forces through M(q), the sparsity is chosen on held-out
data and terms are accepted by output error, which leaves it only STLSQ (and costs scikit-learn's import).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import savgol_filter

from umm_engine.errors import FieldError
from umm_engine.jsonable import jsonable
from umm_engine.lab.catalog import LabModel
from umm_engine.lab.diagnosis import DiagnoseSettings
from umm_engine.lab.fitting import channel_scales, fit_effects
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.nrmse import mean_nrmse, nrmse
from umm_engine.lab.replay import Replayer
from umm_engine.lab.term_library import forward_select, library, normalise, prune
from umm_engine.lab.terms import RATES, ROWS, Term, effect_terms, term_forces, terms_effect
from umm_engine.lab.verdicts import bic_gain, locate_unexplained, residual_at_noise_level, segment_nrmse

EFFECT_NAME = "discovered"
MIN_SAMPLES_PER_WINDOW = 10  #: a record shorter than this many smoothing windows is refused


@dataclass(frozen=True)
class DiscoverSettings:
    """How the residual force is estimated, regressed and judged (judging: diagnose's settings)."""

    savgol_window: int = 21  #: samples of the centred Savitzky-Golay fit (odd), -
    savgol_degree: int = 5  #: its polynomial degree, -
    max_terms_per_row: int = 2  #: at most this many terms per row, -
    min_force_gain: float = 0.05  #: a term enters while it explains this share of the held-out residual force, -
    max_candidates: int = 3  #: rows tried by output error (strongest first), -
    max_nfev: int = 8  #: output-error evaluations per tried row, -
    judge: DiagnoseSettings = field(default_factory=DiagnoseSettings)

    def __post_init__(self) -> None:
        checks = {
            "savgol_window": (self.savgol_window, 7, 101),
            "savgol_degree": (self.savgol_degree, 2, 8),
            "max_terms_per_row": (self.max_terms_per_row, 1, 6),
            "min_force_gain": (self.min_force_gain, 0.001, 0.9),
            "max_candidates": (self.max_candidates, 1, 6),
            "max_nfev": (self.max_nfev, 2, 100),
        }
        for name, (v, lo, hi) in checks.items():
            kind = float if name == "min_force_gain" else int
            if isinstance(v, bool) or not isinstance(v, (int, kind)) or not lo <= v <= hi:
                raise FieldError(name, f"{name} = {v!r}: allowed {kind.__name__} in [{lo}, {hi}]")
        if not isinstance(self.judge, DiagnoseSettings):
            raise FieldError("judge", f"judge = {self.judge!r}: must be a DiagnoseSettings")
        if self.savgol_window % 2 == 0 or self.savgol_degree >= self.savgol_window:
            raise FieldError(
                "savgol_window",
                f"savgol_window = {self.savgol_window!r}: must be odd and above savgol_degree ({self.savgol_degree})",
            )


@dataclass(frozen=True)
class Discovery:
    """What `discover` found: accepted terms (fitted coefficients), error before and after, the verdict."""

    terms: tuple[Term, ...]
    nrmse_before: float  #: mean NRMSE of the base model over the record
    nrmse_after: float  #: with the accepted terms
    explained: bool  #: the residual is at the noise level on every channel after the accepted terms
    message: str
    model: LabModel  #: the base with the accepted terms' effect (the base itself when none)
    unexplained: dict[str, object] | None = None  #: {"channel", "frequency_hz", "nrmse", "source"}
    candidates: tuple[dict[str, object], ...] = ()  #: every row tried: its terms and the evidence
    candidates_considered: int = 0  #: library columns kept after pruning, summed over rows
    replays: int = 0  #: model replays of the record (or its fitting part) used
    #: for plots: t, residual force R (N, 6) and the accepted terms' part of it, output errors before and after
    series: dict[str, object] | None = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict[str, object]:
        """Plain JSON (`umm_engine.jsonable`: no NaN or inf, e.g. an infinite BIC gain becomes null)."""
        return jsonable(
            {
                "terms": [t.as_dict() for t in self.terms],
                "nrmse_before": self.nrmse_before,
                "nrmse_after": self.nrmse_after,
                "explained": self.explained,
                "message": self.message,
                "unexplained": self.unexplained,
                "candidates": list(self.candidates),
                "candidates_considered": self.candidates_considered,
                "replays": self.replays,
            }
        )


def unexplained_error(
    meas: Measurement, outputs: dict[str, np.ndarray], settings: DiagnoseSettings | None = None
) -> dict[str, object] | None:
    """Diagnose's noise-level rule (`verdicts`): None when every channel's residual is at the noise level, else
    the worst channel and the frequency of what remains."""
    settings = settings or DiagnoseSettings()
    level = residual_at_noise_level(meas, outputs, settings.noise_ratio)
    return locate_unexplained(meas, outputs, level)


def _states(q: np.ndarray, Ts: float, s: DiscoverSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centred Savitzky-Golay q, dq, ddq (each (N, 6)) of measured coordinates q (N, 6)."""
    w = min(s.savgol_window, q.shape[0] - (1 - q.shape[0] % 2))
    out = [savgol_filter(q, w, s.savgol_degree, deriv=d, delta=Ts, axis=0, mode="interp") for d in (0, 1, 2)]
    return out[0], out[1], out[2]


def _force_operator(
    meas: Measurement, base: LabModel, q_meas: np.ndarray, s: DiscoverSettings
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """R (N, 6) = M(q) (ddq - ddq_model(q, dq, u)) on smoothed coordinates q_meas, and the signals used."""
    q, dq, ddq = _states(q_meas, meas.Ts, s)
    c = meas.columns
    n = meas.n
    kinematic = meas.slider_mode == "kinematic"
    u_cmd = np.column_stack([c["tau_p1"], c["tau_p2"], np.zeros(n) if kinematic else c["f_s"]]).astype(float)
    u = base.transform_inputs(meas.t, u_cmd)
    model = base.model()
    R = np.zeros((n, 6))
    x = np.empty(12)
    for j in range(n):
        x[0::2], x[1::2] = q[j], dq[j]
        if kinematic:
            dx, _ = model.rhs_kinematic(meas.t[j], x, u[j], ddq[j, 5])
        else:
            dx = model.rhs(meas.t[j], x, u[j])
        R[j] = model.mass_matrix(q[j]) @ (ddq[j] - dx[1::2])
    if kinematic:
        R[:, 5] = 0.0
    signals = {r: q[:, i] for i, r in enumerate(ROWS)} | {d: dq[:, i] for i, d in enumerate(RATES)}
    signals |= {"tau_p1": u[:, 0], "tau_p2": u[:, 1], "f_s": u[:, 2]}
    return R, signals


def _coordinates(meas: Measurement, base: LabModel, outputs: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Measured coordinates (N, 6) with the model's sensor biases removed (or a replay's outputs alike)."""
    src = meas.columns if outputs is None else {**meas.columns, **outputs}
    bias = base.bias()
    return np.column_stack([np.asarray(src[r], dtype=float) - bias.get(r, 0.0) for r in ROWS])


def residual_forces(
    meas: Measurement, base: LabModel, model_outputs: dict[str, np.ndarray], settings: DiscoverSettings
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The residual generalised force (N, 6), right-hand side of eq 10, and the smoothed measured signals.

    The operator on the measurement minus the operator on the model's replay (`model_outputs`, its outputs
    as the sensors report them): what the smoothing does to the explained motion cancels.
    """
    R_meas, signals = _force_operator(meas, base, _coordinates(meas, base), settings)
    R_model, _ = _force_operator(meas, base, _coordinates(meas, base, model_outputs), settings)
    return R_meas - R_model, signals


@dataclass
class _Judge:
    """Output-error judging of candidate terms against the current model (diagnose's bar), counting replays."""

    meas: Measurement
    settings: DiscoverSettings
    x0: np.ndarray
    current: LabModel
    outputs: dict[str, np.ndarray]
    full: Replayer
    replays: int = 0

    def __post_init__(self) -> None:
        meas = self.meas
        self.n_fit = round(meas.n * (1.0 - self.settings.judge.holdout_fraction))
        self.hold = slice(self.n_fit, meas.n)
        self.fit_meas = meas.slice(0, self.n_fit)
        self.fit_rep = Replayer(self.fit_meas)
        self.scales = channel_scales(self.fit_meas)
        self.r_cur = self._residual(self.outputs)
        self.terms: list[Term] = []

    def _residual(self, outputs: dict[str, np.ndarray]) -> np.ndarray:
        """The scaled output error on the fitting samples, channels stacked (as `fitting.residual_vector`)."""
        n, c = self.n_fit, self.meas.columns
        return np.concatenate([(c[ch][:n] - outputs[ch][:n]) / self.scales[ch] for ch in self.meas.output_channels])

    def trial(self, row: str, gain: float, terms: list[Term]) -> dict[str, object]:
        """Fit the accepted terms plus `terms` as one effect; accept when the held-out error falls clearly."""
        s, meas = self.settings.judge, self.meas
        base = self.current.without(EFFECT_NAME) if self.current.effect(EFFECT_NAME) else self.current
        effect = terms_effect([*self.terms, *terms], EFFECT_NAME)
        fit = fit_effects(
            self.fit_meas,
            base,
            [effect],
            replayer=self.fit_rep,
            max_nfev=self.settings.max_nfev,
            refit_existing=False,
            x0=self.x0,
        )
        rep = self.full.run(fit.model, x0=self.x0)
        r1 = self._residual(rep.outputs)
        self.replays += fit.n_eval + 1
        cur_hold = mean_nrmse(segment_nrmse(meas, self.outputs, self.hold)).value
        new_hold = mean_nrmse(segment_nrmse(meas, rep.outputs, self.hold)).value
        improvement = 100.0 * (1.0 - new_hold / cur_hold) if cur_hold > 0 else 0.0
        bic = bic_gain(self.r_cur, r1, len(terms), len(meas.output_channels))
        ok = improvement >= s.min_improvement_percent and bic > s.min_bic_gain
        fitted = list(effect_terms(fit.model.effect(EFFECT_NAME)))
        if ok:
            self.current, self.terms, self.outputs, self.r_cur = fit.model, fitted, rep.outputs, r1
        return {
            "row": row,
            "terms": [t.as_dict() for t in fitted[len(fitted) - len(terms) :]],
            "force_gain": gain,
            "improvement_percent": improvement,
            "bic_gain": bic,
            "accepted": ok,
        }


def _candidates(
    meas: Measurement, base: LabModel, outputs: dict[str, np.ndarray], s: DiscoverSettings, n_fit: int
) -> tuple[list[tuple[float, str, list[Term]]], int, dict[str, object]]:
    """Each row's sparse fit of the residual force (strongest first), the columns considered, the forces."""
    R, signals = residual_forces(meas, base, outputs, s)
    names, cols = library(signals, meas.slider_mode)
    edge = s.savgol_window // 2  # the smoother's ends are extrapolated: leave them out of the regression
    fit_rows, hold_rows = slice(edge, n_fit), slice(n_fit, meas.n - edge)
    keep = prune(cols, fit_rows)
    kept = cols[:, keep]
    Z = normalise(kept[fit_rows])
    rows = [r for r in ROWS if r != "p_s" or meas.slider_mode == "force"]
    found = []
    for r in rows:
        y = R[:, ROWS.index(r)]
        sel = forward_select(kept, y, fit_rows, hold_rows, s.max_terms_per_row, s.min_force_gain, normalised=Z)
        if sel.columns:
            terms = [Term(r, names[keep[j]], c) for j, c in zip(sel.columns, sel.coefficients, strict=True)]
            found.append((sel.holdout_gain, r, terms))
    found.sort(key=lambda f: -f[0])
    return found, len(keep) * len(rows), {"t": meas.t, "R": R, "signals": signals}


def discover(
    meas: Measurement,
    base: LabModel | None = None,
    settings: DiscoverSettings | None = None,
    progress: Callable[[str], None] | None = None,
) -> Discovery:
    """Terms outside the catalog that `base` lacks, as readable generalised forces, or a refusal (module doc)."""
    s = settings or DiscoverSettings()
    judge = s.judge
    if not isinstance(meas, Measurement):
        raise FieldError("meas", f"meas = {type(meas).__name__}: must be a Measurement (load_measurement)")
    if meas.n < MIN_SAMPLES_PER_WINDOW * s.savgol_window:
        raise FieldError(
            "meas",
            f"meas {meas.name!r}: {meas.n} samples; discover needs at least {MIN_SAMPLES_PER_WINDOW * s.savgol_window} "
            f"({MIN_SAMPLES_PER_WINDOW} smoothing windows of {s.savgol_window})",
        )
    base = base or LabModel.for_measurement(meas)
    say = progress or (lambda _m: None)
    full = Replayer(meas)
    rep0 = full.run(base)
    x0 = rep0.x0
    replays = 1
    before = rep0.nrmse(meas)
    left = unexplained_error(meas, rep0.outputs, judge)
    if left is None:
        msg = (
            "nothing to discover: the model explains the data to within the noise (every channel's residual "
            f"is white or within {judge.noise_ratio:g}x of the sensor-noise level); no term proposed"
        )
        err = {c: meas.columns[c] - rep0.outputs[c] for c in meas.output_channels}
        series = {"t": meas.t, "error_before": err, "error_after": err}
        return Discovery((), before, before, True, msg, base, replays=replays, series=series)
    say("residual generalised force from the smoothed measured states")
    judge_ = _Judge(meas, s, x0, base, rep0.outputs, full, replays)
    found, considered, forces = _candidates(meas, base, rep0.outputs, s, judge_.n_fit)
    say(f"{considered} library columns over the rows; rows with a candidate: {[f[1] for f in found] or 'none'}")
    tried = []
    for gain, row, terms in found[: s.max_candidates]:
        say(f"output-error fit of {', '.join(str(t) for t in terms)}")
        tried.append(judge_.trial(row, gain, terms))
        if tried[-1]["accepted"]:
            left = unexplained_error(meas, judge_.outputs, judge)
            if left is None:
                break  # at the noise level: nothing left to discover
    cur_terms, current = judge_.terms, judge_.current
    forces["contribution"] = term_forces(cur_terms, forces["signals"]) if cur_terms else np.zeros_like(forces["R"])
    forces["error_before"] = {c: meas.columns[c] - rep0.outputs[c] for c in meas.output_channels}
    forces["error_after"] = {c: meas.columns[c] - judge_.outputs[c] for c in meas.output_channels}
    after = mean_nrmse({c: nrmse(meas.columns[c], judge_.outputs[c]) for c in meas.output_channels}).value
    if cur_terms:
        text = "; ".join(f"{t.row}: {t.coefficient:.4g}*{t.expression} [{t.as_dict()['units']}]" for t in cur_terms)
        if left is None:
            msg = f"discovered {text}; the error is then at the noise level (mean NRMSE {before:.4f} -> {after:.4f})"
        else:
            msg = (
                f"discovered {text} (mean NRMSE {before:.4f} -> {after:.4f}), but error remains on "
                f"{left['channel']} at {left['frequency_hz']:.2f} Hz that these terms do not explain"
            )
    else:
        msg = (
            f"no term proposed: the remaining error is not a function of the state and inputs that the library "
            f"can express (an external disturbance, a measurement artefact or a resonance the model lacks); "
            f"it sits on {left['channel']} at {left['frequency_hz']:.2f} Hz ({left['source']})"
        )
    return Discovery(
        tuple(cur_terms),
        before,
        after,
        left is None,
        msg,
        current,
        left,
        tuple(tried),
        considered,
        judge_.replays,
        forces,
    )
