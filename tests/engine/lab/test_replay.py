"""Replay of measured inputs through the model (umm_engine/lab/replay.py): the shared rig files to the noise, the
documented hidden effect, simulator runs reproduced, compiled vs Python paths, transforms, K-step prediction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from umm_engine.control.design import make_controller
from umm_engine.lab.catalog import ActiveEffect, CustomEffect, LabModel, lag_series
from umm_engine.lab.measurement import Measurement, load_measurement, measurement_from_arrays, sidecar_path
from umm_engine.lab.nrmse import fit_percent
from umm_engine.lab.replay import Replayer, replay
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1
from umm_engine.sim import scenarios
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings, SliderDrive
from umm_engine.sim.simulate import run_closed_loop

DATA = Path("/work/shared/data")


@pytest.fixture(scope="module")
def nominal() -> Measurement:
    return load_measurement(DATA / "rig-sample-nominal.csv")


@pytest.fixture(scope="module")
def sample_b() -> Measurement:
    return load_measurement(DATA / "rig-sample-b.csv")


def _sim(mode: str, duration: float, plant: Model | None = None, scenario: str = "paper-4.1"):
    sc = scenarios.build(scenario)
    nominal_model = sc.nominal_model()
    ctrl = make_controller("open-loop", nominal_model, 0.0)
    return run_closed_loop(
        plant or sc.plant_model(),
        nominal_model,
        ctrl,
        sc.moves,
        sc.pulses,
        SimSettings(duration=duration, slider=SliderDrive(mode=mode)),
    )


def _as_measurement(run, mode: str, position: tuple[float, float] = (0.0, 0.0)) -> Measurement:
    cols = run.columns()
    return measurement_from_arrays(
        cols["t"], cols, slider_mode=mode, load_mass_kg=table1().load_mass, p_mx=position[0], p_my=position[1]
    )


@pytest.fixture(scope="module")
def force_run():
    """Sec. 4.1 at the frame centre, force-driven slider (beta_m is not excited there)."""
    return _sim("force", 3.0)


@pytest.fixture(scope="module")
def stepper_run():
    """Sec. 4.3 off-centre (cable couplings excite every channel), the rig's stepper."""
    return _sim("stepper", 3.0, scenario="paper-4.3-pos1")


def _stepper_meas(run) -> Measurement:
    return _as_measurement(run, "kinematic", scenarios.POS1)


def _friction(torque: float) -> tuple[ActiveEffect, ...]:
    return (ActiveEffect("pendulum_coulomb_friction", {"torque": torque}),)


def test_fit_percent_is_matlabs_definition() -> None:
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, 1.5)) == pytest.approx(0.0)
    assert fit_percent(y, y + 0.1) == pytest.approx(100 * (1 - 0.2 / np.sqrt(5)))


def test_nominal_rig_file_is_explained_to_within_its_noise(nominal: Measurement) -> None:
    """The README: 1 % Gaussian noise per channel, so the attainable fit is about 99 %."""
    r = replay(nominal, LabModel.for_measurement(nominal))
    fits = r.fit_percent(nominal)
    print("nominal fit %:", {c: round(v, 3) for c, v in fits.items()})
    assert set(fits) == {"p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2"}
    assert min(fits.values()) > 98.9, fits
    # the residual is at the noise level: its rms is about 1 % of each channel's std
    for c, e in r.residuals(nominal).items():
        assert np.std(e) < 0.0115 * np.std(nominal.columns[c]), c
    # the initial state is estimated, not assumed: the README says the record starts at rest at equilibrium
    assert np.all(np.abs(r.x0[[0, 2, 4, 6, 8]]) < 5e-4) and np.abs(r.x0[[1, 3, 5, 7, 9]]).max() < 0.05


def test_hidden_pendulum_friction_explains_sample_b(sample_b: Measurement) -> None:
    rp = Replayer(sample_b)
    base = LabModel.for_measurement(sample_b)
    without = rp.run(base).fit_percent(sample_b)
    with_ = rp.run(LabModel.for_measurement(sample_b, effects=_friction(0.01))).fit_percent(sample_b)
    print("rig-sample-b fit % without:", {c: round(v, 2) for c, v in without.items()})
    print("rig-sample-b fit % with pendulum_coulomb_friction 0.01 N m:", {c: round(v, 3) for c, v in with_.items()})
    assert min(with_.values()) > 98.8, with_
    assert all(with_[c] > without[c] + 5 for c in with_), (with_, without)
    assert np.mean([100 - v for v in without.values()]) > 20 * np.mean([100 - v for v in with_.values()])
    # and the nominal file does not want the friction
    assert base.effects == ()


