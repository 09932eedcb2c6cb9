"""The sweep's engine half: spec refusals name their field, sampling follows the seed and the distributions, and
every row is the physics of an independently built closed loop of the same case."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from umm_engine.errors import FieldError
from umm_engine.evaluate.sweep import QUANTITIES, STATUSES, SweepCase, SweepSpec, run_chunk, sample_cases

BASE = {"controllers": ["mpc-pi/ours"], "scenarios": ["paper-4.1"]}


def spec_of(**extra: object) -> SweepSpec:
    return SweepSpec.from_dict(BASE | extra)


@pytest.mark.parametrize(
    ("doc", "field", "says"),
    [
        (BASE | {"samples": 0}, "samples", "0"),
        (BASE | {"sample": 3}, "sample", "allowed"),
        (BASE | {"seed": -1}, "seed", "-1"),
        (BASE | {"controllers": []}, "controllers", "non-empty"),
        (BASE | {"controllers": ["mpc-x"]}, "controllers[0].controller", "'mpc-x'"),
        (BASE | {"controllers": [{"controller": "mpc-i", "preset": "nope"}]}, "controllers[0].preset", "'nope'"),
        (BASE | {"controllers": ["open-loop+zz/ours"]}, "controllers[0].shaper", "'zz'"),
        (BASE | {"controllers": ["mpc-pi", "mpc-pi/ours"]}, "controllers", "twice"),
        (BASE | {"scenarios": ["paper-9"]}, "scenarios[0]", "'paper-9'"),
        (BASE | {"params": {"bogus": 1.0}}, "params.bogus", "stiffness_scale"),
        (BASE | {"params": {"stiffness_scale": {"dist": "beta"}}}, "params.stiffness_scale.dist", "'beta'"),
        (
            BASE | {"params": {"stiffness_scale": {"dist": "uniform", "low": 0.1, "high": 1.0}}},
            "params.stiffness_scale.low",
            "[0.2, 5]",
        ),
        (
            BASE | {"params": {"stiffness_scale": {"dist": "uniform", "low": 0.9, "mean": 1.0}}},
            "params.stiffness_scale.mean",
            "not a key",
        ),
        (BASE | {"params": {"load_mass": {"dist": "uniform", "low": 2.0, "high": 1.0}}}, "params.load_mass.high", "2"),
        (BASE | {"params": {"p_my": 0.5}}, "params.p_my", "0.5"),
        (
            BASE | {"params": {"input_delay": {"dist": "normal", "mean": 0.01, "std": -1}}},
            "params.input_delay.std",
            "> 0",
        ),
        (BASE | {"params": {"input_delay": {"dist": "normal", "std": 0.01}}}, "params.input_delay.mean", "missing"),
        (
            BASE | {"params": {"noise_seed": {"dist": "normal", "mean": 3, "std": 1}}},
            "params.noise_seed.dist",
            "integer",
        ),
        (BASE | {"params": {"noise_seed": {"dist": "choice", "values": [1.5]}}}, "params.noise_seed.values[0]", "1.5"),
        (BASE | {"params": {"noise_scale": {"dist": "choice", "values": []}}}, "params.noise_scale.values", "1.."),
        (BASE | {"effect": {"name": "bogus", "x": 1}}, "effect.name", "'bogus'"),
        (BASE | {"effect": {"name": "slider_coulomb_friction", "torque": 1}}, "effect.torque", "force"),
        (BASE | {"effect": {"name": "slider_coulomb_friction", "force": 99.0}}, "effect.force", "[0, 50]"),
        (BASE | {"effect": {"name": "slider_coulomb_friction"}}, "effect", "at least one"),
        (
            BASE | {"params": {"input_delay": 0.01}, "effect": {"name": "input_delay", "delay": 0.02}},
            "effect.name",
            "params.input_delay",
        ),
        (BASE | {"samples": 100_000, "controllers": [f"mpc-pi/{p}" for p in ("ours", "paper-sim")] * 1}, None, None),
    ],
)
def test_spec_refusals_name_the_field_and_the_value(doc: dict, field: str | None, says: str | None) -> None:
    if field is None:  # the control: a big but allowed spec parses
        assert SweepSpec.from_dict(doc).n_cases == 200_000
        return
    with pytest.raises(FieldError) as err:
        SweepSpec.from_dict(doc)
    assert err.value.field == field
    assert field in str(err.value) and says in str(err.value)


def test_too_many_runs_are_refused_naming_samples() -> None:
    with pytest.raises(FieldError) as err:
        SweepSpec.from_dict(
            BASE
            | {
                "samples": 100_000,
                "scenarios": ["paper-4.1", "pick-0.15"] * 1,
                "controllers": ["mpc-pi", "lqr-i", "mpc-i", "open-loop", "open-loop+zv", "open-loop+zvd"],
            }
        )
    assert err.value.field == "samples" and "1200000 runs" in str(err.value)


DISTS = {
    "stiffness_scale": {"dist": "uniform", "low": 0.8, "high": 1.2},
    "p_mx": {"dist": "normal", "mean": 0.02, "std": 0.05, "low": -0.05, "high": 0.1},
    "load_mass": {"dist": "choice", "values": [0.7, 1.343, 2.0]},
    "noise_scale": 0.5,
    "noise_seed": {"dist": "uniform", "low": 3, "high": 6},
}


def test_sampling_is_deterministic_paired_and_follows_each_distribution() -> None:
    n = 4000
    spec = spec_of(samples=n, seed=11, params=DISTS, controllers=["mpc-pi", "lqr-i"])
    cases = sample_cases(spec)
    assert cases == sample_cases(spec_of(samples=n, seed=11, params=DISTS, controllers=["mpc-pi", "lqr-i"]))
    assert len(cases) == 2 * n and len({c.key for c in cases}) == 2 * n
    other = sample_cases(spec_of(samples=n, seed=12, params=DISTS, controllers=["mpc-pi", "lqr-i"]))
    assert [c.values for c in other] != [c.values for c in cases]
    # paired: sample i has the same plant for every controller row
    assert [c.values for c in cases[:n]] == [c.values for c in cases[n:]]
    v = {k: np.array([dict(c.values)[k] for c in cases[:n]]) for k in DISTS}
    s = v["stiffness_scale"]
    assert s.min() >= 0.8 and s.max() <= 1.2 and abs(s.mean() - 1.0) < 0.01 and abs(s.std() - 0.4 / 12**0.5) < 0.01
    x = v["p_mx"]  # truncated normal: inside [-0.05, 0.1], mean pulled up a little from 0.02 by the cut at -0.05
    assert x.min() >= -0.05 and x.max() <= 0.1 and 0.02 < x.mean() < 0.035 and 0.03 < x.std() < 0.05
    assert set(v["load_mass"]) == {0.7, 1.343, 2.0}
    assert all(abs(np.mean(v["load_mass"] == m) - 1 / 3) < 0.03 for m in (0.7, 1.343, 2.0))
    assert set(v["noise_scale"]) == {0.5}
    assert set(v["noise_seed"]) == {3.0, 4.0, 5.0, 6.0}  # inclusive integers
    # each quantity has its own stream: dropping one leaves the others' draws unchanged
    fewer = sample_cases(spec_of(samples=n, seed=11, params={k: d for k, d in DISTS.items() if k != "p_mx"}))
    assert [dict(c.values)["stiffness_scale"] for c in fewer] == list(s)


def _independent_step_run(case: SweepCase, scale: float, load: float, p_mx: float, seed: int, delay: float = 0.0):
    """The same run built from the model layers directly: Table 1 with the load, K from the cable geometry at p_mx
    times the scale (the couplings unscaled), the paper's move and pulses, mpc-pi designed on Table 1."""
    from umm_engine.control.design import make_controller
    from umm_engine.control.schedule import build_schedule
    from umm_engine.evaluate.score import step_figures
    from umm_engine.model.dynamics import Model
    from umm_engine.model.effects.active import ActiveEffect
    from umm_engine.model.effects.plant import PlantEffects
    from umm_engine.model.params import table1
    from umm_engine.model.stiffness import stiffness_at
    from umm_engine.sim.scenarios import PAPER_MOVE, PAPER_PULSES
    from umm_engine.sim.settings import SimSettings
    from umm_engine.sim.simulate import run_closed_loop

    loaded = table1().with_load(load)
    k = stiffness_at(loaded, p_mx, 0.0)
    params = loaded.replace(K_z=scale * k.K_z, K_a=scale * k.K_a, K_b=scale * k.K_b, p_mx=p_mx, p_my=0.0)
    effects = (ActiveEffect("input_delay", {"delay": delay}),) if delay else ()
    plant = Model(params, PlantEffects(effects, tuple(map(tuple, k.coupling))))
    nominal = Model(table1())
    ctrl = make_controller(case.row.controller, nominal, 0.0, preset=case.row.preset)
    settings = SimSettings(duration=10.0, noise_scale=1.0, seed=seed)
    run = run_closed_loop(plant, nominal, ctrl, PAPER_MOVE, PAPER_PULSES, settings)
    rho = float(build_schedule(case.row.controller, nominal, case.row.preset).rho.max())
    return run, step_figures(run, PAPER_PULSES[0].t_start, rho)


