"""Job cases run as the live service runs them (live.offline.run_job): their figures agree with the run and the
supervisor's move reports, and a variant changes the job's plant only."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.evaluate.cases import build_grid, select_rows
from umm_engine.evaluate.score import judge, run_case, schedule_for


@pytest.fixture(scope="module")
def runs():
    cases = build_grid(select_rows(("mpc-pi/ours",)), ("pick-0.15",), ("nominal", "delay-20ms"))
    assert [c.variant.name for c in cases] == ["nominal", "delay-20ms"]
    sched = schedule_for(cases[0])
    return [(c, *run_case(c, sched)) for c in cases]


def test_job_figures_agree_with_the_run_and_its_reports(runs) -> None:
    case, res, run = runs[0]
    assert res.status == "ok" and run.meta["job_status"] == "done"
    reports = run.meta["reports"]
    assert [r["p_s_target"] for r in reports] == [m.p_s_target for m in case.scenario.moves]
    fig = res.figures
    assert fig["p_s_overshoot_mm"] == pytest.approx(max(r["overshoot_mm"] for r in reports))
    assert fig["p_mz_residual_mm"] == pytest.approx(max(r["residual_p_mz_mm"] for r in reports))
    # arrival is counted at the end of the 0.3 s hold: settled-after-ref is arrival minus the trajectory's end
    after = [r["arrival_time_s"] - r["trajectory_s"] for r in reports]
    assert fig["p_s_settled_after_ref_s"] == pytest.approx(max(0.0, *after), abs=1e-9)
    # the effort figures are the run's own inputs
    assert fig["f_s_peak_N"] == pytest.approx(np.max(np.abs(run.u[:, 2])))
    assert fig["rho_max"] < 1.0
    assert res.checks == judge("job", fig)
    # the stepper slider and the scenario's sensor noise are on
    assert run.meta["slider"] == "stepper" and run.meta["noise_scale"] == 1.0


def test_input_delay_variant_changes_the_job(runs) -> None:
    (_, r0, run0), (_, r1, run1) = runs
    assert run0.meta["params"] == run1.meta["params"]  # the delay is an input effect, not a parameter change
    n = min(len(run0.t), len(run1.t))
    assert np.max(np.abs(run0.x[:n, 10] - run1.x[:n, 10])) > 1e-3
    assert r1.figures["p_s_overshoot_mm"] > r0.figures["p_s_overshoot_mm"]


def test_an_unstable_gain_set_is_a_row_marked_unstable_not_a_crash() -> None:
    """Table 2's MPC-I with the terminal weight P = Q as printed: unstable on the exact model (docs/CONTROLLERS.md)."""
    import dataclasses

    from umm_engine.control.presets import get_preset
    from umm_engine.control.schedule import build_schedule
    from umm_engine.evaluate.score import nominal_model

    pre = get_preset("mpc-i", "paper-sim")
    pre = dataclasses.replace(pre, reading=dataclasses.replace(pre.reading, terminal="Q"))
    sched = build_schedule("mpc-i", nominal_model(), pre, points=9)
    assert sched.rho.min() > 1.0
    for case in build_grid(select_rows(("mpc-i/paper-sim",)), ("paper-4.1", "pick-0.15"), ("nominal",)):
        res, run = run_case(case, sched)
        assert res.status == "unstable" and run is None, case.key
        assert "spectral radius" in res.message
        assert res.figures["rho_max"] == pytest.approx(sched.rho.max())
        assert res.checks["rho_max"]["pass"] is False and not res.passed