def test_force_mode_replay_of_a_simulator_csv_reproduces_its_states(tmp_path: Path, force_run) -> None:
    path = tmp_path / "run.csv"
    path.write_text(force_run.to_csv())
    sidecar_path(path).write_text(json.dumps({"slider_mode": "force", "load_mass_kg": 1.343}))
    meas = load_measurement(path)
    r = replay(meas)  # initial state estimated from the file
    scale = np.abs(force_run.x).max(axis=0) + 1e-3
    err = np.abs(r.x - force_run.x).max(axis=0)
    assert np.all(err < 1e-6 * scale), err / scale
    np.testing.assert_allclose(r.f_s, force_run.u[:, 2], rtol=1e-9)
    assert r.channels == meas.output_channels and "p_s" in r.channels
    fits = r.fit_percent(meas)
    assert all(fits[c] > 99.9999 for c in fits if np.std(meas.columns[c]) > 1e-9), fits  # beta_m stays ~0 here


def test_replay_matches_the_engine_simulating_pendulum_friction() -> None:
    """Sign and magnitude of the compiled friction against the physical Model of the same effects (the simulator's
    generic path), with and without input effects: the simulator streams them, the replay applies the series."""
    effects = _friction(0.01)
    run = _sim("force", 1.5, plant=Model(table1(), effects))
    meas = _as_measurement(run, "force")
    r = replay(meas, LabModel(table1(), effects), x0=run.x[0])
    np.testing.assert_allclose(r.x, run.x, rtol=0, atol=1e-10)
    r0 = replay(meas, LabModel(table1()), x0=run.x[0])
    assert np.abs(r0.x[:, 7] - run.x[:, 7]).max() > 1e-2  # without it the pendulums move differently
    inputs = (
        ActiveEffect("torque_gain_error", {"gain": 0.9}),
        ActiveEffect("actuator_lag", {"tau": 0.015}),
        ActiveEffect("input_delay", {"delay": 0.013}),
    )
    plant = Model(table1(), (*effects, *inputs))
    run = _sim("force", 1.5, plant=plant)
    assert not run.meta["compiled"]
    meas = _as_measurement(run, "force")  # the commanded inputs, as the rig records them
    r = replay(meas, LabModel(table1(), (*effects, *inputs)), x0=run.x[0])
    np.testing.assert_allclose(r.x, run.x, rtol=0, atol=1e-10)
    acting = SimPlant(plant, run.x[0], SimSettings(duration=1.5))
    for s in range(len(run.t) - 1):
        f = acting.step(run.u[s] - np.r_[run.tau_d[s], 0.0], *run.tau_d[s])
        assert f == pytest.approx(r.u[s, 2], abs=1e-12)  # the f_s that acted: the plant's stream = the series
    r1 = replay(meas, LabModel(table1(), effects), x0=run.x[0])
    assert np.abs(r1.x[:, 7] - run.x[:, 7]).max() > 1e-3  # the input effects act


