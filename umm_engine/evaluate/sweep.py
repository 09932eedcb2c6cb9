"""Sweeps: controllers x scenarios x sampled plant parameters, each run the scorecard's compiled closed loop.

A `SweepSpec` (from a TOML/JSON dict) names controller rows, scenarios (the scorecard's: the paper's steps, the
pick-and-place jobs), parameter distributions (cable stiffness scale, load mass, in-plane position, input delay,
sensor noise and its seed, one catalog effect with its parameter ranges), a sample count and a seed.
`sample_cases` draws `samples` parameter sets and gives every row on every scenario the same sets (paired runs:
controllers compare on equal plants). `run_chunk` runs cases through `evaluate.score` (the same plant building
blocks, runs and figures as the scorecard) and returns one row per case; a failing case is a row, never an
exception. Pure computation: the caller owns processes, the design cache and the files.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from umm_engine.control.design import ScheduledController, make_controller
from umm_engine.control.law import UnstableGainError
from umm_engine.control.presets import CONTROLLER_NAMES, available
from umm_engine.control.schedule import GainSchedule
from umm_engine.errors import FieldError
from umm_engine.evaluate.cases import SHAPER_KINDS, Case, ControllerRow, ScenarioSpec, scenario_specs
from umm_engine.evaluate.distributions import Bounds, Distribution, parse_distribution, stream
from umm_engine.evaluate.score import (
    FIGURE_NAMES,
    JOB_MAX_DURATION_S,
    base_settings,
    run_job_case,
    run_step_case,
    schedule_for,
)
from umm_engine.evaluate.variants import Variant, stiffness_effect
from umm_engine.model.dynamics import Model
from umm_engine.model.effects.active import ActiveEffect
from umm_engine.model.effects.builtin import CATALOG
from umm_engine.model.params import table1
from umm_engine.sim import scenarios as _scenarios
from umm_engine.sim.settings import SimSettings

STATUSES = ("stable", "diverged", "failed")
#: The scorecard's outcome -> the sweep's status (refused gain sets and unfinished jobs fail; so does a bug).
STATUS_OF = {"ok": "stable", "diverged": "diverged", "unstable": "failed", "failed": "failed", "error": "failed"}
MAX_SAMPLES = 100_000
MAX_CASES = 1_000_000
TOP_KEYS = ("samples", "seed", "controllers", "scenarios", "params", "effect")
_T1 = table1()
_FRAME_GAP = 1e-3  #: m: how close to the frame a sampled position may come


def _position_bound(frame: float, body: float) -> float:
    return 0.5 * (frame - body) - _FRAME_GAP


#: The sampled quantities (their names are the engine's), the range each allows and what it changes.
QUANTITIES: Mapping[str, tuple[Bounds, str]] = {
    "stiffness_scale": (
        Bounds(CATALOG["stiffness_scale"].params[0].lower, CATALOG["stiffness_scale"].params[0].upper),
        "one scale on the cable stiffnesses K_z, K_a, K_b (catalog stiffness_scale; default 1)",
    ),
    "load_mass": (
        Bounds(0.0, _T1.load_mass + CATALOG["payload_mass_error"].params[0].upper, "kg"),
        "the true load on the slider, Params.load_mass (default: the scenario's; the controller keeps Table 1's)",
    ),
    "p_mx": (
        Bounds(-_position_bound(_T1.l_fl, _T1.l_bl), _position_bound(_T1.l_fl, _T1.l_bl), "m"),
        "in-plane platform position X: K from the cable geometry plus its couplings (Sec. 4.3; default the scenario's)",
    ),
    "p_my": (
        Bounds(-_position_bound(_T1.l_fh, _T1.l_bh), _position_bound(_T1.l_fh, _T1.l_bh), "m"),
        "in-plane platform position Y (as p_mx)",
    ),
    "input_delay": (
        Bounds(CATALOG["input_delay"].params[0].lower, CATALOG["input_delay"].params[0].upper, "s"),
        "the inputs act this late (catalog input_delay; > 0 runs the simulator's per-sample path)",
    ),
    "noise_scale": (Bounds(0.0, 10.0), "sensor noise, times DEFAULT_NOISE_STD (default: the scenario's)"),
    "noise_seed": (Bounds(0, 2**32 - 1, integer=True), "the sensor noise seed (default 0, the scorecard's)"),
}
#: Quantities with their own key that a catalog effect must not duplicate.
_OWN_EFFECT = {"stiffness_scale": "stiffness_scale", "input_delay": "input_delay", "payload_mass_error": "load_mass"}


def _int(field: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise FieldError(field, f"{field} = {value!r}: allowed an integer in [{lo}, {hi}]")
    return value


def parse_row(field: str, raw: object) -> ControllerRow:
    """A controller row from `"mpc-pi"`, `"open-loop+zv/ours"` or `{controller, preset, shaper}` (preset: ours)."""
    if isinstance(raw, str):
        name, _, preset = raw.partition("/")
        controller, _, shaper = name.partition("+")
        raw = {"controller": controller, "preset": preset or "ours", "shaper": shaper or None}
    if not isinstance(raw, Mapping):
        raise FieldError(field, f"{field} = {raw!r}: allowed 'name[+shaper][/preset]' or a table {{controller, ...}}")
    unknown = sorted(set(raw) - {"controller", "preset", "shaper"})
    if unknown:
        raise FieldError(f"{field}.{unknown[0]}", f"{field}.{unknown[0]}: allowed keys controller, preset, shaper")
    controller, preset, shaper = raw.get("controller"), raw.get("preset", "ours"), raw.get("shaper")
    if controller not in CONTROLLER_NAMES:
        raise FieldError(
            f"{field}.controller", f"{field}.controller = {controller!r}: allowed {list(CONTROLLER_NAMES)}"
        )
    presets = available()[controller]
    if preset not in presets:
        raise FieldError(f"{field}.preset", f"{field}.preset = {preset!r}: {controller} allows {presets}")
    if shaper is not None and shaper not in SHAPER_KINDS:
        raise FieldError(f"{field}.shaper", f"{field}.shaper = {shaper!r}: allowed {list(SHAPER_KINDS)} or none")
    return ControllerRow(controller, preset, shaper)


@dataclass(frozen=True)
class SweepCase:
    """One run of a sweep: a controller row on a scenario with the sample's drawn values; `key` is stable."""

    key: str
    sample: int
    row: ControllerRow
    scenario: ScenarioSpec
    values: tuple[tuple[str, float], ...]  #: the drawn quantities (QUANTITIES' names), only those the spec gives
    effect: str | None = None
    effect_values: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs: rows x scenarios x `samples` draws of the distributions, reproducible from `seed`."""

    controllers: tuple[ControllerRow, ...]
    scenarios: tuple[ScenarioSpec, ...]
    params: tuple[tuple[str, Distribution], ...] = ()
    effect: str | None = None
    effect_params: tuple[tuple[str, Distribution], ...] = ()
    samples: int = 1
    seed: int = 0

    @property
    def n_cases(self) -> int:
        return len(self.controllers) * len(self.scenarios) * self.samples

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> SweepSpec:
        """The spec of a parsed TOML/JSON document; FieldError naming the field, its value and what is allowed."""
        if not isinstance(d, Mapping):
            raise FieldError("spec", f"spec: a table of {list(TOP_KEYS)} expected, got {type(d).__name__}")
        unknown = sorted(set(d) - set(TOP_KEYS))
        if unknown:
            raise FieldError(unknown[0], f"{unknown[0]}: not a sweep key; allowed {list(TOP_KEYS)}")
        samples = _int("samples", d.get("samples", 1), 1, MAX_SAMPLES)
        seed = _int("seed", d.get("seed", 0), 0, 2**63 - 1)
        raw_rows = d.get("controllers")
        if not isinstance(raw_rows, list) or not raw_rows:
            raise FieldError("controllers", f"controllers = {raw_rows!r}: allowed a non-empty list of controller rows")
        rows = tuple(parse_row(f"controllers[{i}]", r) for i, r in enumerate(raw_rows))
        specs = {s.name: s for s in scenario_specs()}
        raw_scn = d.get("scenarios")
        if not isinstance(raw_scn, list) or not raw_scn:
            raise FieldError("scenarios", f"scenarios = {raw_scn!r}: allowed a non-empty list of {list(specs)}")
        for i, n in enumerate(raw_scn):
            if n not in specs:
                raise FieldError(f"scenarios[{i}]", f"scenarios[{i}] = {n!r}: allowed {list(specs)}")
        for what, items in (("controllers", [f"{r.name}/{r.preset}" for r in rows]), ("scenarios", raw_scn)):
            dup = next((x for i, x in enumerate(items) if x in items[:i]), None)
            if dup is not None:
                raise FieldError(what, f"{what}: {dup!r} is listed twice (each once: its runs' keys must be unique)")
        raw_params = d.get("params", {})
        if not isinstance(raw_params, Mapping):
            raise FieldError("params", f"params = {raw_params!r}: allowed a table of {list(QUANTITIES)}")
        params = []
        for name, raw in raw_params.items():
            if name not in QUANTITIES:
                raise FieldError(f"params.{name}", f"params.{name}: not a sweep quantity; allowed {list(QUANTITIES)}")
            params.append((name, parse_distribution(f"params.{name}", raw, QUANTITIES[name][0])))
        effect, effect_params = _parse_effect(d.get("effect"), dict(params))
        spec = cls(rows, tuple(specs[n] for n in raw_scn), tuple(params), effect, effect_params, samples, seed)
        if spec.n_cases > MAX_CASES:
            raise FieldError("samples", f"samples = {samples}: {spec.n_cases} runs, allowed at most {MAX_CASES}")
        return spec


def _parse_effect(raw: object, params: dict) -> tuple[str | None, tuple[tuple[str, Distribution], ...]]:
    """`[effect] name = ..., <param> = distribution` for each parameter of the catalog effect (default: its off)."""
    if raw is None:
        return None, ()
    if not isinstance(raw, Mapping) or raw.get("name") not in CATALOG:
        name = raw.get("name") if isinstance(raw, Mapping) else raw
        raise FieldError("effect.name", f"effect.name = {name!r}: allowed a catalog effect, one of {list(CATALOG)}")
    spec = CATALOG[raw["name"]]
    own = _OWN_EFFECT.get(spec.name)
    if own is not None and own in params:
        raise FieldError("effect.name", f"effect.name = {spec.name!r}: params.{own} samples it already; give one")
    allowed = {p.name: p for p in spec.params}
    out = []
    for key, value in raw.items():
        if key == "name":
            continue
        if key not in allowed:
            raise FieldError(f"effect.{key}", f"effect.{key}: {spec.name} has parameters {list(allowed)}")
        p = allowed[key]
        out.append((key, parse_distribution(f"effect.{key}", value, Bounds(p.lower, p.upper, p.unit))))
    if not out:
        raise FieldError("effect", f"effect {spec.name!r}: give a distribution for at least one of {list(allowed)}")
    return spec.name, tuple(out)


def sample_cases(spec: SweepSpec) -> list[SweepCase]:
    """Every case of the spec, rows x scenarios x samples in that order; the draws follow from spec.seed alone
    (each quantity its own stream), and sample i has the same values for every row and scenario."""
    n = spec.samples
    draws = {name: dist.sample(stream(spec.seed, name), n) for name, dist in spec.params}
    eff = {p: dist.sample(stream(spec.seed, f"effect.{spec.effect}.{p}"), n) for p, dist in spec.effect_params}
    out = []
    for row in spec.controllers:
        for scn in spec.scenarios:
            for i in range(n):
                out.append(
                    SweepCase(
                        key=f"{row.name}_{row.preset}__{scn.name}__{i:06d}",
                        sample=i,
                        row=row,
                        scenario=scn,
                        values=tuple((k, float(v[i])) for k, v in draws.items()),
                        effect=spec.effect,
                        effect_values=tuple((k, float(v[i])) for k, v in eff.items()),
                    )
                )
    return out


def _scenario(name: str, cache: dict) -> _scenarios.Scenario:
    """The paper scenario `name`, built once per cache (a build reads Table 1 from its TOML file)."""
    key = ("scenario", name)
    if key not in cache:
        cache[key] = _scenarios.build(name)
    return cache[key]


def case_inputs(case: SweepCase, cache: dict | None = None) -> tuple[Case, Model, SimSettings, dict[str, object]]:
    """(the scorecard case, the true plant, the run settings, every input as it acts) of a sweep case: the
    scenario's plant moved to the drawn load and position, then the catalog effects of `Variant.plant_model`."""
    v = dict(case.values)
    scn_spec = case.scenario
    if scn_spec.kind == "step":
        scn = _scenario(scn_spec.name, {} if cache is None else cache)
        params, couplings, nominal, duration = scn.plant, scn.couplings, scn.nominal, scn.duration
    else:
        params, couplings, nominal, duration = _T1, (), _T1, JOB_MAX_DURATION_S
    load = v.get("load_mass", params.load_mass)
    px, py = v.get("p_mx", params.p_mx), v.get("p_my", params.p_my)
    if load != params.load_mass or "p_mx" in v or "p_my" in v:
        params, couplings = nominal.with_load(load), ()
        if "p_mx" in v or "p_my" in v or (px, py) != (0.0, 0.0):
            params, couplings = _scenarios.at_position(params, (px, py))
    effects = []
    scale, delay = v.get("stiffness_scale", 1.0), v.get("input_delay", 0.0)
    if scale != 1.0:
        effects.append(stiffness_effect(scale))
    if delay > 0.0:
        effects.append(ActiveEffect("input_delay", {"delay": delay}))
    if case.effect is not None:
        off = {p.name: p.off for p in CATALOG[case.effect].params}
        values = off | dict(case.effect_values)
        if values != off:
            effects.append(ActiveEffect(case.effect, values))
    variant = Variant(
        f"sample-{case.sample}", "a sweep's drawn plant", tuple(effects), noise_scale=v.get("noise_scale")
    )
    settings = variant.settings(base_settings(scn_spec, duration))
    if "noise_seed" in v:
        settings = dataclasses.replace(settings, seed=int(v["noise_seed"]))
    inputs: dict[str, object] = {
        "stiffness_scale": scale,
        "load_mass": float(load),
        "p_mx": float(px),
        "p_my": float(py),
        "input_delay": delay,
        "noise_scale": float(settings.noise_scale),
        "noise_seed": int(settings.seed),
    }
    return Case(case.row, scn_spec, variant), variant.plant_model(params, couplings), settings, inputs


