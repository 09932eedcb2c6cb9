"""The rig emulator: safe state timing, limits, quantisation, a hidden catalog effect."""

from __future__ import annotations

import numpy as np

from hardware_bridge import protocol as P
from hardware_bridge.emulator import RigEmulator
from umm_engine.lab.catalog import ActiveEffect, LabModel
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