def test_kinematic_replay_imposes_p_s_and_returns_the_drive_force() -> None:
    """Force-mode replay of a smooth f_s, then the same motion replayed with its p_s imposed."""
    n = 300
    t = np.arange(n) * 0.01
    f_s = 3.0 * np.sin(2 * np.pi * 0.5 * t) + 1.0 * np.sin(2 * np.pi * 1.3 * t)
    zeros = np.zeros(n)
    cols = {
        "tau_p1": 0.02 * np.sin(2 * np.pi * 2 * t),
        "tau_p2": zeros,
        "f_s": f_s,
        "p_s": zeros,
        "p_mz": zeros,
        "alpha_m": zeros,
        "beta_m": zeros,
        "theta_p1": zeros,
        "theta_p2": zeros,
    }
    model = LabModel(table1())
    forced = replay(measurement_from_arrays(t, cols, slider_mode="force"), model, x0=np.zeros(12))
    x = forced.x
    names = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s")
    cols_k = dict(cols, **{c: x[:, 2 * i] for i, c in enumerate(names)})
    meas_k = measurement_from_arrays(t, cols_k, slider_mode="kinematic")
    kin = replay(meas_k, model, x0=np.zeros(12))
    np.testing.assert_allclose(kin.x[:, 10], meas_k.columns["p_s"], rtol=0, atol=1e-15)  # imposed at the samples
    scale = np.abs(x).max(axis=0)
    err = np.abs(kin.x - x).max(axis=0)
    print("kinematic vs force replay, max error / max value:", np.array2string(err / scale, precision=1))
    # the force replay holds f_s per sample, so its slider acceleration is a staircase the C2 spline smooths:
    # positions agree to 1e-3 of their range, velocities (the fast platform ones feel the steps) to 1e-2
    assert np.all(err[0:12:2] < 1e-3 * scale[0:12:2]), err / scale
    assert np.all(err[1:12:2] < 1e-2 * scale[1:12:2]), err / scale
    e = kin.f_s[1:-1] - f_s[1:-1]
    assert np.sqrt(np.mean(e**2)) < 5e-3 * np.sqrt(np.mean(f_s**2))
    assert np.all(np.isnan(kin.u[:, 2]))


def test_stepper_run_replays_in_kinematic_mode(stepper_run) -> None:
    meas = _stepper_meas(stepper_run)
    r = replay(meas)  # LabModel.for_measurement: the off-centre stiffness and couplings from p_mx, p_my
    fits = r.fit_percent(meas)
    assert min(fits.values()) > 99.99, fits
    assert np.abs(r.x[:, 0] - stepper_run.x[:, 0]).max() < 1e-4 * np.abs(stepper_run.x[:, 0]).max()


FORCE_EFFECTS = {
    "pendulum_coulomb_friction": (
        {"torque": 0.02},
        lambda x, v: np.array([0, 0, 0, v["torque"] * np.tanh(x[7] / 0.01), v["torque"] * np.tanh(x[9] / 0.01), 0]),
    ),
    "slider_coulomb_friction": (
        {"force": 3.0},
        lambda x, v: np.array([0, 0, 0, 0, 0, v["force"] * np.tanh(x[11] / 0.001)]),
    ),
    "cubic_stiffness_z": ({"k3": 2e7}, lambda x, v: np.array([v["k3"] * x[0] ** 3, 0, 0, 0, 0, 0])),
    "cubic_stiffness_alpha": ({"k3": 5e5}, lambda x, v: np.array([0, v["k3"] * x[2] ** 3, 0, 0, 0, 0])),
    "cross_stiffness_z_beta": ({"k": 200.0}, lambda x, v: np.array([v["k"] * x[4], 0, v["k"] * x[0], 0, 0, 0])),
    "quadratic_damping_z": ({"c": 2000.0}, lambda x, v: np.array([v["c"] * abs(x[1]) * x[1], 0, 0, 0, 0, 0])),
}


@pytest.mark.parametrize("name", list(FORCE_EFFECTS))
def test_compiled_force_effects_equal_the_same_effect_as_a_user_function(name: str, force_run) -> None:
    values, formula = FORCE_EFFECTS[name]
    meas = _as_measurement(force_run, "force").slice(40, 120)  # the slider move: every term is exercised
    x0 = force_run.x[40]
    compiled = replay(meas, LabModel(table1(), (ActiveEffect(name, values),)), x0=x0)
    from umm_engine.lab.catalog import CATALOG

    user = CustomEffect(f"user_{name}", lambda t, x, u, p, f=formula: f(x, p), CATALOG[name].params)
    python = replay(meas, LabModel(table1(), (user.activate(**values),)), x0=x0)
    assert compiled.compiled and not python.compiled
    np.testing.assert_allclose(python.x, compiled.x, rtol=0, atol=1e-12 * (1 + np.abs(compiled.x).max()))
    off = replay(meas, LabModel(table1()), x0=x0)
    assert np.abs(off.x - compiled.x).max() > 1e-7  # the effect does act


