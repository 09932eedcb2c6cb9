"""The engine side of the hardware bridge: a rig over Zenoh (issue 6), driven by `EngineLoop` like `SimRig`.

Sensor frames from umm/<robot>/sensors arrive on a Zenoh callback thread: they are decoded and checked there
(version, length, NaN / range: refused and counted, never passed on), classified by (epoch, sequence number)
(lost, duplicated, reordered, late: counted) and the newest kept. The loop thread waits for the next frame
(`wait`, bounded: it never blocks a tick on the network), then `measure()` corrects the Kalman estimate
(`umm_engine.estimator`) with it and returns the 12 states; `step(u)` turns the controller's slider force into
the stepper velocity (MODEL.md, eq 11 note), publishes the command answering that frame (REAL_TIME, DROP,
express) and predicts the estimate one Ts ahead.

The bridge counts as lost when no valid sensor frame has come for `lost_after_s` (80 ms: missing frames, which
also catch a frozen bridge) or its liveliness token umm/<robot>/alive/bridge disappears (a killed one, within
milliseconds). Then no commands are sent; the loop stops jobs and raises the alarm. When frames return the
estimator restarts from them and the loop re-anchors the controller at the measured slider position.

A read-only rig (`read_only`, `umm serve --read-only`) watches a robot another engine drives: it never
commands, and its estimator predicts with the commands it sees on umm/<robot>/commands (the newest enabled
one, from whichever engine; none seen or not enabled: the rig's safe state, zero torque and velocity), so its
states and recorded inputs are those of the rig, not of its own idle controller.
"""

from __future__ import annotations

import math
import random
import threading
import time
from dataclasses import dataclass

import numpy as np

from hardware_bridge import protocol as P
from hardware_bridge.bridge import realtime_publisher, realtime_threads, zenoh_config
from umm_engine.estimator import EstimatorSettings, KalmanEstimator, stepper_velocity
from umm_engine.model import Model


@dataclass(frozen=True)
class ZenohRigConfig:
    """How the engine reaches its bridge (times in s)."""

    robot: str
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    lease_ms: int = 1000
    lost_after_s: float = 0.08  #: no valid sensor frame this long -> the bridge is lost (noticed <= 95 ms)
    frame_grace_s: float = 0.005  #: a tick waits this long past its nominal time for a late frame
    deadline_s: float = 0.005  #: a command must leave within this of its sensor frame (the bridge waits 6 ms)
    read_only: bool = False  #: watch only: estimate and report, never command


