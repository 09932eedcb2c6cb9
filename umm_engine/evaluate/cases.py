"""The scorecard's grid: controller rows x scenarios x robustness variants, as frozen data with stable keys.

A controller row is a controller name with a preset, optionally shaped (`open-loop+zv`: a ZV shaper on the
open loop's move reference). Rows whose parts are not in the engine yet (mpc-c, the shapers) are in the
registry already and appear once the engine has them (`available_rows`). Scenarios are the paper's step
scenarios (run through `run_closed_loop`) and pick-and-place jobs (run through the live supervisor offline).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

from umm_engine.control.presets import CONTROLLER_NAMES
from umm_engine.evaluate.variants import VARIANTS, Variant, variant
from umm_engine.sim import scenarios as _scenarios

#: Scenario kinds: "step" = the paper's step references (Sec. 4.1, 4.3); "job" = a live pick-and-place job.
KINDS = ("step", "job")
SHAPER_KINDS = ("zv", "zvd")


@dataclass(frozen=True)
class ControllerRow:
    """One controller row: controller name, gain preset and an optional shaper of the move reference."""

    controller: str  #: a name of control.presets (or "mpc-c")
    preset: str  #: paper-sim, paper-exp, ours
    shaper: str | None = None  #: "zv", "zvd" or None
    kinds: tuple[str, ...] = KINDS  #: scenario kinds the row runs on

    @property
    def name(self) -> str:
        """The row's controller name as c13.md writes it: `mpc-pi`, `open-loop+zvd`."""
        return self.controller if self.shaper is None else f"{self.controller}+{self.shaper}"

    @property
    def key(self) -> str:
        return f"{self.name}/{self.preset}"


#: Every row the scorecard knows; one line each. mpc-c solves its QP each sample on the steps (run_closed_loop) and
#: in the supervisor on jobs. A shaped row shapes the steps (run_closed_loop) or the job's moves (the supervisor)
#: with a shaper designed on the nominal model's dominant mode.
REGISTRY: tuple[ControllerRow, ...] = (
    ControllerRow("open-loop", "paper-sim"),
    ControllerRow("open-loop", "paper-exp"),
    ControllerRow("open-loop", "ours"),
    ControllerRow("mpc-i", "paper-sim"),
    ControllerRow("mpc-i", "paper-exp"),
    ControllerRow("mpc-i", "ours"),
    ControllerRow("mpc-pi", "paper-sim"),
    ControllerRow("mpc-pi", "paper-exp"),
    ControllerRow("mpc-pi", "ours"),
    ControllerRow("lqr-i", "ours"),
    ControllerRow("mpc-c", "ours"),
    ControllerRow("mpc-c", "paper-sim"),
    ControllerRow("open-loop", "ours", "zv"),
    ControllerRow("open-loop", "ours", "zvd"),
    ControllerRow("mpc-pi", "ours", "zvd"),
)


def _has_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def row_available(row: ControllerRow) -> bool:
    """The engine has what the row needs: its controller and preset, the shapers, the offline job runner."""
    from umm_engine.control.presets import available

    if row.controller not in CONTROLLER_NAMES or row.preset not in available().get(row.controller, []):
        return False
    if row.shaper is not None and not _has_module("umm_engine.control.shaping"):
        return False
    return "step" in row.kinds or jobs_available()


def jobs_available() -> bool:
    """Job scenarios need the lead's offline job runner (umm_engine.live.offline.run_job)."""
    return _has_module("umm_engine.live.offline")


def available_rows() -> tuple[ControllerRow, ...]:
    return tuple(r for r in REGISTRY if row_available(r))


@dataclass(frozen=True)
class JobMove:
    """A move of a job scenario: slider target m, dwell s, reference speed m/s (a `live.jobs.Move`)."""

    p_s_target: float
    dwell_s: float
    max_speed: float