def test_python_path_equals_compiled_path_including_horizon(stepper_run) -> None:
    meas = _stepper_meas(stepper_run).slice(40, 100)
    model = LabModel.for_measurement(
        meas,
        effects=(
            *_friction(0.01),
            ActiveEffect("cubic_stiffness_z", {"k3": 1e7}),
            ActiveEffect("sensor_bias", {"alpha_m": 1e-3, "p_s": 1e-4}),
        ),
    )
    x0 = stepper_run.x[40]
    for horizon in (None, 3):
        a = replay(meas, model, horizon=horizon, x0=x0, compiled=True)
        b = replay(meas, model, horizon=horizon, x0=x0, compiled=False)
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-13)
        if horizon is None:
            np.testing.assert_allclose(a.f_s, b.f_s, rtol=1e-11)
    # a user effect numba cannot compile (it calls dict) cannot be replayed compiled: the error says why
    with pytest.raises(ValueError, match=r"compiled=True: user effect 'user_zero': numba cannot compile"):
        user = CustomEffect("user_zero", lambda t, x, u, p: np.zeros(6) * len(dict(p)), ())
        replay(meas, LabModel(table1(), (user.activate(),)), compiled=True)


def test_user_effect_gets_time_state_input_and_values(force_run) -> None:
    seen = []

    def spy(t, x, u, p):
        seen.append((t, x.copy(), u.copy(), dict(p)))
        return np.zeros(6)

    from umm_engine.lab.catalog import ParamSpec

    user = CustomEffect("user_spy", spy, (ParamSpec("a", "-", 0.0, 1.0, 0.0, 0.5),))
    meas = _as_measurement(force_run, "force").slice(0, 12)
    replay(meas, LabModel(table1(), (user.activate(a=0.25),)), x0=force_run.x[0])
    ts = np.array([s[0] for s in seen])
    assert ts.min() == pytest.approx(0.0) and ts.max() == pytest.approx(0.11)
    assert all(s[3] == {"a": 0.25} for s in seen)
    np.testing.assert_allclose(seen[0][2], force_run.u[0])


def test_input_transforms_act_on_the_replayed_plant(force_run) -> None:
    meas = _as_measurement(force_run, "force")
    x0 = force_run.x[0]
    cols = {c: np.array(v) for c, v in meas.columns.items()}

    def with_inputs(tau1, tau2, f_s=None):
        new = dict(cols, tau_p1=tau1, tau_p2=tau2, f_s=cols["f_s"] if f_s is None else f_s)
        return measurement_from_arrays(meas.t, new, slider_mode="force")

    base = LabModel(table1())
    gain = replay(meas, base.with_effect("torque_gain_error", gain=1.7), x0=x0)
    ref = replay(with_inputs(1.7 * cols["tau_p1"], 1.7 * cols["tau_p2"]), base, x0=x0)
    np.testing.assert_allclose(gain.x, ref.x, rtol=0, atol=1e-14)
    delay = replay(meas, base.with_effect("input_delay", delay=0.03), x0=x0)
    shift = lambda y: np.r_[np.full(3, y[0]), y[:-3]]  # noqa: E731
    ref = replay(with_inputs(shift(cols["tau_p1"]), shift(cols["tau_p2"]), shift(cols["f_s"])), base, x0=x0)
    np.testing.assert_allclose(delay.x, ref.x, rtol=0, atol=1e-14)
    lag = replay(meas, base.with_effect("actuator_lag", tau=0.02), x0=x0)
    np.testing.assert_allclose(lag.u[:, 0], lag_series(meas.t, cols["tau_p1"], 0.02))
    np.testing.assert_allclose(lag.u[:, 2], cols["f_s"])
    ref = replay(with_inputs(lag.u[:, 0], lag.u[:, 1]), base, x0=x0)
    np.testing.assert_allclose(lag.x, ref.x, rtol=0, atol=1e-14)


