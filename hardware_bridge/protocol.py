"""The bridge's wire protocol (PROTOCOL.md): key expressions and versioned little-endian binary frames.

Every frame starts with the version byte, then a kind byte. A frame of another version, of the wrong kind or
length, or carrying a NaN / out-of-range value is refused with a `FrameError` naming the reason, and the
caller counts it (`Counters`): it is never misread. Pure: no Zenoh, no I/O.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field

VERSION = 1
KIND_SENSORS = 1
KIND_COMMAND = 2
KIND_STATUS = 3
KIND_TRUTH = 4

#: version u8, kind u8, status u16, epoch u32, seq u32, t_rig f64 s, theta_p1 rad, theta_p2 rad, p_s m,
#: accelerometer xyz m/s^2, gyro xyz rad/s (f64 each): 92 bytes.
SENSORS = struct.Struct("<BBHII10d")
#: version u8, kind u8, flags u16, epoch u32 (the engine's), seq u32, answers u32 (the sensor seq),
#: sensor_epoch u32, tau_p1 N m, tau_p2 N m, v_s_cmd m/s (f64 each): 44 bytes.
COMMAND = struct.Struct("<BBHIIII3d")
#: emulator only (diagnostics, tests): version u8, kind u8, pad u16, epoch u32, seq u32, the true state x (12 f64)
TRUTH = struct.Struct("<BBHII12d")

# status bits of a sensor frame
ST_SAFE = 1 << 0  #: the rig is in its safe state (torques 0, stepper velocity 0): no valid command for 50 ms
ST_EMULATED = 1 << 1  #: the rig is the emulator
ST_TORQUE_LIMIT = 1 << 2  #: a pendulum torque command was limited
ST_SPEED_LIMIT = 1 << 3  #: the stepper velocity command was limited
ST_END_STOP = 1 << 4  #: the slider is against an end stop of the rail (emulator)
# command flags
CMD_ENABLE = 1 << 0  #: 0 asks the rig for its safe state

#: Plausible ranges of the signals; a value outside is refused (a broken sensor, a garbled frame).
SENSOR_RANGES = {
    "theta_p1": (-2 * math.pi, 2 * math.pi),
    "theta_p2": (-2 * math.pi, 2 * math.pi),  # rad, multi-turn guard
    "p_s": (-0.35, 0.35),  # m: the rail (+-0.295 m) plus its end stops
    "acc": (-3.6 * 9.81, 3.6 * 9.81),  # m/s^2: the ADXL335 full scale (+-3.6 g typical)
    "gyro": (-math.radians(300.0), math.radians(300.0)),  # rad/s: the ENC-03R full scale (+-300 deg/s)
}
COMMAND_RANGES = {"tau": (-10.0, 10.0), "v_s_cmd": (-1.0, 1.0)}  #: N m, m/s: beyond is garbage, not a command
#: Why the bridge refuses a well-formed command frame (`authority.CommandAuthority`): no engine bound, not the
#: bound engine's epoch, another bridge epoch, an `answers` that is not the current or a recent sensor seq.
AUTHORITY_REASONS = ("no_commander", "epoch", "sensor_epoch", "answers")


#: Where `umm bridge` listens and `umm serve --backend zenoh` connects when given no endpoint (loopback, one host).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def key_sensors(robot: str) -> str:
    return f"umm/{robot}/sensors"


def key_commands(robot: str) -> str:
    return f"umm/{robot}/commands"


def key_status(robot: str) -> str:
    return f"umm/{robot}/status"


def key_truth(robot: str) -> str:
    return f"umm/{robot}/truth"


def key_alive(robot: str, role: str, ident: str = "") -> str:
    """Liveliness token key: umm/<robot>/alive/bridge, umm/<robot>/alive/engine/<id>."""
    return f"umm/{robot}/alive/{role}" + (f"/{ident}" if ident else "")


def check_robot_id(robot: str) -> str:
    """A robot id is one key-expression chunk: letters, digits, '-' and '_' (1-64 chars)."""
    if not (0 < len(robot) <= 64) or not all(c.isalnum() or c in "-_" for c in robot):
        raise ValueError(f"robot id {robot!r}: use 1-64 letters, digits, '-' or '_'")
    return robot


class FrameError(ValueError):
    """A refused frame; `reason` is one of Counters.REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class SensorFrame:
    """What the rig measured at t_rig (SI units; accelerometer and gyro in the IMU's axes)."""

    seq: int
    t_rig: float  #: s, the rig's clock
    theta_p1: float  #: rad
    theta_p2: float  #: rad
    p_s: float  #: m
    acc: tuple[float, float, float]  #: specific force, m/s^2
    gyro: tuple[float, float, float]  #: body rates, rad/s
    status: int = 0
    epoch: int = 0  #: the bridge's run id: sequence numbers restart when it changes

    def encode(self) -> bytes:
        return SENSORS.pack(
            VERSION,
            KIND_SENSORS,
            self.status,
            self.epoch,
            self.seq,
            self.t_rig,
            self.theta_p1,
            self.theta_p2,
            self.p_s,
            *self.acc,
            *self.gyro,
        )


