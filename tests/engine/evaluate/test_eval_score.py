"""Scorecard figures against independent computations on a synthetic run, and the thresholds that judge them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.evaluate.score import (
    FIGURE_NAMES,
    THRESHOLDS,
    CaseResult,
    Threshold,
    job_figures,
    judge,
    step_figures,
)
from umm_engine.sim.run import Run

TS = 0.01
N = 800
T = np.arange(N) * TS
T0, TARGET = 0.5, -0.15
PULSE = 6.0


def _synthetic() -> Run:
    """A slider step with overshoot, a decaying heave, known inputs and a command beyond its bound."""
    x = np.zeros((N, 12))
    s = np.clip(T - T0, 0.0, None)
    x[:, 10] = np.where(T >= T0, TARGET * (1 - np.exp(-2.0 * s) * np.cos(3.0 * s)), 0.0)
    x[:, 0] = np.where(T >= T0, 2e-3 * np.exp(-1.5 * s) * np.sin(9.0 * s), 0.0)
    x[T >= PULSE, 0] += 1e-3 * np.sin(20.0 * (T[T >= PULSE] - PULSE))  # after the "pulse": vibration only
    u = np.column_stack([0.3 * np.sin(T), -0.2 * np.cos(2 * T), 5.0 * np.exp(-T)])
    u_cmd = u.copy()
    u_cmd[100:130, 2] = 12.0  # 30 samples beyond the 10 N bound
    u_cmd[120:150, 0] = -4.0  # 30 samples beyond -3 N m, 10 of them overlapping
    ref = np.zeros((N, 3))
    ref[T >= T0, 0] = TARGET
    p_e = np.tile([0.0, 0.134, 0.0], (N, 1))
    p_e[:, 2] = x[:, 10]
    return Run(
        t=T,
        x=x,
        u=u,
        ref=ref,
        p_e=p_e,
        u_cmd=u_cmd,
        tau_d=np.zeros((N, 2)),
        v_s_cmd=np.full(N, np.nan),
        u_min=np.array([-3.0, -3.0, -10.0]),
        u_max=np.array([3.0, 3.0, 10.0]),
        moves=[(0.0, 0.0), (T0, TARGET)],
        meta={"Ts": TS},
    )


def test_step_figures_match_an_independent_computation() -> None:
    run = _synthetic()
    fig = step_figures(run, PULSE, rho_max=0.98)
    assert set(fig) == set(FIGURE_NAMES)
    before = (T >= T0) & (T < PULSE)
    # overshoot: the largest excursion past the target in the direction of the move (negative here), mm
    assert fig["p_s_overshoot_mm"] == pytest.approx(1e3 * np.max(-(run.x[before, 10] - TARGET)), rel=1e-9)
    # heave peak: |p_mz - its rest value| over the move's segment (the whole run after T0), mm
    seg = T >= T0
    rest = run.x[seg, 0][-1]
    assert fig["p_mz_peak_mm"] == pytest.approx(1e3 * np.max(np.abs(run.x[seg, 0] - rest)), rel=1e-9)
    # effort: ZOH RMS sum u^2 dt / T_run and the peak |u|, per input
    for j, (rms, peak) in enumerate(
        (("tau_p1_rms_Nm", "tau_p1_peak_Nm"), ("tau_p2_rms_Nm", "tau_p2_peak_Nm"), ("f_s_rms_N", "f_s_peak_N"))
    ):
        assert fig[rms] == pytest.approx(math.sqrt(np.sum(run.u[:, j] ** 2 * TS) / (N * TS)), rel=1e-12)
        assert fig[peak] == pytest.approx(np.max(np.abs(run.u[:, j])), rel=1e-12)
    # saturation: samples with any command beyond its bound: 100..149 = 50 samples of 800
    assert fig["saturation_pct"] == pytest.approx(100 * 50 / N, rel=1e-12)
    assert fig["rho_max"] == 0.98
    # end effector at the end of the move (the sample before the pulse): |p_s - target| (untilted platform)
    k = int(np.flatnonzero(T < PULSE)[-1])
    assert fig["p_e_error_mm"] == pytest.approx(1e3 * abs(run.x[k, 10] - TARGET), rel=1e-6)
    # settling: the last time |p_s - target| left the 2 % band, before the pulse
    err = np.abs(run.x[:, 10] - TARGET)
    out = np.flatnonzero(before & (err > 0.02 * abs(TARGET)))
    assert T[out[-1]] - T0 <= fig["p_s_settling_s"] <= T[out[-1] + 1] - T0
    # job-only figures stay undefined on a step scenario
    assert fig["p_s_settled_after_ref_s"] is None and fig["p_mz_residual_mm"] is None


def test_job_figures_take_the_item3_figures_from_the_move_reports() -> None:
    run = _synthetic()
    reports = [
        {"overshoot_mm": 0.2, "arrival_time_s": 2.4, "trajectory_s": 1.5, "residual_p_mz_mm": 0.1, "reason": None},
        {"overshoot_mm": -0.1, "arrival_time_s": 2.0, "trajectory_s": 1.5, "residual_p_mz_mm": 0.7, "reason": None},
    ]
    run.meta["reports"] = reports
    fig = job_figures(run, rho_max=0.9)
    assert fig["p_s_overshoot_mm"] == 0.2
    assert fig["p_s_settled_after_ref_s"] == pytest.approx(2.4 - 1.5)
    assert fig["p_mz_residual_mm"] == 0.7
    checks = judge("job", fig)
    assert checks["p_mz_residual_mm"]["pass"] is False  # 0.7 mm > 0.5 mm
    assert checks["p_s_overshoot_mm"]["pass"] is True
    # a move that never arrived leaves the figure undefined, and undefined fails
    reports[1]["arrival_time_s"] = None
    fig = job_figures(run, rho_max=0.9)
    assert fig["p_s_settled_after_ref_s"] is None
    assert judge("job", fig)["p_s_settled_after_ref_s"]["pass"] is False


def test_thresholds_fail_when_they_should() -> None:
    le = Threshold("p_s_overshoot_mm", "<=", 0.5, ("job",), "")
    assert le.passes(0.5) and not le.passes(0.5000001) and not le.passes(None) and not le.passes(math.nan)
    assert le.margin(0.25) == pytest.approx(0.5) and le.margin(2.0) == -1.0 and le.margin(None) == -1.0
    lt = Threshold("rho_max", "<", 1.0, ("step", "job"), "")
    assert lt.passes(0.999) and not lt.passes(1.0)
    figures = {n: 0.0 for n in FIGURE_NAMES} | {"rho_max": 0.99, "p_s_settling_s": 1.0}
    good = judge("step", figures)
    assert all(c["pass"] for c in good.values())
    assert {c for c in good} == {t.figure for t in THRESHOLDS if "step" in t.kinds}
    bad = judge("step", figures | {"rho_max": 1.0001})
    assert bad["rho_max"]["pass"] is False
    res = CaseResult("k", "mpc-i", "ours", "paper-4.1", "step", "nominal", "ok", None, figures, bad)
    assert not res.passed
    assert CaseResult("k", "mpc-i", "ours", "paper-4.1", "step", "nominal", "ok", None, figures, good).passed
    assert not CaseResult("k", "mpc-i", "ours", "paper-4.1", "step", "nominal", "unstable", "x", figures, good).passed


def test_qp_fallback_share_from_the_supervisors_counters() -> None:
    run = _synthetic()
    run.meta["reports"] = [
        {"overshoot_mm": 0.0, "arrival_time_s": 2.0, "trajectory_s": 1.5, "residual_p_mz_mm": 0.1, "reason": None}
    ]
    assert job_figures(run, 0.9)["qp_fallback_pct"] is None  # no QP: no figure
    run.meta["qp"] = {"solves": 400, "fallbacks": 6, "infeasible": 2, "late": 4}
    assert job_figures(run, 0.9)["qp_fallback_pct"] == pytest.approx(1.5)