def test_rows_are_the_independently_built_closed_loop_of_each_case() -> None:
    """Three cases in one chunk (the second and third reuse the chunk's cached controller) against fresh runs."""
    params = {
        "stiffness_scale": {"dist": "choice", "values": [0.85, 1.15]},
        "load_mass": {"dist": "choice", "values": [1.0, 1.8]},
        "p_mx": {"dist": "choice", "values": [-0.08, 0.05]},
        "noise_scale": 1.0,
        "noise_seed": {"dist": "uniform", "low": 0, "high": 99},
    }
    cases = sample_cases(spec_of(samples=3, seed=5, params=params))
    designs: dict = {}
    rows = run_chunk(cases, designs)
    assert len(designs) >= 2  # the schedule and the controller were cached and reused
    from umm_engine.sim.settings import SimulationDiverged

    diverged = 0
    for case, row in zip(cases, rows, strict=True):
        v = dict(case.values)
        try:
            run, figs = _independent_step_run(
                case, v["stiffness_scale"], v["load_mass"], v["p_mx"], int(v["noise_seed"])
            )
        except SimulationDiverged as exc:  # soft cables and a heavy load: off the rail, in both, at the same time
            assert row["status"] == "diverged" and row["message"] == str(exc)
            diverged += 1
            continue
        assert row["status"] == "stable" and row["score_status"] == "ok", row["message"]
        assert sum(v is not None for v in figs.values()) >= 10
        for name, value in figs.items():  # None (undefined, e.g. not settled) in both or the same number
            assert row[name] == (None if value is None else pytest.approx(value, rel=1e-9, abs=1e-12)), name
        assert row["tau_p1_peak_Nm"] == pytest.approx(np.abs(run.u[:, 0] - run.tau_d[:, 0]).max(), rel=1e-12)
        assert row["f_s_rms_N"] == pytest.approx(np.sqrt(np.mean(run.u[:, 2] ** 2)), rel=1e-9)
        assert (row["stiffness_scale"], row["load_mass"], row["p_mx"], row["p_my"]) == (
            v["stiffness_scale"],
            v["load_mass"],
            v["p_mx"],
            0.0,
        )
        assert row["noise_seed"] == int(v["noise_seed"]) and row["noise_scale"] == 1.0 and row["seconds"] > 0
    assert diverged < len(rows)
    stable = [r["p_mz_rms_mm"] for r in rows if r["status"] == "stable"]
    assert len(set(stable)) == len(stable)


