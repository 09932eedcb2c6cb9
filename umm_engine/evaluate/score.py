"""Run one scorecard case and reduce it to its figures, then judge them against the written thresholds.

Step scenarios (the paper's, Sec. 4.1 and 4.3) run with step references through `run_closed_loop`; job scenarios
run as the live service would through the lead's offline job runner (`live.offline.run_job`). Every figure comes
from `sim.metrics.compute_metrics` (one implementation per metric) or, for what only a live job judges (arrival
after the reference ends, residual p_mz in the dwell), from the supervisor's per-move reports. An unstable gain
set is a row with status "unstable", a run that leaves the rail one with status "diverged": never a crash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from umm_engine.control.design import ScheduledController, make_controller
from umm_engine.control.law import UnstableGainError
from umm_engine.control.schedule import GainSchedule, build_schedule
from umm_engine.evaluate.cases import Case, ScenarioSpec
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1
from umm_engine.sim import scenarios as _scenarios
from umm_engine.sim.metrics import compute_metrics
from umm_engine.sim.run import Run
from umm_engine.sim.settings import SimSettings, SimulationDiverged, SliderDrive

#: Case outcomes: ran ("ok"), a job that did not finish ("failed"), refused ("unstable"), left the rail
#: ("diverged"), anything else ("error", a bug to look at).
STATUSES = ("ok", "failed", "unstable", "diverged", "error")
STEP_SETTLING_BAND = 0.02  #: the step scenarios' settling band, share of the move (compute_metrics' band)
JOB_SEED = 0  #: the noise seed of every run (the same noise for every controller)
JOB_MAX_DURATION_S = 120.0  #: a job still running after this long is cut off (and fails)


@dataclass(frozen=True)
class Figure:
    """A scorecard column: its name (the engine's quantity name, then its unit), unit and meaning."""

    name: str
    unit: str
    description: str


FIGURES: tuple[Figure, ...] = (
    Figure("p_s_settling_s", "s", "slider settling time (2 % band, held 0.1 s) of the largest move, from its start"),
    Figure("p_s_overshoot_mm", "mm", "slider overshoot past the target of the largest move (job: of any move)"),
    Figure(
        "p_s_settled_after_ref_s",
        "s",
        "job: from the reference's arrival until 0.5 mm has been held for 0.3 s (arrival_time_s - trajectory_s)",
    ),
    Figure("p_mz_peak_mm", "mm", "largest |p_mz - its rest value| of a move (pulses included)"),
    Figure("p_mz_rms_mm", "mm", "largest RMS of p_mz - its rest value over a move"),
    Figure("p_mz_residual_mm", "mm", "job: largest |p_mz - p_mz_r| during the dwells"),
    Figure("p_e_error_mm", "mm", "end-effector error |p_e - p_e*| (eq 3c) at the end of a move (largest over moves)"),
    Figure("tau_p1_rms_Nm", "N m", "RMS of tau_p1 over the run"),
    Figure("tau_p1_peak_Nm", "N m", "peak |tau_p1|"),
    Figure("tau_p2_rms_Nm", "N m", "RMS of tau_p2 over the run"),
    Figure("tau_p2_peak_Nm", "N m", "peak |tau_p2|"),
    Figure("f_s_rms_N", "N", "RMS of the slider force f_s over the run"),
    Figure("f_s_peak_N", "N", "peak |f_s|"),
    Figure("saturation_pct", "%", "share of the run with an input command beyond its bound"),
    Figure("rho_max", "-", "worst augmented closed-loop spectral radius over the travel (eqs 28-30)"),
    Figure(
        "qp_fallback_pct",
        "%",
        "mpc-c jobs: share of ticks whose QP failed (offline run_job never counts a solve late)",
    ),
)
FIGURE_NAMES = tuple(f.name for f in FIGURES)


@dataclass(frozen=True)
class Threshold:
    """A pass condition: figure `op` limit on the scenario kinds listed (a missing value fails)."""

    figure: str
    op: str  #: "<" or "<="
    limit: float
    kinds: tuple[str, ...]
    why: str

    def passes(self, value: float | None) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return value < self.limit if self.op == "<" else value <= self.limit

    def margin(self, value: float | None) -> float:
        """(limit - value) / |limit|, clipped to [-1, 1]: > 0 passes with room, < 0 fails; -1 when missing."""
        if value is None or not math.isfinite(value):
            return -1.0
        return float(np.clip((self.limit - value) / abs(self.limit), -1.0, 1.0))


#: The thresholds the report is judged by (written into it). Jobs: issue 13 item 3, moves fit for a shelf. Steps:
#: our bounds for the paper's 0.15 m step. p_e_error_mm is reported, not judged: at rest it is mostly the platform's
#: static tilt under the slider's moment (the equilibrium policy's, about 5 mm at p_s = -0.15 m), not the loop's.
THRESHOLDS: tuple[Threshold, ...] = (
    Threshold("rho_max", "<", 1.0, ("step", "job"), "stable at every point of the travel (eqs 28-30)"),
    Threshold("p_s_settling_s", "<=", 2.5, ("step",), "the 0.15 m step settles (2 %) within 2.5 s"),
    Threshold("p_s_overshoot_mm", "<=", 10.0, ("step",), "overshoot of the 0.15 m step at most 10 mm"),
    Threshold("p_mz_peak_mm", "<=", 5.0, ("step",), "platform heave at most 5 mm, pulses included"),
    Threshold("p_s_overshoot_mm", "<=", 0.5, ("job",), "issue 13 item 3: overshoot <= 0.5 mm"),
    Threshold("p_s_settled_after_ref_s", "<=", 0.5, ("job",), "issue 13 item 3: settled <= 0.5 s after the ref"),
    Threshold("p_mz_residual_mm", "<=", 0.5, ("job",), "issue 13 item 3: residual p_mz <= 0.5 mm in the dwell"),
    Threshold("saturation_pct", "<=", 10.0, ("step", "job"), "inputs beyond their bounds at most 10 % of the run"),
)


def thresholds_for(kind: str) -> tuple[Threshold, ...]:
    return tuple(t for t in THRESHOLDS if kind in t.kinds)


@dataclass(frozen=True)
class CaseResult:
    """A case's outcome: status, figures (None where undefined) and the threshold checks."""

    key: str
    controller: str  #: the row name (`open-loop+zv`)
    preset: str
    scenario: str
    kind: str
    variant: str
    status: str
    message: str | None
    figures: dict[str, float | None]
    checks: dict[str, dict[str, object]] = field(default_factory=dict)
    elapsed_s: float = 0.0

    @property
    def passed(self) -> bool:
        return self.status == "ok" and all(c["pass"] for c in self.checks.values())


def judge(kind: str, figures: dict[str, float | None]) -> dict[str, dict[str, object]]:
    """Each threshold of the scenario kind on the figures: {figure: {op, limit, value, pass, margin}}."""
    out: dict[str, dict[str, object]] = {}
    for th in thresholds_for(kind):
        v = figures.get(th.figure)
        out[th.figure] = {"op": th.op, "limit": th.limit, "value": v, "pass": th.passes(v), "margin": th.margin(v)}
    return out


def nominal_model() -> Model:
    """The model every controller is designed on (Table 1)."""
    return Model(table1())


def schedule_for(case: Case, nominal: Model | None = None) -> GainSchedule:
    """The row's gain schedule over the travel on the nominal model (what a live job runs; its rho gives rho_max)."""
    return build_schedule(case.row.controller, nominal or nominal_model(), case.row.preset)


def _fin(v: object, scale: float = 1.0) -> float | None:
    if v is None:
        return None
    v = float(v) * scale
    return v if math.isfinite(v) else None


def _max(values: list[float | None]) -> float | None:
    """The largest value; None if any is None (undefined, e.g. not settled) or there are none."""
    if not values or any(v is None for v in values):
        return None
    return max(values)


def _common_figures(m_all: dict, rho_max: float) -> dict[str, float | None]:
    eff = m_all["effort"]
    out = {}
    for name, unit in (("tau_p1", "Nm"), ("tau_p2", "Nm"), ("f_s", "N")):
        out[f"{name}_rms_{unit}"] = _fin(eff[name]["rms"])
        out[f"{name}_peak_{unit}"] = _fin(eff[name]["peak"])
    out["saturation_pct"] = _fin(m_all["saturation_share"]["any"], 100.0)
    out["rho_max"] = _fin(rho_max)
    return out


def step_figures(run: Run, pulses_start: float | None, rho_max: float) -> dict[str, float | None]:
    """Figures of a step-scenario run: the move response up to the first pulse, vibration and effort over all."""
    m_all = compute_metrics(run, band=STEP_SETTLING_BAND)
    until = None if pulses_start is None else pulses_start - 0.5 * float(run.meta.get("Ts", 0.01))
    m_move = compute_metrics(run, band=STEP_SETTLING_BAND, until=until)
    mv = max(m_move["moves"], key=lambda m: abs(m["size"]))
    size = abs(mv["size"])
    fig: dict[str, float | None] = {n: None for n in FIGURE_NAMES}
    fig["p_s_settling_s"] = _fin(mv["slider"]["settling_time"])
    fig["p_s_overshoot_mm"] = None if mv["slider"]["overshoot"] is None else mv["slider"]["overshoot"] * size * 1e3
    fig["p_mz_peak_mm"] = max(m["vibration"]["p_mz"]["peak"] for m in m_all["moves"]) * 1e3
    fig["p_mz_rms_mm"] = max(m["vibration"]["p_mz"]["rms"] for m in m_all["moves"]) * 1e3
    fig["p_e_error_mm"] = _fin(mv["end_effector"]["final_error"], 1e3)
    fig.update(_common_figures(m_all, rho_max))
    return fig


def job_figures(run: Run, rho_max: float) -> dict[str, float | None]:
    """Figures of a live job's run: compute_metrics on the run, the item-3 figures from its move reports."""
    reports = list(run.meta.get("reports") or [])
    m_all = compute_metrics(run, band=STEP_SETTLING_BAND)
    moving = [m for m in m_all["moves"] if m["size"] != 0.0]
    fig: dict[str, float | None] = {n: None for n in FIGURE_NAMES}
    if moving:
        mv = max(moving, key=lambda m: abs(m["size"]))
        fig["p_s_settling_s"] = _fin(mv["slider"]["settling_time"])
        fig["p_mz_peak_mm"] = max(m["vibration"]["p_mz"]["peak"] for m in moving) * 1e3
        fig["p_mz_rms_mm"] = max(m["vibration"]["p_mz"]["rms"] for m in moving) * 1e3
        fig["p_e_error_mm"] = max(m["end_effector"]["final_error"] for m in moving) * 1e3
    if reports:
        fig["p_s_overshoot_mm"] = max(max(float(r["overshoot_mm"]), 0.0) for r in reports)
        after = []
        for r in reports:
            a, tr = r.get("arrival_time_s"), r.get("trajectory_s")
            # the supervisor's arrival: 0.5 mm held for 0.3 s (the hold included), as the README and tests count it
            after.append(None if a is None or tr is None else max(0.0, float(a) - float(tr)))
        fig["p_s_settled_after_ref_s"] = _max(after)
        fig["p_mz_residual_mm"] = max(float(r["residual_p_mz_mm"]) for r in reports)
    qp = run.meta.get("qp")
    if isinstance(qp, dict) and qp.get("solves"):
        fig["qp_fallback_pct"] = 100.0 * float(qp["fallbacks"]) / float(qp["solves"])
    fig.update(_common_figures(m_all, rho_max))
    return fig


def _result(case: Case, status: str, message: str | None, figures: dict[str, float | None]) -> CaseResult:
    return CaseResult(
        key=case.key,
        controller=case.row.name,
        preset=case.row.preset,
        scenario=case.scenario.name,
        kind=case.scenario.kind,
        variant=case.variant.name,
        status=status,
        message=message,
        figures=figures,
        checks=judge(case.scenario.kind, figures),
    )


def error_result(case: Case, message: str) -> CaseResult:
    """The result of a case that raised something unexpected (status "error": a bug to look at, not a verdict)."""
    return _result(case, "error", message, {n: None for n in FIGURE_NAMES})


def shaper_for(case: Case, nominal: Model, p_s: float) -> object | None:
    """The row's shaper (None for an unshaped row) on the nominal model's dominant out-of-plane mode for the
    scenario's slider drive: for a step scenario at its target p_s (m); for a job one per move target (a
    `ShaperSchedule` over the travel, as the supervisor takes it)."""
    if case.row.shaper is None:
        return None
    from umm_engine.control.shaping import shaper_schedule

    schedule = shaper_schedule(nominal, case.row.shaper, slider=case.scenario.slider)  # as `umm simulate --shaper`
    return schedule if case.scenario.kind == "job" else schedule.at(p_s)


def base_settings(spec: ScenarioSpec, duration: float) -> SimSettings:
    """The scenario's own run settings (its slider drive and noise, seed JOB_SEED) before any variant."""
    return SimSettings(
        duration=duration, slider=SliderDrive(mode=spec.slider), noise_scale=spec.noise_scale, seed=JOB_SEED
    )


def run_step_case(
    case: Case,
    schedule: GainSchedule,
    *,
    plant: Model | None = None,
    settings: SimSettings | None = None,
    controller: ScheduledController | None = None,
) -> tuple[CaseResult, Run | None]:
    """A paper scenario with step references under the case's variant, through run_closed_loop; the controller is
    designed at the scenario's targets with the schedule's preset (refused by eqs 28-30: status "unstable").
    A sweep passes its own true `plant` and `settings`, and a `controller` designed on the scenario's nominal model
    with the schedule's preset (reused across runs: run_closed_loop resets it)."""
    scn = _scenarios.build(case.scenario.name)
    plant = case.variant.plant_model(scn.plant, scn.couplings) if plant is None else plant
    nominal = scn.nominal_model()
    if settings is None:
        settings = case.variant.settings(base_settings(case.scenario, scn.duration))
    rho = float(schedule.rho.max())
    empty = {n: None for n in FIGURE_NAMES} | {"rho_max": rho}
    from umm_engine.sim.simulate import run_closed_loop

    shaper = shaper_for(case, nominal, scn.moves[-1][1])
    try:
        ctrl = controller
        if ctrl is None:
            ctrl = make_controller(case.row.controller, nominal, scn.moves[0][1], preset=schedule.preset)
        run = run_closed_loop(plant, nominal, ctrl, scn.moves, scn.pulses, settings, shaper=shaper)
    except UnstableGainError as exc:
        return _result(case, "unstable", str(exc), empty), None
    except SimulationDiverged as exc:
        return _result(case, "diverged", str(exc), empty), None
    first_pulse = min((p.t_start for p in scn.pulses), default=None)
    return _result(case, "ok", None, step_figures(run, first_pulse, rho)), run


def run_job_case(
    case: Case, schedule: GainSchedule, *, plant: Model | None = None, settings: SimSettings | None = None
) -> tuple[CaseResult, Run | None]:
    """A pick-and-place job under the case's variant, exactly as `umm serve` runs it (live.offline.run_job); a sweep
    passes its own true `plant` and `settings`."""
    from umm_engine.live.jobs import Move
    from umm_engine.live.offline import run_job

    spec = case.scenario
    nominal = nominal_model()
    plant = case.variant.plant_model(nominal.params) if plant is None else plant
    if settings is None:
        settings = case.variant.settings(base_settings(spec, JOB_MAX_DURATION_S))
    rho = float(schedule.rho.max())
    empty = {n: None for n in FIGURE_NAMES} | {"rho_max": rho}
    if not schedule.stable:
        bad = schedule.unstable_points()[0]
        return _result(
            case,
            "unstable",
            f"spectral radius {bad['spectral_radius']:.6f} >= 1 at p_s_ref = {bad['p_s_ref']:+.3f} m (eqs 28-30)",
            empty,
        ), None
    shaper = shaper_for(case, nominal, spec.p0)
    moves = tuple(Move(m.p_s_target, m.dwell_s, m.max_speed) for m in spec.moves)
    try:  # the supervisor's defaults offline: a QP solve is never late (a reproducible grid), failures still count
        run = run_job(
            plant,
            nominal,
            schedule,
            moves,
            settings,
            p0=spec.p0,
            shaper=shaper,
            max_duration_s=JOB_MAX_DURATION_S,
        )
    except SimulationDiverged as exc:
        return _result(case, "diverged", str(exc), empty), None
    status = "ok" if run.meta.get("job_status") == "done" else "failed"
    reasons = [r.get("reason") for r in run.meta.get("reports") or [] if r.get("reason")]
    return _result(case, status, reasons[0] if reasons else None, job_figures(run, rho)), run


def run_case(case: Case, schedule: GainSchedule | None = None) -> tuple[CaseResult, Run | None]:
    """Run one case (its schedule built on the nominal model unless given) -> (result, run or None)."""
    schedule = schedule_for(case) if schedule is None else schedule
    if case.scenario.kind == "step":
        return run_step_case(case, schedule)
    return run_job_case(case, schedule)