def _designs(case: Case, designs: dict) -> tuple[GainSchedule, ScheduledController | None]:
    """The row's gain schedule on the nominal model and (steps) its controller, cached in `designs` by
    (controller, preset, nominal parameters): a design takes ~0.5 s, a run a few ms."""
    nominal = _scenario(case.scenario.name, designs).nominal if case.scenario.kind == "step" else _T1
    key = (case.row.controller, case.row.preset, nominal)
    if key not in designs:
        designs[key] = schedule_for(case, Model(nominal))
    schedule, ctrl = designs[key], None
    if case.scenario.kind == "step":
        target = _scenario(case.scenario.name, designs).moves[0][1]
        ckey = (*key, "controller", target)
        if ckey not in designs:
            try:
                designs[ckey] = make_controller(case.row.controller, Model(nominal), target, preset=schedule.preset)
            except UnstableGainError:
                designs[ckey] = None  # run_step_case designs it again and reports the refusal
        ctrl = designs[ckey]
    return schedule, ctrl


def base_row(case: SweepCase) -> dict[str, object]:
    """The row's identity columns (before inputs and figures)."""
    return {
        "key": case.key,
        "controller": case.row.name,
        "preset": case.row.preset,
        "shaper": case.row.shaper,
        "scenario": case.scenario.name,
        "kind": case.scenario.kind,
        "sample": case.sample,
    }