def test_an_input_delay_row_is_the_delayed_plant() -> None:
    case = sample_cases(spec_of(params={"input_delay": 0.02, "noise_scale": 1.0}))[0]
    row = run_chunk([case])[0]
    _, figs = _independent_step_run(case, 1.0, 1.343, 0.0, 0, delay=0.02)
    nodelay = run_chunk(sample_cases(spec_of(params={"noise_scale": 1.0})))[0]
    assert row["input_delay"] == 0.02 and row["status"] == "stable"
    for name in ("p_mz_peak_mm", "tau_p1_peak_Nm", "p_s_overshoot_mm"):
        assert row[name] == pytest.approx(figs[name], rel=1e-9), name
    assert row["p_mz_peak_mm"] != pytest.approx(nodelay["p_mz_peak_mm"], rel=1e-3)


def test_a_job_row_is_run_job_on_the_drawn_plant() -> None:
    from umm_engine.control.schedule import build_schedule
    from umm_engine.evaluate.score import job_figures
    from umm_engine.live.jobs import Move
    from umm_engine.live.offline import run_job
    from umm_engine.model.dynamics import Model
    from umm_engine.model.params import table1
    from umm_engine.sim.settings import SimSettings, SliderDrive

    case = sample_cases(spec_of(scenarios=["pick-0.15"], params={"load_mass": 2.2, "noise_seed": 4}))[0]
    row = run_chunk([case])[0]
    nominal = Model(table1())
    sched = build_schedule("mpc-pi", nominal, "ours")
    settings = SimSettings(duration=120.0, slider=SliderDrive(mode="stepper"), noise_scale=1.0, seed=4)
    moves = (Move(0.075, 1.0, 0.3), Move(-0.075, 1.0, 0.3))
    run = run_job(Model(table1().with_load(2.2)), nominal, sched, moves, settings, p0=-0.075, max_duration_s=120.0)
    figs = job_figures(run, float(sched.rho.max()))
    assert row["kind"] == "job" and row["status"] == ("stable" if run.meta["job_status"] == "done" else "failed")
    for name in ("p_s_overshoot_mm", "p_mz_residual_mm", "tau_p1_peak_Nm", "saturation_pct"):
        assert row[name] == pytest.approx(figs[name], rel=1e-9), name


