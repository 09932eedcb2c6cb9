"""The rig emulator: safe state timing, limits, quantisation, hidden catalog effects, and the same physics as the
lab's replay of the same model."""

from __future__ import annotations

import numpy as np

from hardware_bridge import protocol as P
from hardware_bridge.emulator import EmulatorSettings, RigEmulator
from umm_engine.lab.catalog import CHANNEL_STATE_INDEX, ActiveEffect, LabModel
from umm_engine.lab.measurement import measurement_from_arrays
from umm_engine.lab.replay import replay
from umm_engine.model.params import table1


def test_encoders_are_quantised_and_the_frame_validates():
    emu = RigEmulator(np.zeros(12))
    for _ in range(20):
        emu.advance(0.2, -0.1, 0.05)
    f = emu.sample(3, 9)
    step = 2 * np.pi / 2**17
    assert abs(f.theta_p1 / step - round(f.theta_p1 / step)) < 1e-6
    assert abs(f.p_s / 1e-5 - round(f.p_s / 1e-5)) < 1e-6
    assert P.decode_sensors(f.encode()) == f


def test_torque_and_speed_limits_are_applied_and_flagged():
    emu = RigEmulator(np.zeros(12))
    emu.advance(5.0, 0.0, 1.0)
    assert emu.status & P.ST_TORQUE_LIMIT and emu.status & P.ST_SPEED_LIMIT
    for _ in range(50):
        emu.advance(0.0, 0.0, 1.0)
    assert abs(emu.x[11]) <= 0.3 + 1e-9


def test_the_safe_state_starts_inside_the_period_and_stops_the_stepper():
    emu = RigEmulator(np.zeros(12))
    for _ in range(30):
        emu.advance(0.0, 0.0, 0.2)
    assert not emu.safe and emu.x[11] > 0.19
    emu.advance(0.0, 0.0, 0.2, safe_after_s=0.004)  # the watchdog expired 4 ms into this period
    assert emu.safe and emu.status & P.ST_SAFE
    for _ in range(10):
        emu.advance(0.0, 0.0, 0.0, 0.0)
    assert abs(emu.x[11]) < 1e-4  # the stepper decelerates (a_max, then its 10 ms time constant) to rest


def test_a_hidden_catalog_effect_changes_the_rig():
    plain = RigEmulator(np.zeros(12), lab=None)
    lab = LabModel(
        table1(),
        (ActiveEffect("pendulum_coulomb_friction", {"torque": 0.02}), ActiveEffect("torque_gain_error", {"gain": 0.8})),
    )
    hidden = RigEmulator(np.zeros(12), lab=lab)
    for rig in (plain, hidden):
        for k in range(100):
            rig.advance(0.3 if k < 10 else 0.0, 0.0, 0.0)
    assert abs(plain.x[6]) > 0.02
    assert abs(hidden.x[6] - plain.x[6]) > 0.01


def _emulate(lab: LabModel | None, tau1: np.ndarray, tau2: np.ndarray, v_s_cmd: np.ndarray):
    """The emulated rig (noise off) under the commands: true states and encoder frames at each sample."""
    emu = RigEmulator(np.zeros(12), EmulatorSettings(noise=False), lab=lab)
    states, frames = [], []
    for k in range(len(tau1)):
        states.append(emu.x.copy())
        frames.append(emu.sample(k))
        emu.advance(float(tau1[k]), float(tau2[k]), float(v_s_cmd[k]))
    return np.array(states), frames


def test_the_emulator_and_the_lab_replay_of_the_same_model_agree():
    """Physics against physics: the emulator running a lab model (a catalog force effect, the three input effects,
    a sensor bias) and the lab's replay of the emulator's commands through the same lab model give one trajectory."""
    lab = LabModel(
        table1(),
        (
            ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01}),
            ActiveEffect("cubic_stiffness_z", {"k3": 5e6}),
            ActiveEffect("torque_gain_error", {"gain": 0.85}),
            ActiveEffect("actuator_lag", {"tau": 0.02}),
            ActiveEffect("input_delay", {"delay": 0.015}),
            ActiveEffect("sensor_bias", {"theta_p1": 2e-3}),
        ),
    )
    n = 200
    k = np.arange(n)
    tau1 = np.where((k >= 5) & (k < 15), 0.3, 0.0) + 0.1 * np.sin(0.09 * k) * (k > 60)
    tau2 = np.where((k >= 30) & (k < 38), -0.25, 0.0)
    X, frames = _emulate(lab, tau1, tau2, np.zeros(n))  # the slider held still: the replay imposes it exactly
    t = k * 0.01
    cols = {"tau_p1": tau1, "tau_p2": tau2, "p_s": X[:, 10]}
    cols.update({c: X[:, i] for c, i in CHANNEL_STATE_INDEX.items() if c != "p_s"})
    meas = measurement_from_arrays(t, cols, slider_mode="kinematic", load_mass_kg=table1().load_mass)
    r = replay(meas, lab, x0=X[0])
    np.testing.assert_allclose(r.x, X, rtol=0, atol=1e-12)
    # the encoders report the replay's outputs (bias included) to within their resolution
    step = 2 * np.pi / 2**17
    theta = np.array([f.theta_p1 for f in frames])
    assert np.abs(theta - r.outputs["theta_p1"]).max() <= step / 2 + 1e-12
    # and the effects matter: the nominal emulator moves otherwise
    X0, _ = _emulate(None, tau1, tau2, np.zeros(n))
    assert np.abs(X0[:, 6] - X[:, 6]).max() > 1e-2
    assert np.abs(replay(meas, LabModel(table1()), x0=X[0]).x[:, 6] - X[:, 6]).max() > 1e-2
