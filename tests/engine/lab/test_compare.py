"""Model-vs-measurement comparison on synthetic signals whose every residual is known (umm_engine/lab/compare.py)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from umm_engine.lab.compare import CompareSettings, compare_signals

FS = 100.0
N = 2000  # 20 s
T = np.arange(N) / FS


def _y(f: float = 0.5, amp: float = 1.0) -> np.ndarray:
    """A measured output with a whole number of periods over the record (mean exactly 0)."""
    return amp * np.sin(2 * np.pi * f * T)


def _quiet_inputs() -> dict[str, np.ndarray]:
    return {"tau_p1": np.zeros(N), "tau_p2": np.zeros(N), "p_s": np.zeros(N)}


def _min_jerk(t0: float, t1: float, d: float) -> np.ndarray:
    s = np.clip((T - t0) / (t1 - t0), 0, 1)
    return d * (10 * s**3 - 15 * s**4 + 6 * s**5)


def test_fit_percent_is_matlab_compare_exactly() -> None:
    # y = sin over 10 whole periods: ||y - mean y|| = sqrt(N / 2); residual a constant c: ||e|| = |c| sqrt(N)
    c = 0.1
    y = _y()
    z = 1e-3 * _y(1.0)
    rep = compare_signals(T, {"theta_p1": y, "p_mz": z}, {"theta_p1": y - c, "p_mz": z + 0.5 * z}, _quiet_inputs())
    nrmse = c * math.sqrt(N) / math.sqrt(N / 2)  # = c sqrt 2
    ch = rep.channels["theta_p1"]
    assert ch.nrmse == pytest.approx(nrmse, rel=1e-12)
    assert ch.fit_percent == pytest.approx(100 * (1 - c * math.sqrt(2)), rel=1e-12)
    assert ch.rms == pytest.approx(c, rel=1e-12)
    assert ch.peak == pytest.approx(c, rel=1e-12)
    assert ch.mean == pytest.approx(c, rel=1e-12)
    # predicted = 1.5 y (mean 0): ||e|| / ||y|| = 0.5 exactly, fit 50 %
    assert rep.channels["p_mz"].fit_percent == pytest.approx(50.0, rel=1e-12)
    assert rep.mean_nrmse == pytest.approx((nrmse + 0.5) / 2, rel=1e-12)
    assert rep.fit_percent == {"theta_p1": ch.fit_percent, "p_mz": rep.channels["p_mz"].fit_percent}
    assert rep.metrics()["nrmse"] == pytest.approx(rep.mean_nrmse)
    perfect = compare_signals(T, {"theta_p1": y}, {"theta_p1": y}, _quiet_inputs())
    assert perfect.channels["theta_p1"].fit_percent == 100.0
    assert perfect.channels["theta_p1"].whiteness.white
    assert math.isnan(perfect.channels["theta_p1"].spectrum.peak_hz)
    assert list(rep.channels) == ["theta_p1", "p_mz"]  # measured's order


def test_constant_measurement_has_no_nrmse_and_is_left_out_of_the_mean() -> None:
    y = _y()
    rep = compare_signals(
        T, {"theta_p1": y, "beta_m": np.zeros(N)}, {"theta_p1": 0.9 * y, "beta_m": np.full(N, 1e-4)}, _quiet_inputs()
    )
    assert math.isnan(rep.channels["beta_m"].nrmse)
    assert rep.mean_nrmse == pytest.approx(0.1)
    d = json.loads(json.dumps(rep.as_dict(), allow_nan=False))
    assert d["nrmse"]["beta_m"] is None


def test_white_noise_residual_passes_whiteness_for_most_seeds() -> None:
    passed = uncorrelated = 0
    seeds = range(20)
    for seed in seeds:
        rng = np.random.default_rng(seed)
        y = _y()
        inputs = {
            "tau_p1": rng.normal(0, 0.01, N),
            "tau_p2": np.convolve(rng.normal(0, 0.01, N), np.ones(20), "same"),
            "p_s": _min_jerk(5, 7, -0.15),
        }
        rep = compare_signals(T, {"theta_p1": y}, {"theta_p1": y - rng.normal(0, 1e-3, N)}, inputs)
        w = rep.channels["theta_p1"].whiteness
        assert w.bound == pytest.approx(2.58 / math.sqrt(N))
        assert w.autocorr[0] == pytest.approx(1.0)
        assert w.lags.tolist() == list(range(26))
        passed += w.white
        uncorrelated += not any(c.significant for c in w.cross.values())
        assert set(w.cross) == {"tau_p1", "tau_p2", "dp_s"}  # p_s enters as its velocity
    assert passed >= 17
    assert uncorrelated >= 17


def test_sinusoidal_residual_fails_whiteness_and_its_peak_matches_the_nearest_mode() -> None:
    rng = np.random.default_rng(1)
    f_err = 2.3
    y = _y()
    e = 0.01 * np.sin(2 * np.pi * f_err * T + 0.3) + rng.normal(0, 2e-3, N)
    rep = compare_signals(T, {"alpha_m": y}, {"alpha_m": y - e}, _quiet_inputs(), modes_hz=[0.0, 0.8, 2.25, 5.0])
    ch = rep.channels["alpha_m"]
    assert not ch.whiteness.white
    assert ch.whiteness.verdict.startswith("not white")
    s = ch.spectrum
    assert s.resolution_hz == pytest.approx(0.1)  # 10 s Welch segments
    assert abs(s.peak_hz - f_err) <= s.resolution_hz
    assert s.nearest_mode_hz == 2.25
    assert s.mode_distance_hz == pytest.approx(abs(s.peak_hz - 2.25))
    assert s.mode_distance_percent == pytest.approx(100 * abs(s.peak_hz - 2.25) / 2.25)
    assert s.matches_mode
    assert s.peak_share > 0.5
    assert rep.modes_hz == (0.8, 2.25, 5.0)  # the 0 Hz pole is no vibration mode
    # no modes given: no match, still a peak
    bare = compare_signals(T, {"alpha_m": y}, {"alpha_m": y - e}, _quiet_inputs())
    assert bare.channels["alpha_m"].spectrum.nearest_mode_hz is None
    assert abs(bare.channels["alpha_m"].spectrum.peak_hz - f_err) <= s.resolution_hz


@pytest.mark.parametrize("given_velocity", [True, False])
def test_residual_following_velocity_sign_is_the_coulomb_fingerprint(given_velocity: bool) -> None:
    rng = np.random.default_rng(2)
    w = 2 * np.pi * 0.7
    y = 0.1 * np.sin(w * T) + 0.03 * np.sin(2.9 * w * T)
    v = 0.1 * w * np.cos(w * T) + 0.03 * 2.9 * w * np.cos(2.9 * w * T)
    c = 0.004
    e = c * np.sign(v) + rng.normal(0, 1e-3, N)
    vel = {"dtheta_p2": v} if given_velocity else None
    rep = compare_signals(T, {"theta_p2": y + rng.normal(0, 1e-4, N)}, {"theta_p2": y - e}, _quiet_inputs(), vel)
    vs = rep.channels["theta_p2"].velocity_sign
    assert vs.significant and vs.z > 0
    assert vs.velocity == ("dtheta_p2" if given_velocity else "d/dt theta_p2")
    assert vs.amplitude == pytest.approx(c, rel=0.1)
    assert vs.coefficient == pytest.approx(c, rel=0.15)
    assert vs.mean_positive == pytest.approx(c, rel=0.15)
    assert vs.mean_negative == pytest.approx(-c, rel=0.15)
    assert not rep.channels["theta_p2"].amplitude.significant
    assert "Coulomb" in rep.summary()


def test_cubic_residual_is_the_nonlinear_stiffness_fingerprint() -> None:
    rng = np.random.default_rng(3)
    w = 2 * np.pi * 0.7
    y = 4e-3 * np.sin(w * T) * (1 + 0.5 * np.sin(2 * np.pi * 0.05 * T))  # amplitude varies 2-6 mm
    k = 2e3  # residual k y^3: 0.43 mm at 6 mm
    e = k * y**3 + rng.normal(0, 2e-5, N)
    rep = compare_signals(T, {"p_mz": y}, {"p_mz": y - e}, _quiet_inputs())
    a = rep.channels["p_mz"].amplitude
    assert a.significant and a.z > 0
    assert a.cubic == pytest.approx(k, rel=0.05)
    assert abs(a.linear) < 0.05 * k * 4e-3**2
    assert all(np.diff(a.bin_amplitude) > 0)
    assert all(np.diff(a.bin_residual) > 0)  # e sgn(y) grows with |y|
    assert a.bin_residual[-1] / a.bin_residual[-2] > (a.bin_amplitude[-1] / a.bin_amplitude[-2]) ** 2
    assert not rep.channels["p_mz"].velocity_sign.significant


def test_white_residual_shows_no_fingerprint() -> None:
    rng = np.random.default_rng(4)
    y = 0.1 * np.sin(2 * np.pi * 0.7 * T)
    rep = compare_signals(T, {"theta_p1": y}, {"theta_p1": y - rng.normal(0, 1e-3, N)}, _quiet_inputs())
    ch = rep.channels["theta_p1"]
    assert not ch.velocity_sign.significant
    assert not ch.amplitude.significant
    assert "Fingerprints: none" in rep.summary()


def test_delayed_copy_of_an_input_shows_cross_correlation_at_its_lag() -> None:
    rng = np.random.default_rng(5)
    lag = 7
    tau1 = rng.normal(0, 0.01, N)
    tau2 = rng.normal(0, 0.01, N)
    e = np.zeros(N)
    e[lag:] = 0.05 * tau1[:-lag]  # residual = input delayed by 7 samples
    e += rng.normal(0, 5e-4, N)
    y = _y()
    inputs = {"tau_p1": tau1, "tau_p2": tau2, "p_s": np.zeros(N)}
    rep = compare_signals(T, {"theta_p1": y}, {"theta_p1": y - e}, inputs)
    w = rep.channels["theta_p1"].whiteness
    assert set(w.cross) == {"tau_p1", "tau_p2"}  # a constant p_s: no dp_s to correlate with
    c = w.cross["tau_p1"]
    assert c.significant
    assert c.peak_lag == lag
    assert c.peak_value > 0.5
    assert c.values[list(c.lags).index(lag)] == c.peak_value
    assert c.bound == pytest.approx(2.58 / math.sqrt(N))
    assert not w.cross["tau_p2"].significant
    assert "correlated with input tau_p1 at lag 7 (0.070 s)" in w.verdict
    assert "tau_p2" not in w.verdict


def _activity_case(burst_at: float) -> tuple[dict, dict, dict]:
    rng = np.random.default_rng(6)
    p_s = _min_jerk(4.5, 6.5, -0.15)
    tau1 = 0.004 * np.sin(2 * np.pi * 3.1 * T) + np.where((T >= 12.0) & (T < 12.05), 0.05, 0.0)
    tau2 = 0.004 * np.sin(2 * np.pi * 4.3 * T)
    theta = 0.05 * np.sin(2 * np.pi * 0.9 * T)
    pmz = 2e-3 * np.sin(2 * np.pi * 1.3 * T)
    e_theta = rng.normal(0, 5e-4, N)
    e_pmz = rng.normal(0, 2e-5, N)
    burst = (T >= burst_at) & (T < burst_at + 0.5)
    e_pmz[burst] += 4e-4 * np.sin(2 * np.pi * 6 * T[burst])  # on the small-scale channel
    measured = {"theta_p1": theta, "p_mz": pmz}
    predicted = {"theta_p1": theta - e_theta, "p_mz": pmz - e_pmz}
    return measured, predicted, {"tau_p1": tau1, "tau_p2": tau2, "p_s": p_s}


@pytest.mark.parametrize(
    ("burst_at", "activity"), [(5.2, "slider moving"), (12.3, "after a pendulum impulse"), (16.2, "at rest")]
)
def test_worst_window_contains_the_burst_and_names_the_activity(burst_at: float, activity: str) -> None:
    measured, predicted, inputs = _activity_case(burst_at)
    rep = compare_signals(T, measured, predicted, inputs, window_s=1.0, n_windows=3)
    assert len(rep.windows) == 3
    w = rep.windows[0]
    assert w.start_s <= burst_at + 1e-9 and burst_at + 0.5 <= w.end_s + 1e-9
    assert w.end_s - w.start_s == pytest.approx(1.0)
    assert w.activity == activity
    assert w.channel == "p_mz"
    assert w.share > 0.3 and w.intensity > 5
    assert sum(w.channel_shares.values()) == pytest.approx(1.0)
    if activity == "after a pendulum impulse":
        assert w.impulse == "tau_p1" and w.impulse_time_s == pytest.approx(12.0)
    else:
        assert w.impulse is None
    assert (w.max_slider_speed > 0.05) == (activity == "slider moving")
    for a, b in itertools.pairwise(rep.windows):  # largest first, no overlap
        assert a.share >= b.share
    starts = sorted(x.start_s for x in rep.windows)
    assert all(b - a >= 1.0 - 1e-9 for a, b in itertools.pairwise(starts))
    assert "after a pendulum impulse" not in rep.windows[0].activity or activity != "at rest"


def test_thresholds_are_parameters() -> None:
    measured, predicted, inputs = _activity_case(12.3)
    rep = compare_signals(T, measured, predicted, inputs, settings=CompareSettings(torque_threshold=0.1))
    assert rep.windows[0].activity == "at rest"  # the 0.05 N m impulse is below 0.1 N m
    assert rep.torque_thresholds == {"tau_p1": 0.1, "tau_p2": 0.1}
    auto = compare_signals(T, measured, predicted, inputs)
    # 3.5 robust sigma of a 0.004 N m sine (median |A sin| = A sin 45 deg); the 0.01 N m floor for a quiet input
    assert auto.torque_thresholds["tau_p1"] == pytest.approx(3.5 * 1.4826 * 0.004 * math.sin(math.pi / 4), rel=0.02)
    quiet = compare_signals(T, measured, predicted, {**inputs, "tau_p2": np.zeros(N)})
    assert quiet.torque_thresholds["tau_p2"] == 0.01
    measured, predicted, inputs = _activity_case(5.2)
    fast = compare_signals(T, measured, predicted, inputs, settings=CompareSettings(slider_speed_threshold=1.0))
    assert fast.windows[0].activity == "at rest"
    assert fast.settings.slider_speed_threshold == 1.0
    with pytest.raises(ValueError, match="window_s"):
        CompareSettings(window_s=0)


def test_report_is_json_and_has_a_summary() -> None:
    measured, predicted, inputs = _activity_case(5.2)
    rep = compare_signals(T, measured, predicted, inputs, modes_hz=[0.9, 1.4, 6.1])
    d = json.loads(json.dumps(rep.as_dict(), allow_nan=False))
    assert set(d["channels"]) == {"theta_p1", "p_mz"}
    assert d["mean_nrmse"] == pytest.approx(rep.mean_nrmse)
    assert d["windows"][0]["activity"] == "slider moving"
    assert "freqs" not in d["channels"]["p_mz"]["spectrum"]
    full = json.loads(json.dumps(rep.as_dict(arrays=True), allow_nan=False))
    assert len(full["channels"]["p_mz"]["spectrum"]["freqs"]) == len(rep.channels["p_mz"].spectrum.freqs)
    assert len(full["channels"]["p_mz"]["whiteness"]["cross"]["tau_p1"]["values"]) == 51
    text = rep.summary()
    for word in ("theta_p1", "p_mz", "slider moving", "NRMSE", "mode 6.10 Hz"):
        assert word in text


def test_bad_inputs_are_refused_with_names() -> None:
    y = _y()
    with pytest.raises(ValueError, match="no channel"):
        compare_signals(T, {"theta_p1": y}, {"theta_p2": y}, {})
    with pytest.raises(ValueError, match=r"predicted\['theta_p1'\]: shape"):
        compare_signals(T, {"theta_p1": y}, {"theta_p1": y[:-1]}, {})
    bad = y.copy()
    bad[40] = np.nan
    with pytest.raises(ValueError, match=r"not finite at sample 40 \(t = 0.4 s\)"):
        compare_signals(T, {"theta_p1": y}, {"theta_p1": bad}, {})
    t = T.copy()
    t[100:] += 0.005
    with pytest.raises(ValueError, match="irregular sampling at sample 100"):
        compare_signals(t, {"theta_p1": y}, {"theta_p1": y}, {})