def failed_row(case: SweepCase, message: str, seconds: float = 0.0) -> dict[str, object]:
    """The row of a case that could not run at all (status "failed", inputs as drawn, no figures)."""
    row = base_row(case) | {q: None for q in QUANTITIES} | dict(case.values)
    row |= {"effect": case.effect} | {f"{case.effect}.{k}": v for k, v in case.effect_values}
    row |= {n: None for n in FIGURE_NAMES}
    return row | {"status": "failed", "score_status": "error", "message": message, "seconds": seconds}


def run_case(case: SweepCase, designs: dict | None = None) -> dict[str, object]:
    """One row: identity, every input as it acted, the scorecard's figures, status, message, seconds."""
    designs = {} if designs is None else designs
    t0 = time.perf_counter()
    try:
        sc_case, plant, settings, inputs = case_inputs(case, designs)
        schedule, ctrl = _designs(sc_case, designs)
        if case.scenario.kind == "step":
            result, _ = run_step_case(sc_case, schedule, plant=plant, settings=settings, controller=ctrl)
        else:
            result, _ = run_job_case(sc_case, schedule, plant=plant, settings=settings)
    except Exception as exc:  # one bad case is a row, never the end of the sweep
        return failed_row(case, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)
    row = base_row(case) | inputs | {"effect": case.effect} | {f"{case.effect}.{k}": v for k, v in case.effect_values}
    row |= {n: result.figures.get(n) for n in FIGURE_NAMES}
    status = STATUS_OF[result.status]
    return row | {
        "status": status,
        "score_status": result.status,
        "message": result.message,
        "seconds": time.perf_counter() - t0,
    }


