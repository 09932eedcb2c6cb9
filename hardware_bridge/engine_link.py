"""The engine side of the hardware bridge: a rig over Zenoh (issue 6), driven by `EngineLoop` like `SimRig`.

Sensor frames from umm/<robot>/sensors arrive on a Zenoh callback thread: they are decoded and checked there
(version, length, NaN / range: refused and counted, never passed on), classified by (epoch, sequence number)
(lost, duplicated, reordered, late: counted) and the newest kept. The loop thread waits for the next frame
(`wait`, bounded: it never blocks a tick on the network), then `measure()` corrects the Kalman estimate
(`umm_engine.live.kalman`) with it and returns the 12 states; `step(u)` turns the controller's slider force into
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

Command authority (PROTOCOL.md): the bridge obeys only the engine whose liveliness token it bound to. A driving
engine also subscribes to its robot's command key and counts, by epoch, every frame it did not send itself
(another engine, a rogue peer, or one forging its own epoch), and reads the bridge's status (whom it is bound
to, the would-be second commanders it refused, its guard). Any of these makes `alarm` name the cause, e.g.
"bridge r1: second commander engine 1a2b3c4d ...", while it lasts (`foreign_hold_s` after the last sign).
"""

from __future__ import annotations

import math
import random
import threading
import time
from dataclasses import dataclass

import numpy as np

from hardware_bridge import protocol as P
from hardware_bridge.bridge import realtime_publisher, realtime_threads
from hardware_bridge.zenoh_config import merged_config, open_session, session_report
from umm_engine.live.kalman import EstimatorSettings, KalmanEstimator
from umm_engine.model.dynamics import Model
from umm_engine.sim.settings import stepper_velocity

SENT_KEPT = 256  #: own command frames remembered, to tell them from foreign ones when they loop back


@dataclass(frozen=True)
class ZenohRigConfig:
    """How the engine reaches its bridge (times in s)."""

    robot: str
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    lease_ms: int = 1000
    zenoh_config: str | None = None  #: the user's Zenoh JSON5 file (--zenoh-config / ZENOH_CONFIG), merged over ours
    zenoh_config_source: str | None = None  #: where it was named: "--zenoh-config" or "ZENOH_CONFIG"
    default_endpoint: str | None = None  #: connected to when neither the endpoints above nor the file name one
    lost_after_s: float = 0.08  #: no valid sensor frame this long -> the bridge is lost (noticed <= 95 ms)
    frame_grace_s: float = 0.005  #: a tick waits this long past its nominal time for a late frame
    deadline_s: float = 0.005  #: a command must leave within this of its sensor frame (the bridge waits 6 ms)
    read_only: bool = False  #: watch only: estimate and report, never command
    foreign_hold_s: float = 3.0  #: a would-be second commander is alarmed until this long after its last sign


