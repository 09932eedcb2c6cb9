"""Run metrics on synthetic runs whose every number is known by hand (umm_engine/sim/metrics.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from umm_engine.model.params import table1
from umm_engine.sim.metrics import compute_metrics, metrics_summary, segments, settling_time
from umm_engine.sim.run import Run

TS = 0.01
N = 1000  # 10 s
T = np.arange(N) * TS
T0 = 0.5  # the move
TARGET = -0.15
TAU = 0.3  # slider time constant, s
# p_mz: A e^{-s t} sin(w t) after the move, peak on a sample: atan(w/s)/w = 0.2 s
W = 2 * math.pi
SIG = W / math.tan(0.4 * math.pi)
A = 2e-3
# alpha: alpha_r + B e^{-s t} cos(w t), settling to the tilt alpha_r
ALPHA_R, B = 0.0175, 1e-3
P = table1()
OFFSET = np.array([0.0, 0.134, 0.0])  # p_mx + x_s0, p_my + y_s0, z_s0 (Table 1, centre)


def _run(x=None, u=None, ref=None, p_e=None, u_cmd=None, tau_d=None, moves=None, n=N) -> Run:
    z = np.zeros
    return Run(
        t=np.arange(n) * TS,
        x=z((n, 12)) if x is None else x,
        u=z((n, 3)) if u is None else u,
        ref=z((n, 3)) if ref is None else ref,
        p_e=np.tile(OFFSET, (n, 1)) if p_e is None else p_e,
        u_cmd=z((n, 3)) if u_cmd is None else u_cmd,
        tau_d=z((n, 2)) if tau_d is None else tau_d,
        v_s_cmd=np.full(n, np.nan),
        u_min=np.array([-3.0, -3.0, -10.0]),
        u_max=np.array([3.0, 3.0, 10.0]),
        moves=[(0.0, 0.0), (T0, TARGET)] if moves is None else moves,
        meta={"Ts": TS},
    )


def _paper_like_run() -> Run:
    """Hold at 0 until 0.5 s, then a slider step to -0.15 m with decaying platform vibration."""
    tau = np.clip(T - T0, 0.0, None)
    on = T >= T0 - 1e-9
    x = np.zeros((N, 12))
    x[:, 10] = np.where(on, TARGET * (1 - np.exp(-tau / TAU)), 0.0)
    x[:, 0] = np.where(on, A * np.exp(-SIG * tau) * np.sin(W * tau), 0.0)
    x[:, 2] = np.where(on, ALPHA_R + B * np.exp(-SIG * tau) * np.cos(W * tau), 0.0)
    ref = np.zeros((N, 3))
    ref[:, 0] = np.where(on, TARGET, 0.0)
    p_e = OFFSET + np.column_stack([np.zeros(N), np.full(N, 1e-3), x[:, 10] + x[:, 0]])
    return _run(x=x, ref=ref, p_e=p_e)


def _last_crossing(f, level: float, t_env: float) -> float:
    """Largest t where |f(t)| = level, searched over the last period before the envelope crossing t_env."""
    grid = np.linspace(t_env - 1.0, t_env, 100001)
    g = np.abs(f(grid)) - level
    k = np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))[-1]
    return brentq(lambda s: abs(f(s)) - level, grid[k], grid[k + 1], xtol=1e-14)


def test_segments_split_at_the_moves():
    seg = segments(_paper_like_run())
    assert [(s.t0, s.target, s.start, s.stop) for s in seg] == [(0.0, 0.0, 0, 50), (0.5, TARGET, 50, N)]


def test_slider_settling_overshoot_and_final_error():
    m = compute_metrics(_paper_like_run(), params=P)
    hold, move = m["moves"]
    assert hold["size"] == 0.0 and hold["slider"]["settling_time"] is None
    sl = move["slider"]
    # |e| = 0.15 e^{-t/tau} <= 0.02 * 0.15  <=>  t >= tau ln 50
    assert sl["settling_time"] == pytest.approx(TAU * math.log(50.0), abs=5e-5)  # interpolation <= Ts^2/(8 tau)
    assert sl["overshoot"] == 0.0
    assert sl["final_error"] == pytest.approx(-TARGET * math.exp(-(T[-1] - T0) / TAU), rel=1e-9)


def test_slider_overshoot_of_an_underdamped_move():
    # p_s = target (1 - e^{-s t} cos(w t)): first overshoot at w t = pi - atan(s/w)... taken on a sample grid
    tau = np.clip(T - T0, 0.0, None)
    x = np.zeros((N, 12))
    x[:, 10] = np.where(T >= T0 - 1e-9, TARGET * (1 - np.exp(-SIG * tau) * np.cos(W * tau)), 0.0)
    m = compute_metrics(_run(x=x), params=P)
    t1 = (math.pi - math.atan(SIG / W)) / W
    expected = -math.exp(-SIG * t1) * math.cos(W * t1)
    assert m["moves"][1]["slider"]["overshoot"] == pytest.approx(expected, rel=1e-3)
    f = lambda s: np.exp(-SIG * s) * np.cos(W * s)  # noqa: E731
    ts = _last_crossing(f, 0.02, math.log(50.0) / SIG)
    assert m["moves"][1]["slider"]["settling_time"] == pytest.approx(ts, abs=2e-5)


def test_vibration_settling_peak_and_rms():
    m = compute_metrics(_paper_like_run(), params=P)
    vib = m["moves"][1]["vibration"]
    # p_mz: peak A e^{-s tp} sin(w tp) at tp = 0.2 s (a sample), settling at the last 2 % crossing
    tp = 0.2
    peak = A * math.exp(-SIG * tp) * math.sin(W * tp)
    assert vib["p_mz"]["peak"] == pytest.approx(peak, rel=1e-9)
    f = lambda s: A * np.exp(-SIG * s) * np.sin(W * s)  # noqa: E731
    ts = _last_crossing(f, 0.02 * peak, math.log(A / (0.02 * peak)) / SIG)
    assert vib["p_mz"]["settling_time"] == pytest.approx(ts, abs=2e-5)
    # RMS: int_0^inf A^2 e^{-2 s t} sin^2(w t) dt = A^2 w^2 / (4 s (s^2 + w^2)), over the segment's span
    span = T[-1] - T0
    rms = A * math.sqrt(W**2 / (4 * SIG * (SIG**2 + W**2)) / span)
    assert vib["p_mz"]["rms"] == pytest.approx(rms, rel=1e-6)
    # alpha settles to the tilt alpha_r: peak B at the move, settling at the last 2 % crossing of e^{-st} cos wt
    span_alpha = B * math.exp(-SIG * span) * math.cos(W * span)  # what is left at the segment's end
    assert vib["alpha_m"]["final"] == pytest.approx(ALPHA_R + span_alpha, abs=1e-15)
    assert vib["alpha_m"]["peak"] == pytest.approx(B - span_alpha, rel=1e-12)
    g = lambda s: np.exp(-SIG * s) * np.cos(W * s)  # noqa: E731
    assert vib["alpha_m"]["settling_time"] == pytest.approx(_last_crossing(g, 0.02, math.log(50.0) / SIG), abs=2e-5)
    # beta never moves: settles at 0 with zero peak and RMS
    assert vib["beta_m"] == {"settling_time": 0.0, "peak": 0.0, "rms": 0.0, "final": 0.0}
    # the hold segment: nothing moves
    assert m["moves"][0]["vibration"]["p_mz"]["settling_time"] == 0.0


def test_undamped_vibration_does_not_settle():
    x = np.zeros((N, 12))
    x[:, 0] = 1e-3 * np.sin(2 * math.pi * 1.3 * T)
    m = compute_metrics(_run(x=x, moves=[(0.0, 0.0)]))
    assert m["moves"][0]["vibration"]["p_mz"]["settling_time"] is None


def test_settling_time_helper_edge_cases():
    t = np.arange(5) * 0.1
    assert settling_time(t, np.zeros(5), 0.1, 0.0) == 0.0
    assert settling_time(t, np.array([1.0, 1.0, 1.0, 1.0, 1.0]), 0.1, 0.0) is None
    # crossing at 0.15 s (linear between 1.0 at 0.1 s and 0.0 at 0.2 s, bound 0.5); hold 0.25 s <= 0.4 - 0.15
    assert settling_time(t, np.array([1.0, 1.0, 0.0, 0.0, 0.0]), 0.5, 0.0, hold=0.25) == pytest.approx(0.15)
    assert settling_time(t, np.array([1.0, 1.0, 0.0, 0.0, 0.0]), 0.5, 0.0, hold=0.3) is None


def test_iae_of_known_errors():
    x = np.zeros((N, 12))
    ref = np.zeros((N, 3))
    tau = np.clip(T - T0, 0.0, None)
    on = T >= T0 - 1e-9
    x[:, 10] = np.where(on, TARGET * (1 - np.exp(-tau / TAU)), 0.0)
    ref[:, 0] = np.where(on, TARGET, 0.0)
    x[:, 6] = -0.1 * np.sin(2 * math.pi * T)  # theta_p1 error 0.1 sin(2 pi t), ref 0
    ref[:, 2] = 0.05  # theta_p2 constant error
    m = compute_metrics(_run(x=x, ref=ref))
    end = T[-1]
    # the step counts from its own sample: int_{0.5}^{9.99} 0.15 e^{-(t-0.5)/tau} dt
    assert m["iae"]["p_s"] == pytest.approx(0.15 * TAU * (1 - math.exp(-(end - T0) / TAU)), rel=2e-4)
    # int_0^{9.99} |0.1 sin 2 pi t| dt = 0.1 (10 * 2/pi - (1 - cos(2 pi 0.01)) / (2 pi))
    iae1 = 0.1 * (10 * 2 / math.pi - (1 - math.cos(2 * math.pi * 0.01)) / (2 * math.pi))
    assert m["iae"]["theta_p1"] == pytest.approx(iae1, rel=5e-4)
    assert m["iae"]["theta_p2"] == pytest.approx(0.05 * end, rel=1e-12)


def test_effort_and_saturation_durations():
    u = np.zeros((N, 3))
    tau_d = np.zeros((N, 2))
    tau_d[400:405, 0] = 0.5  # a pulse disturbance: not control effort
    u[:, 0] = 2.0 + tau_d[:, 0]
    u[:, 1] = np.where(T < 2.5, -1.0, 0.0)
    u[:, 2] = np.where(T < 5.0 - 1e-9, 10.0, 0.0)
    u_cmd = np.zeros((N, 3))
    u_cmd[(T >= 1.0 - 1e-9) & (T < 1.5 - 1e-9), 0] = 5.0  # 50 samples beyond u_max = 3
    u_cmd[:, 1] = -3.0  # exactly at the bound: not beyond
    u_cmd[(T >= 2.0 - 1e-9) & (T < 2.25 - 1e-9), 1] = -4.0  # 25 samples
    u_cmd[:, 2] = np.nan  # an unused channel
    m = compute_metrics(_run(u=u, u_cmd=u_cmd, tau_d=tau_d))
    assert m["duration"] == pytest.approx(10.0, rel=1e-12)
    e = m["effort"]
    assert e["tau_p1"]["integral_u2"] == pytest.approx(4.0 * 10.0, rel=1e-12)
    assert e["tau_p1"]["rms"] == pytest.approx(2.0, rel=1e-12)
    assert e["tau_p2"]["integral_u2"] == pytest.approx(1.0 * 2.5, rel=1e-12)
    assert e["tau_p2"]["rms"] == pytest.approx(math.sqrt(0.25), rel=1e-12)
    assert e["f_s"]["integral_u2"] == pytest.approx(100.0 * 5.0, rel=1e-12)
    assert e["f_s"]["rms"] == pytest.approx(math.sqrt(50.0), rel=1e-12)
    s = m["saturation_time"]
    assert s["tau_p1"] == pytest.approx(0.5, rel=1e-9)
    assert s["tau_p2"] == pytest.approx(0.25, rel=1e-9)
    assert s["f_s"] == 0.0


def test_end_effector_errors():
    run = _paper_like_run()  # p_e = o + [0, 1 mm, p_s + p_mz]
    m = compute_metrics(run, params=P)
    ee = m["end_effector"]
    assert ee["target_source"] == "params" and ee["offset"] == pytest.approx(OFFSET.tolist(), abs=0)
    dz = run.x[-1, 10] - TARGET + run.x[-1, 0]
    assert ee["final_error_xyz"] == pytest.approx([0.0, 1e-3, dz], abs=1e-15)
    assert ee["final_error"] == pytest.approx(math.hypot(1e-3, dz), rel=1e-12)
    # the platform's own error: sqrt(1 mm^2 + p_mz^2), largest at the p_mz peak
    peak = A * math.exp(-SIG * 0.2) * math.sin(W * 0.2)
    assert ee["max_platform_error"] == pytest.approx(math.hypot(1e-3, peak), rel=1e-9)
    mv = m["moves"][1]["end_effector"]
    assert mv["final_error"] == pytest.approx(math.hypot(1e-3, dz), rel=1e-12)
    # after the slider settles (first sample at or after t0 + tau ln 50), the z error is p_s - target + p_mz
    t_s = T0 + m["moves"][1]["slider"]["settling_time"]
    after = T >= t_s - 1e-9
    ez = run.x[after, 10] - TARGET + run.x[after, 0]
    assert mv["max_error"] == pytest.approx(float(np.max(np.hypot(1e-3, ez))), rel=1e-12)
    k = int(np.argmax(after))
    assert k == math.ceil((T0 + TAU * math.log(50.0)) / TS - 1e-9)
    # the hold segment: only the 1 mm offset
    assert m["moves"][0]["end_effector"]["max_error"] == pytest.approx(1e-3, rel=1e-12)
    # without params the offset comes from the first sample, which already holds the 1 mm
    ee0 = compute_metrics(run)["end_effector"]
    assert ee0["target_source"] == "initial-sample"
    assert ee0["final_error_xyz"] == pytest.approx([0.0, 0.0, dz], abs=1e-15)


def test_json_serialisable_and_summary():
    m = compute_metrics(_paper_like_run(), params=P)
    text = json.dumps(m, allow_nan=False)
    assert json.loads(text) == m
    s = metrics_summary(m)
    assert "move 1 at 0.50 s" in s and "slider settles 1.17 s" in s and "IAE" in s
    assert "not settled" in metrics_summary(
        compute_metrics(_run(x=np.column_stack([1e-3 * np.sin(9 * T)] + [np.zeros(N)] * 11), moves=[(0.0, 0.0)]))
    )


def test_bad_arguments():
    with pytest.raises(ValueError, match="band"):
        compute_metrics(_paper_like_run(), band=0.0)
    with pytest.raises(ValueError, match="hold"):
        compute_metrics(_paper_like_run(), hold=-1.0)


def test_until_truncates_the_analysis():
    u = np.zeros((N, 3))
    u[:, 0] = 2.0
    ref = np.zeros((N, 3))
    ref[:, 2] = 0.05
    m = compute_metrics(_run(u=u, ref=ref), until=5.0)
    assert m["samples"] == 501 and m["until"] == 5.0
    assert m["duration"] == pytest.approx(5.01, rel=1e-12)  # 501 samples held Ts each
    assert m["effort"]["tau_p1"]["integral_u2"] == pytest.approx(4.0 * 5.01, rel=1e-12)
    assert m["iae"]["theta_p2"] == pytest.approx(0.05 * 5.0, rel=1e-12)
    assert [mv["t_end"] for mv in m["moves"]] == pytest.approx([0.49, 5.0])
    assert len(compute_metrics(_run(), until=0.2)["moves"]) == 1
    with pytest.raises(ValueError, match="until"):
        compute_metrics(_run(), until=math.nan)


def test_round_off_vibration_has_no_settling_time():
    x = np.zeros((N, 12))
    x[:, 4] = 1e-16 * np.sin(9 * T)  # a symmetric run's beta_m: round-off only
    x[:, 0] = 1e-6 * np.exp(-T)  # 1 um: above the 1e-9 floor
    m = compute_metrics(_run(x=x, moves=[(0.0, 0.0)]))
    vib = m["moves"][0]["vibration"]
    assert vib["beta_m"]["settling_time"] == 0.0
    # about its final value f = e^{-9.99} (x 1 um): e^{-t} - f = 0.02 (1 - f)
    f = math.exp(-T[-1])
    assert vib["p_mz"]["settling_time"] == pytest.approx(-math.log(0.02 * (1 - f) + f), abs=2e-5)
    # with a floor above its peak, p_mz never leaves the band either
    assert (
        compute_metrics(_run(x=x, moves=[(0.0, 0.0)]), atol=1e-5)["moves"][0]["vibration"]["p_mz"]["settling_time"]
        == 0.0
    )
    with pytest.raises(ValueError, match="atol"):
        compute_metrics(_run(), atol=-1.0)