def run_chunk(cases: Sequence[SweepCase], designs: dict | None = None) -> list[dict[str, object]]:
    """One row per case, in order (see `run_case`); `designs` is the caller's cache of designs (kept per worker)."""
    designs = {} if designs is None else designs
    return [run_case(c, designs) for c in cases]


def columns(spec: SweepSpec) -> tuple[tuple[str, str], ...]:
    """The result table's columns as (name, type) with type in str, int, float: identity, inputs, the effect's
    parameters, the figures, status, score_status, message, seconds."""
    ident = (("key", "str"), ("controller", "str"), ("preset", "str"), ("shaper", "str"), ("scenario", "str"))
    ident += (("kind", "str"), ("sample", "int"))
    inputs = tuple((q, "int" if b.integer else "float") for q, (b, _) in QUANTITIES.items())
    eff = (("effect", "str"), *((f"{spec.effect}.{p}", "float") for p, _ in spec.effect_params))
    figs = tuple((n, "float") for n in FIGURE_NAMES)
    tail = (("status", "str"), ("score_status", "str"), ("message", "str"), ("seconds", "float"))
    return ident + inputs + eff + figs + tail


def finite_or_none(v: object) -> object:
    """NaN and infinities as None (a missing value in the table)."""
    return None if isinstance(v, float) and not math.isfinite(v) else v
