"""Moves fit for a shelf (issue 13, item 3), offline exactly as `umm serve` runs a job (`run_job`: Supervisor +
SimPlant, the stepper slider, sensor noise on): mpc-c moves 0.15 m and 0.35 m at 0.3 m/s from several start points.

The thresholds, precisely (all from the supervisor's own `MoveReport`):
- overshoot <= 0.5 mm: `overshoot_mm`, the largest measured excursion of p_s past the target in the direction of
  travel, over the move and its dwell;
- settled <= 0.5 s after the reference arrives: the supervisor declares a move arrived at the END of the first
  0.3 s window (settle_hold_s), starting at or after the reference's end, throughout which |p_s - target| <= 0.5 mm
  (settle_tol); `arrival_time_s` is that instant from the move's start and `trajectory_s` the reference's duration.
  We hold the strict reading: the whole 0.3 s window is over within 0.5 s, arrival_time_s - trajectory_s <= 0.5;
- residual p_mz <= 0.5 mm during the dwell: `residual_p_mz_mm`, the largest measured |p_mz - p_mz_r| from arrival
  to the end of the 1 s dwell.
The QP budget is infinite here so the run does not depend on this machine's load (a late solve would fall back).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from umm_engine.control.presets import get_preset
from umm_engine.control.schedule import build_schedule
from umm_engine.control.tuning import apply_tuning
from umm_engine.live.constrained_check import check_constrained
from umm_engine.live.jobs import Move
from umm_engine.live.offline import run_job
from umm_engine.live.supervisor import SupervisorSettings
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1
from umm_engine.sim.settings import SimSettings, SliderDrive

#: (p0, target): 0.15 m moves from the middle, both sides and near both ends; 0.35 m moves across the middle.
CASES = [
    (-0.1, 0.05),
    (0.1, -0.05),
    (0.0, 0.15),
    (-0.25, -0.1),
    (0.28, 0.13),
    (-0.2, 0.15),
    (0.2, -0.15),
    (-0.29, 0.06),
]
DWELL_S = 1.0


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module")
def schedules(model) -> dict:
    """The live grid (49 points), as `umm serve` builds it."""
    return {name: build_schedule(name, model, "ours") for name in ("mpc-c", "mpc-pi")}


def _report(model, sched, p0: float, target: float, seed: int = 0) -> dict:
    settings = SimSettings(noise_scale=1.0, slider=SliderDrive(mode="stepper"), seed=seed)
    run = run_job(
        model,
        model,
        sched,
        (Move(target, DWELL_S, 0.3),),
        settings,
        p0=p0,
        supervisor=SupervisorSettings(qp_budget_s=math.inf),
    )
    assert run.meta["job_status"] == "done"
    return run.meta["reports"][0] | {"qp": run.meta["qp"]}


@pytest.mark.parametrize(("p0", "target"), CASES)
def test_mpc_c_moves_meet_the_shelf_thresholds(model, schedules, p0: float, target: float) -> None:
    r = _report(model, schedules["mpc-c"], p0, target)
    assert r["status"] == "done"
    assert r["overshoot_mm"] <= 0.5, r
    assert r["arrival_time_s"] - r["trajectory_s"] <= 0.5, r
    assert r["residual_p_mz_mm"] <= 0.5, r
    assert r["qp"]["infeasible"] == 0 and r["qp"]["fallbacks"] == 0


@pytest.mark.parametrize("seed", [1, 2])
def test_thresholds_hold_for_other_noise(model, schedules, seed: int) -> None:
    for p0, target in ((-0.1, 0.05), (-0.2, 0.15)):
        r = _report(model, schedules["mpc-c"], p0, target, seed)
        assert r["overshoot_mm"] <= 0.5 and r["residual_p_mz_mm"] <= 0.5, r
        assert r["arrival_time_s"] - r["trajectory_s"] <= 0.5, r


def test_mpc_c_beats_mpc_pi(model, schedules) -> None:
    """On the same moves mpc-pi overshoots by millimetres and settles later; mpc-c does neither."""
    for p0, target in ((-0.1, 0.05), (0.0, 0.15), (-0.2, 0.15)):
        c = _report(model, schedules["mpc-c"], p0, target)
        pi = _report(model, schedules["mpc-pi"], p0, target)
        assert pi["overshoot_mm"] > 0.5 and c["overshoot_mm"] < pi["overshoot_mm"] / 5, (c, pi)
        assert c["arrival_time_s"] - c["trajectory_s"] < pi["arrival_time_s"] - pi["trajectory_s"], (c, pi)


def test_check_constrained_accepts_ours_and_names_a_bad_tuning(model, schedules) -> None:
    assert check_constrained(schedules["mpc-c"], model) == []
    s = schedules["mpc-c"]
    bad = build_schedule("mpc-c", model, apply_tuning(s.preset, {"v_max": 0.02}), points=9)
    assert bad.stable  # eqs 28-30 pass: only the moves show it
    problems = check_constrained(bad, model, fractions=(-0.3,))
    kinds = {p["kind"] for p in problems}
    assert {"move", "constraint"} <= kinds
    assert any("|dp_s| reached" in p["message"] and "bound 0.02 m/s" in p["message"] for p in problems)
    assert all(p["message"].startswith("move -0.088 -> +0.061 m") for p in problems)
    with pytest.raises(ValueError, match="has no QP"):
        check_constrained(schedules["mpc-pi"], model)


def test_pendulum_bound_holds_in_closed_loop(model) -> None:
    """theta_max 5 deg: the unconstrained law of the same weights swings the pendulums to 9.7 deg on this move; the
    QP keeps them within 5 deg (+5 %: its prediction is the dT linearisation, the plant the exact model)."""
    sched = build_schedule("mpc-c", model, apply_tuning(get_preset("mpc-c"), {"theta_max_deg": 5.0}), points=9)
    peaks = {}
    for name, s in (("qp", sched), ("law", dataclasses.replace(sched, qp=None))):
        run = run_job(
            model,
            model,
            s,
            (Move(0.15, 0.5, 0.3),),
            SimSettings(slider=SliderDrive(mode="stepper")),
            p0=-0.2,
            supervisor=SupervisorSettings(qp_budget_s=math.inf),
        )
        assert run.meta["job_status"] == "done"
        peaks[name] = math.degrees(max(np.max(np.abs(run.signal("theta_p1"))), np.max(np.abs(run.signal("theta_p2")))))
    assert peaks["law"] > 8.0
    assert peaks["qp"] <= 5.0 * 1.05, peaks