@dataclass(frozen=True)
class CommandFrame:
    """What the engine commands: pendulum torques (N m) and the stepper's velocity (m/s)."""

    seq: int
    answers: int  #: the sensor frame's seq this command was computed from
    tau_p1: float
    tau_p2: float
    v_s_cmd: float
    flags: int = CMD_ENABLE
    epoch: int = 0  #: the engine's run id
    sensor_epoch: int = 0  #: the bridge epoch of the sensor frame answered

    def encode(self) -> bytes:
        return COMMAND.pack(
            VERSION,
            KIND_COMMAND,
            self.flags,
            self.epoch,
            self.seq,
            self.answers,
            self.sensor_epoch,
            self.tau_p1,
            self.tau_p2,
            self.v_s_cmd,
        )


def _header(buf: bytes, kind: int, size: int) -> None:
    if len(buf) == 0:
        raise FrameError("malformed", "empty frame")
    if buf[0] != VERSION:
        raise FrameError("version", f"frame version {buf[0]}: this end speaks version {VERSION}")
    if len(buf) < 2 or buf[1] != kind:
        raise FrameError("malformed", f"frame kind {buf[1] if len(buf) > 1 else None}: expected {kind}")
    if len(buf) != size:
        raise FrameError("malformed", f"frame of {len(buf)} bytes: kind {kind} has {size}")


def _in(name: str, v: float, lo: float, hi: float) -> None:
    if not math.isfinite(v):
        raise FrameError("invalid", f"{name} = {v!r}: not finite")
    if not lo <= v <= hi:
        raise FrameError("range", f"{name} = {v!r}: outside [{lo:g}, {hi:g}]")


def decode_sensors(buf: bytes) -> SensorFrame:
    """A checked sensor frame, or FrameError (version, malformed, invalid = NaN/inf, range)."""
    _header(buf, KIND_SENSORS, SENSORS.size)
    _, _, status, epoch, seq, t, th1, th2, p_s, ax, ay, az, gx, gy, gz = SENSORS.unpack(buf)
    _in("t_rig", t, -1e12, 1e12)
    _in("theta_p1", th1, *SENSOR_RANGES["theta_p1"])
    _in("theta_p2", th2, *SENSOR_RANGES["theta_p2"])
    _in("p_s", p_s, *SENSOR_RANGES["p_s"])
    for n, v in (("acc_x", ax), ("acc_y", ay), ("acc_z", az)):
        _in(n, v, *SENSOR_RANGES["acc"])
    for n, v in (("gyro_x", gx), ("gyro_y", gy), ("gyro_z", gz)):
        _in(n, v, *SENSOR_RANGES["gyro"])
    return SensorFrame(seq, t, th1, th2, p_s, (ax, ay, az), (gx, gy, gz), status, epoch)