def test_sensor_bias_shifts_outputs_and_the_imposed_slider(nominal: Measurement) -> None:
    rp = Replayer(nominal)
    base = LabModel.for_measurement(nominal)
    bias = {"p_mz": 2e-4, "alpha_m": -1e-3, "theta_p1": 3e-3}
    biased = base.with_effect("sensor_bias", **bias)
    a = rp.run(base)
    b = rp.run(biased, x0=a.x0)  # the same true motion, seen through biased sensors
    for c in a.channels:
        np.testing.assert_allclose(b.outputs[c] - a.outputs[c], bias.get(c, 0.0), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(b.x, a.x)
    # the estimated initial state is the measured one minus the bias
    x_a, x_b = rp.initial_state(base, "poly"), rp.initial_state(biased, "poly")
    np.testing.assert_allclose(x_a - x_b, [2e-4, 0, -1e-3, 0, 0, 0, 3e-3, 0, 0, 0, 0, 0], atol=1e-15)
    c = rp.run(base.with_effect("sensor_bias", p_s=0.005))
    np.testing.assert_allclose(c.x[:, 10], nominal.columns["p_s"] - 0.005, atol=1e-15)
    assert c.nrmse(nominal) > 2 * a.nrmse(nominal)  # a 5 mm slider offset tilts the platform visibly


def test_payload_and_stiffness_effects_act(nominal: Measurement) -> None:
    rp = Replayer(nominal)
    base = LabModel.for_measurement(nominal)
    a = rp.run(base, x0="poly").nrmse(nominal)
    for name, values in (("payload_mass_error", {"delta_mass": 0.3}), ("stiffness_scale", {"scale_alpha": 1.1})):
        assert rp.run(base.with_effect(name, **values), x0="poly").nrmse(nominal) > a + 0.01, name


def test_initial_state_is_estimated_mid_motion(stepper_run) -> None:
    """A record cut where everything moves: the polynomial estimate is close, the refined one closer."""
    start = 70  # 0.2 s into the slider move, pendulums and platform swinging
    meas = _stepper_meas(stepper_run).slice(start, 300)
    true = stepper_run.x[start]
    rp = Replayer(meas)
    model = LabModel.for_measurement(meas)
    poly = rp.initial_state(model, "poly")
    fit = rp.initial_state(model, "fit")
    scale = np.abs(stepper_run.x).max(axis=0)
    print("x0 error / range, poly:", np.array2string((np.abs(poly - true) / scale)[:10], precision=1))
    print("x0 error / range, fit: ", np.array2string((np.abs(fit - true) / scale)[:10], precision=1))
    assert np.all(np.abs(poly - true)[0::2][:5] < 0.02 * scale[0::2][:5])  # positions
    assert np.all(np.abs(poly - true)[1::2][:5] < 0.3 * scale[1::2][:5])  # velocities: extrapolated, biased
    assert np.all(np.abs(fit - true)[:10] < 0.02 * scale[:10])
    assert abs(true[11]) > 0.05 and abs(poly[11] - true[11]) < 0.01  # slider velocity from the spline
    fits = rp.run(model).fit_percent(meas)
    assert min(fits.values()) > 99.9, fits


def test_k_step_prediction(stepper_run, nominal: Measurement, sample_b: Measurement) -> None:
    sim = _stepper_meas(stepper_run)
    model = LabModel.for_measurement(sim)
    for K in (1, 5, 20):
        fits = replay(sim, model, horizon=K, x0=stepper_run.x[0]).fit_percent(sim)
        assert min(fits.values()) > 99.99, (K, fits)
    rp = Replayer(nominal)
    base = LabModel.for_measurement(nominal)
    free = rp.run(base)
    for K in (1, 10):
        r = rp.run(base, horizon=K)
        assert r.horizon == K and np.all(np.isnan(r.f_s))
        fits = r.fit_percent(nominal)
        assert min(fits.values()) > 98.4, (K, fits)
        np.testing.assert_allclose(r.x[: K + 1], free.x[: K + 1], atol=1e-12)  # j <= K: from the initial state
    # a model missing the friction predicts one step well and degrades with the horizon
    rb = Replayer(sample_b)
    b0 = LabModel.for_measurement(sample_b)
    short = rb.run(b0, horizon=1).nrmse(sample_b)
    long = rb.run(b0, horizon=20).nrmse(sample_b)
    assert short < 0.5 * long
    savgol = rp.run(base, horizon=5, estimator="savgol").fit_percent(nominal)
    assert min(savgol.values()) > 95
    with pytest.raises(ValueError, match="horizon"):
        rp.run(base, horizon=0)
    with pytest.raises(ValueError, match="estimator"):
        rp.run(base, horizon=2, estimator="ekf")
    with pytest.raises(ValueError, match="x0"):
        rp.run(base, x0=np.zeros(5))
