"""The wire protocol: round trips, refusals (version, length, garbage, NaN, range) and sequence accounting."""

from __future__ import annotations

import math
import struct

import pytest

from hardware_bridge import protocol as P


def _sensors(**kw) -> P.SensorFrame:
    base = {
        "seq": 7,
        "t_rig": 1.25,
        "theta_p1": -1.0,
        "theta_p2": 0.5,
        "p_s": 0.2,
        "acc": (0.1, 9.8, -0.2),
        "gyro": (0.01, -0.02, 0.003),
        "status": P.ST_EMULATED,
        "epoch": 99,
    }
    base.update(kw)
    return P.SensorFrame(**base)


def test_sensor_and_command_frames_round_trip_bit_exactly():
    f = _sensors()
    buf = f.encode()
    assert buf[0] == P.VERSION and buf[1] == P.KIND_SENSORS and len(buf) == P.SENSORS.size == 92
    assert P.decode_sensors(buf) == f
    c = P.CommandFrame(3, 7, 0.25, -0.5, 0.1, P.CMD_ENABLE, 5, 99)
    cb = c.encode()
    assert cb[0] == P.VERSION and len(cb) == P.COMMAND.size == 44
    assert P.decode_command(cb) == c
    doc = {"robot": "r1", "safe_state": True}
    assert P.decode_status(P.encode_status(doc)) == doc
    assert P.decode_truth(P.encode_truth(1, 2, range(12))) == (1, 2, tuple(float(i) for i in range(12)))


@pytest.mark.parametrize("version", [0, 2, 255])
def test_a_frame_of_another_version_is_refused_and_counted(version):
    buf = bytearray(_sensors().encode())
    buf[0] = version
    with pytest.raises(P.FrameError) as e:
        P.decode_sensors(bytes(buf))
    assert e.value.reason == "version"
    c = P.Counters()
    c.refuse(e.value)
    assert c.refused["version"] == 1 and c.accepted == 0
    cmd = bytearray(P.CommandFrame(1, 1, 0, 0, 0).encode())
    cmd[0] = version
    with pytest.raises(P.FrameError, match="version"):
        P.decode_command(bytes(cmd))


@pytest.mark.parametrize(
    "buf",
    [b"", b"\x01", b"\x01\x01garbage", bytes(91), b"\x01\x02" + bytes(90), P.CommandFrame(1, 1, 0, 0, 0).encode()],
)
def test_truncated_garbage_or_wrong_kind_frames_are_refused(buf):
    with pytest.raises(P.FrameError) as e:
        P.decode_sensors(buf)
    assert e.value.reason in ("malformed", "version")


@pytest.mark.parametrize(
    "field,value,reason",
    [
        ("p_s", math.nan, "invalid"),
        ("theta_p1", math.inf, "invalid"),
        ("p_s", 0.5, "range"),
        ("acc", (0.0, 50.0, 0.0), "range"),
        ("gyro", (0.0, 0.0, math.nan), "invalid"),
        ("gyro", (6.0, 0, 0), "range"),
    ],
)
def test_nan_or_out_of_range_sensor_values_are_refused(field, value, reason):
    buf = _sensors(**{field: value}).encode()
    with pytest.raises(P.FrameError) as e:
        P.decode_sensors(buf)
    assert e.value.reason == reason


def test_nan_or_out_of_range_commands_are_refused():
    for bad in (P.CommandFrame(1, 1, math.nan, 0, 0), P.CommandFrame(1, 1, 0, 0, 5.0), P.CommandFrame(1, 1, 0, 1e3, 0)):
        with pytest.raises(P.FrameError):
            P.decode_command(bad.encode())


def test_the_layout_is_little_endian_version_first():
    buf = _sensors(seq=0x01020304).encode()
    assert buf[:2] == bytes((P.VERSION, P.KIND_SENSORS))
    assert struct.unpack_from("<I", buf, 8)[0] == 0x01020304


def test_sequence_tracker_counts_lost_duplicated_reordered_and_restarts():
    c = P.Counters()
    t = P.SequenceTracker(c)
    assert [t.check(1, s) for s in (0, 1, 2, 2, 5, 4, 6)] == [
        "new",
        "new",
        "new",
        "duplicate",
        "new",
        "reordered",
        "new",
    ]
    assert (c.lost, c.duplicated, c.reordered) == (2, 1, 1)
    assert t.check(2, 0) == "restart" and c.epochs == 1  # the bridge restarted: numbering starts again


def test_robot_ids_are_one_key_chunk():
    assert P.check_robot_id("r1") == "r1"
    for bad in ("", "a/b", "r*", "x" * 65):
        with pytest.raises(ValueError):
            P.check_robot_id(bad)
    assert P.key_sensors("r1") == "umm/r1/sensors" and P.key_alive("r1", "bridge") == "umm/r1/alive/bridge"
