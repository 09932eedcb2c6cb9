"""The engine side of the bridge (engine_link.py) against a bridge played by the test: real Zenoh sessions
on loopback, frames made here. Refused frames are alarmed with the check that refused them, and when valid
frames return the rig recovers by itself: no bridge restart (issue 11, part 5).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from procs import free_port

from hardware_bridge import protocol as P
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1

ROBOT = "rz"
EPOCH = 0x1234ABCD


@pytest.fixture
def link():
    """(bridge session, sensor publisher, ZenohRig): the test's 'bridge' listens, the engine connects."""
    import zenoh

    from hardware_bridge.bridge import zenoh_config
    from hardware_bridge.engine_link import ZenohRig, ZenohRigConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge = zenoh.open(zenoh_config(listen=(endpoint,)))
    token = bridge.liveliness().declare_token(P.key_alive(ROBOT, "bridge"))
    pub = bridge.declare_publisher(P.key_sensors(ROBOT))
    rig = ZenohRig(Model(table1()), ZenohRigConfig(ROBOT, connect=(endpoint,)))
    try:
        yield bridge, pub, rig
    finally:
        rig.close()
        for e in (pub, token):
            e.undeclare()
        bridge.close()


def _frame(seq: int, theta_p1: float = 0.0) -> bytes:
    return P.SensorFrame(seq, 0.01 * seq, theta_p1, 0.0, 0.0, (0.0, 9.81, 0.0), (0.0, 0.0, 0.0), 0, EPOCH).encode()


def _tick(rig, pub, seq: int, theta_p1: float = 0.0) -> None:
    """One 10 ms period: the frame, the engine's wait (bounded) and measure()."""
    t0 = time.perf_counter()
    pub.put(_frame(seq, theta_p1))
    rig.wait(t0 + 0.015)
    rig.measure()
    time.sleep(max(0.0, t0 + 0.01 - time.perf_counter()))


def test_refused_frames_are_alarmed_by_their_check_and_valid_ones_recover_without_a_restart(link) -> None:
    _, pub, rig = link
    seq = 0
    for _ in range(200):  # connected: frames accepted, the alarm gone
        _tick(rig, pub, seq)
        seq += 1
        if not rig.lost and rig.alarm is None and seq > 20:
            break
    assert not rig.lost and rig.alarm is None, rig.alarm
    connections = rig.connections
    for _ in range(20):  # 200 ms of frames whose pendulum angle is past the multi-turn guard (+-2 pi)
        _tick(rig, pub, seq, theta_p1=7.0)
        seq += 1
    assert rig.lost and rig.counters.refused["range"] >= 15, rig.counters.as_dict()
    assert "refused (range: theta_p1 = 7.0" in rig.alarm and "no sensor frame" not in rig.alarm, rig.alarm
    for _ in range(30):  # the angle back in range: the same bridge, the same epoch, no restart
        _tick(rig, pub, seq)
        seq += 1
    assert not rig.lost and rig.alarm is None, rig.alarm
    assert rig.connections == connections + 1  # the estimator restarted from the returning frames
    assert math.isfinite(rig.measure()[0]) and np.all(np.isfinite(rig.measure()))
