"""Shaped rows (a ZV/ZVD shaper on the move reference, control.shaping): they cut the residual vibration the
unshaped open loop leaves after the paper's step, and run as jobs with a shaper per move."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("umm_engine.control.shaping")

from umm_engine.evaluate.cases import build_grid, select_rows
from umm_engine.evaluate.score import run_case, schedule_for


def _residual_p_mz(run, t_from: float, t_to: float) -> float:
    """Largest |p_mz - its value at t_to| over [t_from, t_to): the vibration left after the (shaped) move."""
    sel = (run.t >= t_from) & (run.t < t_to)
    return float(np.max(np.abs(run.x[sel, 0] - run.x[sel, 0][-1])))


def test_zv_and_zvd_shaping_cut_the_open_loops_residual_vibration() -> None:
    rows = select_rows(("open-loop/ours", "open-loop+zv", "open-loop+zvd"))
    cases = build_grid(rows, ("paper-4.1",), ("nominal",))
    sched = schedule_for(cases[0])
    runs = {c.row.name: run_case(c, sched) for c in cases}
    assert all(r.status == "ok" for r, _ in runs.values())
    # after the slider has settled (3 s) and before the first pulse (4 s)
    res = {name: _residual_p_mz(run, 3.0, 4.0) for name, (_, run) in runs.items()}
    assert res["open-loop+zv"] < 0.5 * res["open-loop"]
    assert res["open-loop+zvd"] < 0.5 * res["open-loop"]
    assert runs["open-loop+zv"][1].meta["shaper"] == "zv"


def test_a_shaped_job_runs_with_a_shaper_per_move() -> None:
    (case,) = build_grid(select_rows(("open-loop+zvd",)), ("pick-0.15",), ("nominal",))
    res, run = run_case(case)
    assert res.status == "ok" and run.meta["job_status"] == "done"
    # the shaped reference takes longer than the minimum-jerk move alone: ZVD adds one period of the p_mz mode
    (plain,) = build_grid(select_rows(("open-loop/ours",)), ("pick-0.15",), ("nominal",))
    _, run0 = run_case(plain)
    t_traj = [r["trajectory_s"] for r in run.meta["reports"]]
    t_traj0 = [r["trajectory_s"] for r in run0.meta["reports"]]
    assert all(a > b + 0.5 for a, b in zip(t_traj, t_traj0, strict=True))
