"""The result types of `umm_engine.lab.diagnose`: its settings, one candidate's evidence, the diagnosis."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

from umm_engine.lab.catalog import CATALOG
from umm_engine.lab.compare import CompareReport


@dataclass(frozen=True)
class DiagnoseSettings:
    """How candidates are screened, fitted and judged."""

    holdout_fraction: float = 0.3  #: last share of the record kept for judging, -
    min_improvement_percent: float = 5.0  #: held-out mean-NRMSE improvement needed, %
    min_bic_gain: float = 10.0  #: information-criterion gain needed on the fit segment, -
    max_nfev: int = 15  #: output-error evaluations (replays) per fully fitted candidate
    #: A non-white residual counts as unexplained only when its RMS exceeds the noise level this many times.
    noise_ratio: float = 1.5
    max_refine: int = 4  #: at most this many screened candidates are fitted fully by output error
    #: When none of those explains the data, fit the other candidates too (from their typical values).
    exhaustive: bool = True

    def __post_init__(self) -> None:
        checks = {
            "holdout_fraction": (self.holdout_fraction, 0.05, 0.6),
            "min_improvement_percent": (self.min_improvement_percent, 0.0, 100.0),
            "min_bic_gain": (self.min_bic_gain, 0.0, 1e6),
            "max_nfev": (self.max_nfev, 1, 200),
            "noise_ratio": (self.noise_ratio, 1.0, 100.0),
            "max_refine": (self.max_refine, 1, len(CATALOG)),
        }
        for name, (value, lo, hi) in checks.items():
            if not lo <= value <= hi:
                raise ValueError(f"{name} = {value!r}: allowed [{lo}, {hi}]")


@dataclass(frozen=True)
class Candidate:
    """One candidate effect and the evidence for it (fitted fully, or only screened: `fitted`)."""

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
    explained_percent: float = float("nan")  #: share of the held-out squared error removed (verdicts), %
    fitted: bool = True  #: False: figures predicted by the linearised screening only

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
            "explained_percent": self.explained_percent,
            "fitted": self.fitted,
        }


@dataclass(frozen=True)
class Diagnosis:
    """The verdict and the evidence; `baseline_report` (compare of the baseline) is computed when first asked."""

    baseline_nrmse: float
    baseline_fit_percent: dict[str, float]
    report_fn: Callable[[], CompareReport] = field(repr=False, compare=False)
    candidates: tuple[Candidate, ...]  #: fitted ones first, best first
    missing_effect: str | None
    unexplained: dict[str, float | str] | None
    message: str
    partial: dict[str, object] | None = None  #: {effect, explained_percent, improvement_percent, params}
    cost: dict[str, int] | None = None  #: replays and sensitivity passes of the whole record used

    @cached_property
    def baseline_report(self) -> CompareReport:
        """`measurement_report` of the baseline model's replay."""
        return self.report_fn()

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
                "partial": self.partial,
                "unexplained": self.unexplained,
                "message": self.message,
            },
            "cost": self.cost,
        }
