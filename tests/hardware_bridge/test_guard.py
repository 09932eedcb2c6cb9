"""The bridge's guard (soft limits, envelope) on the emulated rig, and the emulator's hard end stops.

Physics against physics: the guard sees only the sensor frame (the encoder's p_s, the pendulum encoders), the
checks read the emulator's true state x.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware_bridge import protocol as P
from hardware_bridge.bridge import _rest
from hardware_bridge.emulator import RigEmulator
from hardware_bridge.guard import Guard, GuardSettings, stopping_speed
from umm_engine.model.params import table1
from umm_engine.sim.settings import SliderDrive

TRAVEL = table1().travel  # 0.295 m


def _rig_at(p_s: float) -> RigEmulator:
    emu = RigEmulator(np.zeros(12))
    x0 = np.zeros(12)
    x0[10] = p_s
    emu.x[:] = _rest(emu, x0)
    return emu


def test_defaults_are_the_rigs_limits():
    s, drive = GuardSettings(), SliderDrive(mode="stepper")
    assert s.travel == TRAVEL and s.v_max == drive.v_max and s.decel < drive.a_max and s.tau_max == 3.0
    assert s.soft_limit == pytest.approx(TRAVEL - 0.005)


def test_stopping_speed_is_the_speed_whose_reaction_and_braking_distance_is_d():
    for d in (1e-4, 0.003, 0.02, 0.3):
        v = stopping_speed(d, 4.0, 0.04)
        assert v * 0.04 + v * v / (2 * 4.0) == pytest.approx(d, rel=1e-12)
    assert stopping_speed(0.0, 4.0, 0.04) == 0.0 and stopping_speed(-0.01, 4.0, 0.04) == 0.0


@pytest.mark.parametrize("p0, v", [(0.0, 0.3), (-0.28, 0.3), (0.25, 0.3), (0.1, -0.3), (0.289, 0.3)])
def test_full_speed_towards_an_end_stops_short_of_the_travel(p0, v):
    emu, guard = _rig_at(p0), Guard()
    peak = 0.0
    for k in range(250):  # 2.5 s: far longer than the 1 s the slider needs to cross the rail
        f = emu.sample(k, 1)
        emu.advance(*guard.limit(0.0, 0.0, v, f.p_s))
        peak = max(peak, math.copysign(1.0, v) * emu.x[10])
    soft = guard.s.soft_limit
    # stops short of the travel, at the soft limit to within one encoder count (10 um) and the stepper's lag
    assert peak < soft + 5e-5 < TRAVEL, peak
    assert peak > soft - 1e-3, peak  # and not far before it: the guard does not cripple the rail
    assert abs(emu.x[11]) < 1e-4 and not emu.at_end_stop and emu.end_stop_hits == 0
    assert guard.clamps["end_stop"] > 0


def test_motion_away_from_an_end_is_never_limited():
    guard = Guard()
    assert guard.limit(0.0, 0.0, -0.3, 0.294) == (0.0, 0.0, -0.3)
    assert guard.limit(0.0, 0.0, 0.3, -0.31) == (0.0, 0.0, 0.3)
    assert guard.limit(0.0, 0.0, 0.3, 0.31)[2] == 0.0  # beyond the soft limit: no motion towards the end
    assert guard.clamps == {"torque": 0, "speed": 0, "end_stop": 1}


def test_torques_beyond_the_rigs_limits_are_clamped_to_them():
    guard = Guard()
    assert guard.limit(5.0, -7.5, 0.0, 0.0) == (3.0, -3.0, 0.0)
    assert guard.limit(2.0, -1.0, 0.9, 0.0)[:2] == (2.0, -1.0)
    assert guard.clamps["torque"] == 1 and guard.clamps["speed"] == 1
    # physics: the rig driven through the guard with 8 N m moves exactly as under 3 N m
    a, b = _rig_at(0.0), _rig_at(0.0)
    g = Guard()
    for k in range(30):
        a.advance(*g.limit(8.0, -8.0, 0.0, a.sample(k).p_s))
        b.advance(3.0, -3.0, 0.0)
    assert np.array_equal(a.x, b.x) and abs(a.x[6]) > 0.05


def test_an_angle_outside_the_envelope_trips_and_holds_until_back_inside():
    guard = Guard(GuardSettings(theta_max=2.5, hysteresis=0.1, hold_s=1.0))

    def frame(th1: float, th2: float = 0.0) -> P.SensorFrame:
        return P.SensorFrame(0, 0.0, th1, th2, 0.0, (0.0, 9.81, 0.0), (0.0, 0.0, 0.0))

    assert guard.envelope(frame(2.49), now=0.0) is None
    why = guard.envelope(frame(2.7), now=0.1)
    assert why == "theta_p1 = 2.700 rad outside +-2.5 rad" and guard.trips == 1
    assert guard.envelope(frame(2.45), now=0.2) == why  # inside, but not by the hysteresis
    assert guard.envelope(frame(1.0), now=0.3) == why  # back inside: held for hold_s
    assert guard.envelope(frame(1.0), now=1.29) == why
    assert guard.envelope(frame(1.0), now=1.31) is None
    assert guard.envelope(frame(0.0, -2.6), now=2.0) == "theta_p2 = -2.600 rad outside +-2.5 rad"
    assert guard.envelope(frame(math.nan), now=2.1) is not None and guard.trips == 2
    st = guard.status()
    assert st["tripped"] and st["last_trip"].startswith("theta_p2") and st["trips"] == 2


def test_settings_are_checked():
    with pytest.raises(ValueError, match="theta_max"):
        GuardSettings(theta_max=0.0)
    with pytest.raises(ValueError, match="margin"):
        GuardSettings(margin=0.3)


def test_the_emulated_rail_has_hard_end_stops():
    emu = _rig_at(0.2)
    peak = 0.0
    for _ in range(100):  # unguarded, full speed into the end
        emu.advance(0.0, 0.0, 0.3)
        peak = max(peak, emu.x[10])
    stop = TRAVEL + emu.s.end_stop
    assert peak <= stop + 1e-12 and emu.x[10] == pytest.approx(stop)  # it cannot pass the stop
    assert emu.x[11] == 0.0 and emu.at_end_stop and emu.status & P.ST_END_STOP and emu.end_stop_hits > 0
    assert emu.faults == 0 and abs(emu.x[2]) < 0.1  # the rest of the rig is not frozen or reset
    for _ in range(20):  # and it leaves the stop when told to
        emu.advance(0.0, 0.0, -0.2)
    assert emu.x[10] < stop - 0.02 and not emu.at_end_stop and not emu.status & P.ST_END_STOP