@dataclass(frozen=True)
class ScenarioSpec:
    """A scenario of the grid: a paper scenario by name (kind "step") or a pick-and-place job (kind "job")."""

    name: str
    kind: str
    description: str
    p0: float = 0.0  #: job: the slider's start, m
    moves: tuple[JobMove, ...] = ()  #: job: its moves
    slider: str = "force"  #: the slider drive: "force" (the paper's simulations) or "stepper" (the rig)
    noise_scale: float = 0.0  #: the scenario's own sensor noise (SimSettings.noise_scale)


def _pick(size: float) -> ScenarioSpec:
    """A job centred on the travel: -size/2 -> +size/2 -> -size/2 at 0.3 m/s, 1 s dwell, stepper, noise."""
    h = size / 2
    return ScenarioSpec(
        f"pick-{size:.2f}",
        "job",
        f"pick-and-place {size:.2f} m and back at 0.3 m/s, 1 s dwell, stepper slider, sensor noise 1",
        p0=-h,
        moves=(JobMove(h, 1.0, 0.3), JobMove(-h, 1.0, 0.3)),
        slider="stepper",
        noise_scale=1.0,
    )


def scenario_specs() -> tuple[ScenarioSpec, ...]:
    """The paper's six step scenarios of Sec. 4.1 and 4.3 (their own pick-place is a step sequence: left out)
    and the pick-and-place jobs of issue 13 item 3 (0.15 m and 0.35 m)."""
    steps = tuple(
        ScenarioSpec(n, "step", _scenarios.build(n).description) for n in _scenarios.names() if n != "pick-place"
    )
    return (*steps, _pick(0.15), _pick(0.35))


@dataclass(frozen=True)
class Case:
    """One cell of the grid: a controller row on a scenario under a variant."""

    row: ControllerRow
    scenario: ScenarioSpec
    variant: Variant

    @property
    def key(self) -> str:
        """Stable and file-name safe: `mpc-pi+zvd_ours__pick-0.15__stiffness+20`."""
        return f"{self.row.name}_{self.row.preset}__{self.scenario.name}__{self.variant.name}"


def applies(row: ControllerRow, scenario: ScenarioSpec, var: Variant) -> bool:
    """Whether the combination is a meaningful case (the row runs on this kind; the variant changes the run)."""
    return scenario.kind in row.kinds and var.applies_to(scenario.slider, scenario.noise_scale)


def build_grid(
    rows: tuple[ControllerRow, ...] | None = None,
    scenario_names: tuple[str, ...] | None = None,
    variant_names: tuple[str, ...] | None = None,
) -> tuple[Case, ...]:
    """The cases of rows x scenarios x variants that apply, in that order (defaults: everything available)."""
    rows = available_rows() if rows is None else tuple(dict.fromkeys(rows))
    specs = {s.name: s for s in scenario_specs()}
    names = tuple(specs) if scenario_names is None else scenario_names
    for n in names:
        if n not in specs:
            raise ValueError(f"scenario = {n!r}: allowed {list(specs)}")
    if not jobs_available():
        names = tuple(n for n in names if specs[n].kind != "job")
    names = tuple(dict.fromkeys(names))  # each once, in the order given
    chosen = tuple(variant(v) for v in dict.fromkeys(tuple(VARIANTS) if variant_names is None else variant_names))
    return tuple(Case(r, specs[n], v) for r in rows for n in names for v in chosen if applies(r, specs[n], v))


def select_rows(names: tuple[str, ...]) -> tuple[ControllerRow, ...]:
    """Rows by name: `mpc-i` (every preset of it), `mpc-i/paper-sim` (one), `open-loop+zv`; ValueError naming
    an unknown one and what is allowed."""
    rows = available_rows()
    out: list[ControllerRow] = []
    allowed = sorted({r.name for r in rows} | {r.key for r in rows})
    for n in names:
        hit = [r for r in rows if n in (r.name, r.key)]
        if not hit:
            raise ValueError(f"controller = {n!r}: allowed {allowed}")
        out.extend(r for r in hit if r not in out)
    return tuple(out)