def test_failures_are_rows_with_a_status_and_a_message() -> None:
    """Soft cables (K x 0.2) run the slider off its rail: "diverged"; a plant that cannot be built (the platform
    outside the frame, a case no spec would draw) is "failed" naming the field; neither raises."""
    spec = spec_of(samples=2, params={"stiffness_scale": {"dist": "choice", "values": [0.2]}}, controllers=["lqr-i"])
    good = sample_cases(spec)[0]
    bad = dataclasses.replace(good, key="outside", values=(("p_my", 0.9),))
    rows = run_chunk([good, bad])
    assert rows[0]["status"] == "diverged" and "travel" in rows[0]["message"]
    assert all(rows[0][n] is None for n in ("p_mz_peak_mm", "tau_p1_peak_Nm"))
    assert rows[1]["status"] == "failed" and rows[1]["score_status"] == "error" and "p_my" in rows[1]["message"]
    assert {r["status"] for r in rows} <= set(STATUSES)
    assert set(QUANTITIES) <= set(rows[1])


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ([], "diagnose"),
        ({"datasets": []}, "diagnose.datasets"),
        ({"datasets": [""]}, "diagnose.datasets[0]"),
        ({"datasets": ["a.csv"], "candidates": ["nope"]}, "diagnose.candidates[0]"),
        ({"datasets": ["a.csv"], "extra": 1}, "diagnose.extra"),
    ],
)
def test_diagnose_spec_refusals_name_the_field(doc: object, field: str) -> None:
    from umm_engine.evaluate.diagnose_sweep import DiagnoseSpec

    with pytest.raises(FieldError) as err:
        DiagnoseSpec.from_dict(doc)
    assert err.value.field == field and field in str(err.value)


def test_a_diagnose_row_is_the_lab_diagnose_of_the_file(tmp_path) -> None:
    import json

    from umm_engine.evaluate.diagnose_sweep import COLUMNS, diagnose_row
    from umm_engine.lab.diagnose import diagnose
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.measurement import load_measurement, sidecar_path
    from umm_engine.lab.synth import sidecar, synthesize, to_csv

    meas, _ = synthesize([("input_delay", {"delay": 0.03})], Excitation(duration=10.0), seed=3)
    path = tmp_path / "late.csv"
    path.write_text(to_csv(meas))
    sidecar_path(path).write_text(json.dumps(sidecar(meas)))
    cands = ["input_delay", "stiffness_scale"]
    row = diagnose_row(str(path), cands)
    direct = diagnose(load_measurement(str(path)), candidates=cands)
    assert set(row) == {n for n, _ in COLUMNS} and row["status"] == "ok"
    assert row["missing_effect"] == direct.missing_effect == "input_delay"
    assert row["baseline_nrmse"] == pytest.approx(direct.baseline_nrmse, rel=1e-12)
    assert json.loads(row["best_params"]) == pytest.approx(direct.candidates[0].params, rel=1e-12)
    missing = diagnose_row(str(tmp_path / "none.csv"))
    assert missing["status"] == "failed" and "none.csv" in missing["message"]