class ZenohRig:
    """A rig over Zenoh with liveliness, sequence checks, loss detection and the state estimator."""

    name = "zenoh"
    supports_disturbance = False
    paced = True  #: the loop ticks on sensor frames (`wait`), not on its own clock

    def __init__(self, model: Model, cfg: ZenohRigConfig, Ts: float = 0.01, policy: str = "least-tilt") -> None:
        import zenoh

        self.cfg = cfg
        self.robot = P.check_robot_id(cfg.robot)
        self.model = model
        self.Ts = Ts
        self.est = KalmanEstimator(model, EstimatorSettings(Ts=Ts, policy=policy))
        self.v_max = self.est.s.slider.v_max
        self.counters = P.Counters()
        self._seq = P.SequenceTracker(self.counters)
        self._cond = threading.Condition()
        self._frame: P.SensorFrame | None = None
        self._fresh = False
        self._rx = -math.inf  #: perf_counter time of the newest valid frame
        self._restart = True  #: (re)initialise the estimator from the next frame
        self._alive = False
        self._given_up: int | None = None  #: seq the loop ticked without (a timeout)
        self.epoch = random.getrandbits(32)
        self.cmd_seq = 0
        self.answers = 0
        self.sensor_epoch = 0
        self.commands_sent = 0
        self.lost = True
        self.alarm: str | None = f"bridge {self.robot}: no sensor frame yet"
        self.connections = 0  #: times the bridge (re)appeared
        self.lost_at: float | None = None  #: time.monotonic() when the bridge was last judged lost
        self.frame_rx: float | None = None  #: arrival time of the frame the last measure() used
        self.last_v_cmd = 0.0  #: the last stepper velocity command, m/s
        self._empty_ticks = 0  #: consecutive ticks without a fresh frame
        self._y = np.zeros(9)
        self._x = np.zeros(12)
        self._closed = False
        self.max_gap_s = 0.0  #: the longest time between two valid sensor frames, s (seq delta beside it)
        self.max_gap_seq = 0
        self.max_gap_at: float | None = None  #: time.monotonic() when that gap ended
        self._measuring = False  #: gaps count once the loop runs (start-up pauses before it are harmless)
        self.observed: P.CommandFrame | None = None  #: read-only: the newest command seen on the wire
        self.commands_seen = 0
        # the callback threads too (zenoh-python makes one per declare_*): see hardware_bridge.bridge
        with realtime_threads():
            self.session = zenoh.open(zenoh_config(cfg.connect, cfg.listen, cfg.lease_ms))
            self.pub = None if cfg.read_only else realtime_publisher(self.session, P.key_commands(self.robot))
            self.sub = self.session.declare_subscriber(P.key_sensors(self.robot), self._on_sensors)
            self.cmd_sub = (self.session.declare_subscriber(P.key_commands(self.robot), self._on_command)
                            if cfg.read_only else None)
            self.alive_sub = self.session.liveliness().declare_subscriber(P.key_alive(self.robot, "bridge"),
                                                                          self._on_alive, history=True)
            role_id = f"{self.epoch:08x}" + ("-ro" if cfg.read_only else "")
            self.token = self.session.liveliness().declare_token(P.key_alive(self.robot, "engine", role_id))

    # ------------------------------------------------------------------------------------ Zenoh callbacks
    def _on_sensors(self, sample) -> None:
        try:
            f = P.decode_sensors(sample.payload.to_bytes())
        except P.FrameError as exc:
            self.counters.refuse(exc)
            return
        with self._cond:
            verdict = self._seq.check(f.epoch, f.seq)
            if verdict in ("duplicate", "reordered"):
                return
            if verdict == "restart":
                self._restart = True
            if self._given_up is not None and f.seq <= self._given_up:
                self.counters.late += 1
            self.counters.accepted += 1
            now = time.perf_counter()
            if self._measuring and verdict != "restart" and now - self._rx > self.max_gap_s:
                self.max_gap_s, self.max_gap_seq = now - self._rx, f.seq - self._frame.seq
                self.max_gap_at = time.monotonic()
            self._frame, self._fresh, self._rx = f, True, now
            self._cond.notify_all()

    def _on_command(self, sample) -> None:
        """Read-only: keep the newest valid command of whichever engine drives the robot."""
        try:
            cmd = P.decode_command(sample.payload.to_bytes())
        except P.FrameError:
            return
        with self._cond:
            self.observed = cmd
            self.commands_seen += 1

    def observed_input(self) -> tuple[float, float, float]:
        """Read-only: (tau_p1 N m, tau_p2 N m, v_s m/s) the rig is applying as far as the wire shows."""
        c = self.observed
        if c is None or not c.flags & P.CMD_ENABLE:
            return 0.0, 0.0, 0.0
        return c.tau_p1, c.tau_p2, c.v_s

    def _on_alive(self, sample) -> None:
        import zenoh

        with self._cond:
            self._alive = sample.kind == zenoh.SampleKind.PUT
            self._cond.notify_all()

    # ------------------------------------------------------------------------------------ the rig interface
    def wait(self, until: float) -> float | None:
        """Block until a new sensor frame (returns its arrival time) or perf_counter() >= until (None)."""
        with self._cond:
            while not self._fresh and not self._closed:
                left = until - time.perf_counter()
                if left <= 0:
                    break
                self._cond.wait(left)
            return self._rx if self._fresh else None

    def measure(self) -> np.ndarray:
        """The estimated state (12,) after correcting with the newest frame (a view: copy to keep)."""
        now = time.perf_counter()
        with self._cond:
            self._measuring = self._frame is not None
            frame = self._frame if self._fresh else None
            self._fresh = False
            rx = self._rx
            restart = self._restart and frame is not None
            if restart:
                self._restart = False
            alive = self._alive
            if frame is None and self._frame is not None:
                self._given_up = self._seq.last + 1
        self._empty_ticks = 0 if frame is not None else self._empty_ticks + 1
        silent = now - rx
        # silence counts only across ticks that waited (GIL released) and still got nothing: a stall of the
        # engine itself (a GC pause, a first-use compile) must not pass for a lost bridge
        lost = (silent > self.cfg.lost_after_s and self._empty_ticks >= 3) or not alive
        if lost and not self.lost:
            why = "its liveliness token is gone" if not alive else f"no valid sensor frame for {silent * 1e3:.0f} ms"
            self.alarm = f"bridge {self.robot} lost: {why}"
            self.lost_at = time.monotonic()
            self._restart = True
        self.lost = lost
        if frame is not None and not lost:
            y = self._y
            y[0], y[1], y[2] = frame.theta_p1, frame.theta_p2, frame.p_s
            y[3:6] = frame.acc
            y[6:9] = frame.gyro
            if restart or self.alarm is not None:
                self.est.reset(frame.theta_p1, frame.theta_p2, frame.p_s)
                self.connections += 1
                self.alarm = None
            elif self.cfg.read_only:
                self._watch_predict()
            self.est.update(y)
            self.answers, self.sensor_epoch, self.frame_rx = frame.seq, frame.epoch, rx
        else:
            self.frame_rx = None
            if self.cfg.read_only and not lost and self.connections:
                self._watch_predict()
        self._x[:] = self.est.x
        return self._x

    def _watch_predict(self) -> None:
        """Read-only: one Ts ahead under the command seen on the wire (by now the one answering the last frame)."""
        tau1, tau2, v = self.observed_input()
        self.est.predict(tau1, tau2, v)
        self.last_v_cmd = v

    def step(self, u: np.ndarray, tau_d1: float = 0.0, tau_d2: float = 0.0) -> float:
        """Send the command answering the last frame (unless lost or read-only); predict; returns f_s (N)."""
        if self.cfg.read_only:
            return math.nan  # the watcher's own controller acts on nothing; measure() predicts
        v = stepper_velocity(float(u[2]), float(self.est.x[11]), self.model, self.Ts, self.v_max)
        if not self.lost and self.pub is not None:
            self.cmd_seq += 1
            self.pub.put(P.CommandFrame(self.cmd_seq, self.answers, float(u[0]), float(u[1]), v, P.CMD_ENABLE,
                                        self.epoch, self.sensor_epoch).encode())
            self.commands_sent += 1
        self.last_v_cmd = v
        self.est.predict(float(u[0]), float(u[1]), v)
        return float(u[2])

    def reset(self, x: np.ndarray) -> None:
        """Nothing to reset on a real rig; the estimator restarts from the next frame."""
        self._restart = True

    # ------------------------------------------------------------------------------------ reporting
    def bridge_status(self) -> dict[str, object]:
        age = time.perf_counter() - self._rx
        return {"robot": self.robot, "connected": not self.lost, "alarm": self.alarm,
                "liveliness": self._alive, "last_frame_age_ms": age * 1e3 if math.isfinite(age) else None,
                "sensor_frames": self.counters.as_dict(), "commands_sent": self.commands_sent,
                "connections": self.connections, "read_only": self.cfg.read_only, "commands_seen": self.commands_seen,
                "max_frame_gap": {"ms": self.max_gap_s * 1e3, "frames": self.max_gap_seq,
                                  "at_monotonic": self.max_gap_at},
                "lost_at_monotonic": self.lost_at,
                "estimator": {"bias": self.est.b.tolist(),
                              "innovation": self.est.innovation.tolist()}}

    def close(self) -> None:
        """Undeclare in order (token, subscribers, publisher), then close the session."""
        if self._closed:
            return
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for ent in (self.token, self.alive_sub, self.sub, self.cmd_sub, self.pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    pass
        self.session.close()