class ZenohRig:
    """A rig over Zenoh with liveliness, sequence checks, loss detection and the state estimator."""

    name = "zenoh"
    supports_disturbance = False
    paced = True  #: the loop ticks on sensor frames (`wait`), not on its own clock

    def __init__(self, model: Model, cfg: ZenohRigConfig, Ts: float = 0.01, policy: str = "least-tilt") -> None:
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
        self._link_alarm: str | None = f"bridge {self.robot}: no sensor frame yet"  #: lost / not yet connected
        self.connections = 0  #: times the bridge (re)appeared
        self.lost_at: float | None = None  #: time.monotonic() when the bridge was last judged lost
        self.frame_rx: float | None = None  #: arrival time of the frame the last measure() used
        self.v_s_cmd = 0.0  #: the last stepper velocity command, m/s
        self._empty_ticks = 0  #: consecutive ticks without a fresh frame
        self._y = np.zeros(9)
        self._x = np.zeros(12)
        self._closed = False
        self.max_gap_s = 0.0  #: the longest time between two valid sensor frames, s (seq delta beside it)
        self.max_gap_seq = 0
        self.max_gap_at: float | None = None  #: time.monotonic() when that gap ended
        self._measuring = False  #: gaps count once the loop runs (start-up pauses before it are harmless)
        self._bridge_new = True  #: the next frame may start a new epoch (none yet, or the bridge reappeared)
        self.forged_sensors = 0  #: sensor frames refused for a foreign epoch
        self._forged: tuple[float, int] = (-math.inf, 0)  #: (monotonic, epoch) of the newest
        self.last_refusal: tuple[float, str] = (-math.inf, "")  #: (perf_counter, reason: message) of the newest
        self.observed: P.CommandFrame | None = None  #: read-only: the newest command seen on the wire
        self.commands_seen = 0
        self._sent: dict[int, bytes] = {}  #: cmd seq -> the frame this engine sent (the last SENT_KEPT)
        self.foreign: dict[int, dict[str, float]] = {}  #: epoch -> frames, first/last seen (time.time())
        self._foreign_rx = -math.inf  #: time.monotonic() of the newest foreign command frame
        self._bridge_authority: dict | None = None  #: "authority" and "guard" of the newest bridge status
        self._bridge_status_rx = -math.inf  #: time.monotonic() it arrived
        # the callback threads too (zenoh-python makes one per declare_*): see hardware_bridge.bridge
        # a watcher is a Zenoh client of the bridge: a peer forwards the driving engine's commands only to its
        # clients (hardware_bridge/zenoh_config.py says why); a driving engine is a peer, connected to the bridge
        self.zenoh = merged_config(
            cfg.connect,
            cfg.listen,
            cfg.lease_ms,
            cfg.zenoh_config,
            cfg.zenoh_config_source,
            mode="client" if cfg.read_only else "peer",
            default_endpoint=cfg.default_endpoint,
            default_role="connect",
        )
        with realtime_threads():
            self.session, self.bound = open_session(self.zenoh)  # bound: the locators it really listens on
            self.pub = None if cfg.read_only else realtime_publisher(self.session, P.key_commands(self.robot))
            self.sub = self.session.declare_subscriber(P.key_sensors(self.robot), self._on_sensors)
            self.cmd_sub = self.session.declare_subscriber(P.key_commands(self.robot), self._on_command)
            self.status_sub = (
                None
                if cfg.read_only
                else self.session.declare_subscriber(P.key_status(self.robot), self._on_bridge_status)
            )
            self.alive_sub = self.session.liveliness().declare_subscriber(
                P.key_alive(self.robot, "bridge"), self._on_alive, history=True
            )
            role_id = f"{self.epoch:08x}" + ("-ro" if cfg.read_only else "")
            self.token = self.session.liveliness().declare_token(P.key_alive(self.robot, "engine", role_id))

    # ------------------------------------------------------------------------------------ Zenoh callbacks
    def _on_sensors(self, sample) -> None:
        try:
            f = P.decode_sensors(sample.payload.to_bytes())
        except P.FrameError as exc:
            self.counters.refuse(exc)
            self.last_refusal = (time.perf_counter(), f"{exc.reason}: {exc}")  # the alarm names the check
            return
        with self._cond:
            now = time.perf_counter()
            if (
                self._seq.epoch is not None
                and f.epoch != self._seq.epoch
                and not self._bridge_new
                and now - self._rx <= self.cfg.lost_after_s
            ):
                # another epoch while the bridge we follow is alive and was not replaced: forged, refused
                self.counters.refused["epoch"] = self.counters.refused.get("epoch", 0) + 1
                self.forged_sensors += 1
                self._forged = (time.monotonic(), f.epoch)
                return
            verdict = self._seq.check(f.epoch, f.seq)
            if verdict in ("duplicate", "reordered"):
                return
            if verdict == "restart":
                self._restart = True
            self._bridge_new = False
            if self._given_up is not None and f.seq <= self._given_up:
                self.counters.late += 1
            self.counters.accepted += 1
            if self._measuring and verdict != "restart" and now - self._rx > self.max_gap_s:
                self.max_gap_s, self.max_gap_seq = now - self._rx, f.seq - self._frame.seq
                self.max_gap_at = time.monotonic()
            self._frame, self._fresh, self._rx = f, True, now
            self._cond.notify_all()

    def _on_command(self, sample) -> None:
        """Read-only: keep the newest valid command of whichever engine drives the robot. Driving: count every
        frame on the command key this engine did not send (by epoch; its own epoch too, if forged)."""
        raw = sample.payload.to_bytes()
        try:
            cmd = P.decode_command(raw)
        except P.FrameError:
            cmd = None
        if self.cfg.read_only:
            if cmd is not None:
                with self._cond:
                    self.observed = cmd
                    self.commands_seen += 1
            return
        if cmd is not None and cmd.epoch == self.epoch and self._sent.get(cmd.seq) == raw:
            return  # our own frame, looped back by the session
        with self._cond:
            self.commands_seen += 1
            epoch = cmd.epoch if cmd is not None else -1  # -1: not even a well-formed command frame
            now = time.time()
            f = self.foreign.get(epoch)
            if f is None:
                if len(self.foreign) >= 32:
                    epoch = -2  # too many epochs: lumped together
                    f = self.foreign.get(epoch)
                if f is None:
                    f = self.foreign[epoch] = {"frames": 0, "first_seen_unix": now, "last_seen_unix": now}
            f["frames"] += 1
            f["last_seen_unix"] = now
            self._foreign_rx = time.monotonic()

    def _on_bridge_status(self, sample) -> None:
        """Keep what the bridge says about command authority and its guard (2 Hz)."""
        try:
            doc = P.decode_status(sample.payload.to_bytes())
        except P.FrameError:
            return
        auth, guard = doc.get("authority"), doc.get("guard")
        if isinstance(auth, dict):
            self._bridge_authority = {"authority": auth, "guard": guard if isinstance(guard, dict) else {}}
            self._bridge_status_rx = time.monotonic()

    @property
    def alarm(self) -> str | None:
        """Why this engine cannot rely on the rig now: the link (lost, no frame yet), else command authority
        (a second commander, the bridge bound to another engine) or the bridge's guard holding the rig safe."""
        if self._link_alarm is not None:
            return self._link_alarm
        return self.forged_alarm() or self.authority_alarm()

    def forged_alarm(self) -> str | None:
        """Sensor frames of another epoch while the bridge this engine follows is alive: someone forges them."""
        at, epoch = self._forged
        if time.monotonic() - at >= self.cfg.foreign_hold_s:
            return None
        return (
            f"bridge {self.robot}: forged sensor frames on {P.key_sensors(self.robot)} (epoch {epoch:08x}, "
            f"{self.forged_sensors} refused; the bridge's epoch is {self._seq.epoch:08x})"
        )

    def authority_alarm(self) -> str | None:
        """The command-authority / guard alarm of a driving engine, or None (see the module docstring)."""
        if self.cfg.read_only:
            return None
        hold = self.cfg.foreign_hold_s
        mine = f"{self.epoch:08x}"
        if time.monotonic() - self._foreign_rx < hold:
            with self._cond:
                epoch, f = max(self.foreign.items(), key=lambda kv: kv[1]["last_seen_unix"])
            who = {-1: "malformed frames", -2: "many engines"}.get(epoch, f"engine {epoch:08x}")
            forged = " (forging this engine's epoch)" if epoch == self.epoch else ""
            return (
                f"bridge {self.robot}: second commander {who}{forged} on {P.key_commands(self.robot)}: "
                f"{int(f['frames'])} frames this engine ({mine}) did not send"
            )
        doc = self._bridge_authority
        if doc is None or time.monotonic() - self._bridge_status_rx > 2.0:
            return None
        auth, guard = doc["authority"], doc["guard"]
        tokens = auth.get("engine_tokens") or []
        if mine in tokens and auth.get("bound") != mine:
            whom = f"engine {auth['bound']}" if auth.get("bound") else f"no engine ({len(tokens)} engines claim it)"
            return f"bridge {self.robot} obeys {whom}, not this engine ({mine}): its commands are refused"
        now = auth.get("now_unix", time.time())
        for r in auth.get("rivals") or []:
            if r.get("engine") != mine and (r.get("token") or now - (r.get("last_seen_unix") or -math.inf) < hold):
                token = "with a liveliness token" if r.get("token") else "no liveliness token"
                return (
                    f"bridge {self.robot}: second commander engine {r.get('engine')} refused by the bridge "
                    f"({r.get('frames')} frames, {token})"
                )
        if guard.get("tripped"):
            return f"bridge {self.robot}: guard holds the rig safe: {guard['tripped']}"
        return None

    def observed_input(self) -> tuple[float, float, float]:
        """Read-only: (tau_p1 N m, tau_p2 N m, v_s_cmd m/s) the rig is applying as far as the wire shows."""
        c = self.observed
        if c is None or not c.flags & P.CMD_ENABLE:
            return 0.0, 0.0, 0.0
        return c.tau_p1, c.tau_p2, c.v_s_cmd

    def _on_alive(self, sample) -> None:
        import zenoh

        with self._cond:
            alive = sample.kind == zenoh.SampleKind.PUT
            if alive and not self._alive:
                self._bridge_new = True  # a bridge (re)appeared: its frames may carry a new epoch
            self._alive = alive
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
            refused_at, refusal = self.last_refusal
            if not alive:
                why = "its liveliness token is gone"
            elif now - refused_at < silent:  # frames kept coming, and were refused: say which check
                why = f"its sensor frames are refused ({refusal}) for {silent * 1e3:.0f} ms"
            else:
                why = f"no sensor frame for {silent * 1e3:.0f} ms" if math.isfinite(silent) else "no sensor frame yet"
            self._link_alarm = f"bridge {self.robot} lost: {why}"
            self.lost_at = time.monotonic()
            self._restart = True
        self.lost = lost
        if frame is not None and not lost:
            y = self._y
            y[0], y[1], y[2] = frame.theta_p1, frame.theta_p2, frame.p_s
            y[3:6] = frame.acc
            y[6:9] = frame.gyro
            if restart or self._link_alarm is not None:
                self.est.reset(frame.theta_p1, frame.theta_p2, frame.p_s)
                self.connections += 1
                self._link_alarm = None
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
        self.v_s_cmd = v

    def step(self, u: np.ndarray, tau_d1: float = 0.0, tau_d2: float = 0.0) -> float:
        """Send the command answering the last frame (unless lost or read-only); predict; returns f_s (N)."""
        if self.cfg.read_only:
            return math.nan  # the watcher's own controller acts on nothing; measure() predicts
        v = stepper_velocity(float(u[2]), float(self.est.x[11]), self.model, self.Ts, self.v_max)
        if not self.lost and self.pub is not None:
            self.cmd_seq += 1
            frame = P.CommandFrame(
                self.cmd_seq, self.answers, float(u[0]), float(u[1]), v, P.CMD_ENABLE, self.epoch, self.sensor_epoch
            ).encode()
            self._sent[self.cmd_seq] = frame  # before the put: the looped-back copy may arrive at once
            self._sent.pop(self.cmd_seq - SENT_KEPT, None)
            self.pub.put(frame)
            self.commands_sent += 1
        self.v_s_cmd = v
        self.est.predict(float(u[0]), float(u[1]), v)
        return float(u[2])

    def reset(self, x: np.ndarray) -> None:
        """Nothing to reset on a real rig; the estimator restarts from the next frame."""
        self._restart = True

    # ------------------------------------------------------------------------------------ reporting
    def bridge_status(self) -> dict[str, object]:
        age = time.perf_counter() - self._rx
        return {
            "robot": self.robot,
            "connected": not self.lost,
            "alarm": self.alarm,
            "zenoh": session_report(self.session, self.zenoh, self.bound),
            "liveliness": self._alive,
            "last_frame_age_ms": age * 1e3 if math.isfinite(age) else None,
            "sensor_frames": self.counters.as_dict(),
            "commands_sent": self.commands_sent,
            "connections": self.connections,
            "read_only": self.cfg.read_only,
            "commands_seen": self.commands_seen,
            "max_frame_gap": {"ms": self.max_gap_s * 1e3, "frames": self.max_gap_seq, "at_monotonic": self.max_gap_at},
            "lost_at_monotonic": self.lost_at,
            "authority": {
                "engine": f"{self.epoch:08x}",
                "alarm": self.authority_alarm(),
                "foreign_commands": {
                    ("malformed" if e == -1 else "other" if e == -2 else f"{e:08x}"): dict(f)
                    for e, f in list(self.foreign.items())
                },
                "bridge": (self._bridge_authority or {}).get("authority"),
            },
            "estimator": {"bias": self.est.b.tolist(), "innovation": self.est.innovation.tolist()},
        }

    def close(self) -> None:
        """Undeclare in order (token, subscribers, publisher), then close the session."""
        if self._closed:
            return
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for ent in (self.token, self.alive_sub, self.sub, self.cmd_sub, self.status_sub, self.pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    pass
        self.session.close()