def decode_command(buf: bytes) -> CommandFrame:
    """A checked command frame, or FrameError."""
    _header(buf, KIND_COMMAND, COMMAND.size)
    _, _, flags, epoch, seq, answers, s_epoch, t1, t2, v = COMMAND.unpack(buf)
    _in("tau_p1", t1, *COMMAND_RANGES["tau"])
    _in("tau_p2", t2, *COMMAND_RANGES["tau"])
    _in("v_s_cmd", v, *COMMAND_RANGES["v_s_cmd"])
    return CommandFrame(seq, answers, t1, t2, v, flags, epoch, s_epoch)


def encode_truth(epoch: int, seq: int, x) -> bytes:
    return TRUTH.pack(VERSION, KIND_TRUTH, 0, epoch, seq, *(float(v) for v in x))


def decode_truth(buf: bytes) -> tuple[int, int, tuple[float, ...]]:
    """(epoch, seq, x) of an emulator truth frame."""
    _header(buf, KIND_TRUTH, TRUTH.size)
    v = TRUTH.unpack(buf)
    return v[3], v[4], v[5:]


def encode_status(doc: dict) -> bytes:
    """Status: the version byte, the kind byte, then UTF-8 JSON (low rate, human-readable)."""
    return bytes((VERSION, KIND_STATUS)) + json.dumps(doc, separators=(",", ":")).encode()


def decode_status(buf: bytes) -> dict:
    if len(buf) < 2:
        raise FrameError("malformed", "status frame too short")
    if buf[0] != VERSION:
        raise FrameError("version", f"frame version {buf[0]}: this end speaks version {VERSION}")
    if buf[1] != KIND_STATUS:
        raise FrameError("malformed", f"frame kind {buf[1]}: expected {KIND_STATUS}")
    try:
        doc = json.loads(buf[2:].decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise FrameError("malformed", f"status JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise FrameError("malformed", "status JSON is not an object")
    return doc


@dataclass
class Counters:
    """Per-stream counts: accepted frames, refusals by reason and sequence anomalies."""

    REASONS = ("version", "malformed", "invalid", "range")
    accepted: int = 0
    refused: dict[str, int] = field(default_factory=lambda: dict.fromkeys(Counters.REASONS, 0))
    lost: int = 0  #: sequence numbers skipped (frames that never arrived)
    duplicated: int = 0  #: a sequence number seen again
    reordered: int = 0  #: older than one already accepted (dropped)
    late: int = 0  #: arrived after the consumer's deadline for it
    epochs: int = 0  #: times the sender restarted (new epoch)

    def refuse(self, err: FrameError) -> None:
        self.refused[err.reason] = self.refused.get(err.reason, 0) + 1

    def as_dict(self) -> dict[str, object]:
        return {
            "accepted": self.accepted,
            "refused": dict(self.refused),
            "lost": self.lost,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "late": self.late,
            "epochs": self.epochs,
        }


class SequenceTracker:
    """Classifies each arriving frame by (epoch, seq): 'new', 'duplicate' or 'reordered'; counts gaps as lost."""

    def __init__(self, counters: Counters) -> None:
        self.c = counters
        self.epoch: int | None = None
        self.last = -1

    def check(self, epoch: int, seq: int) -> str:
        """'new' (accept), 'restart' (a new epoch: accept, state reset), 'duplicate' or 'reordered' (drop)."""
        if epoch != self.epoch:
            restarted = self.epoch is not None
            self.epoch, self.last = epoch, seq
            self.c.epochs += restarted
            return "restart" if restarted else "new"
        if seq == self.last:
            self.c.duplicated += 1
            return "duplicate"
        if seq < self.last:
            self.c.reordered += 1
            return "reordered"
        self.c.lost += seq - self.last - 1
        self.last = seq
        return "new"
