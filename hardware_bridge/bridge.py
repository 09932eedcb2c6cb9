"""The bridge process (`umm bridge`): the rig (emulator or TwinCAT) on Zenoh, with the command watchdog.

Every Ts the bridge reads the rig's sensors and publishes a sensor frame on umm/<robot>/sensors (priority
REAL_TIME, congestion control DROP, express: no batching), waits a bounded time for the command answering it
(umm/<robot>/commands), and applies the newest valid command. When no valid command has arrived for
`watchdog_s` (50 ms) the rig is put in its safe state (pendulum torques 0, stepper velocity 0) from that
instant on, until valid commands return. It declares the liveliness token umm/<robot>/alive/bridge and
publishes a JSON status on umm/<robot>/status twice a second. SIGTERM/SIGINT: safe state, then the Zenoh
entities are undeclared and the session closed, in order.

It obeys one commander (`authority.CommandAuthority`): the engine whose liveliness token
umm/<robot>/alive/engine/<epoch> it bound to; commands of any other epoch, for another sensor epoch or with a
stale `answers` are refused and counted by reason, would-be second commanders are reported in the status. And
it guards the machine whatever it is told (`guard.Guard`, before every `backend.apply`): torques and speed
within the rig's limits, the stepper never driven towards an end stop closer than its braking distance, and
pendulum angles outside the envelope hold the rig in its safe state with the reason.
"""

from __future__ import annotations

import math
import os
import random
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from hardware_bridge import protocol as P
from hardware_bridge.authority import CommandAuthority
from hardware_bridge.guard import Guard, GuardSettings
from hardware_bridge.zenoh_config import merged_config, open_session, session_report

#: SCHED_FIFO priority of the bridge loop and of the Zenoh threads (the engine loop uses the same, 20).
REALTIME_PRIORITY = 20
RTT_WINDOW = 10_000  #: round trips kept for the status percentiles


def set_realtime(priority: int = REALTIME_PRIORITY) -> str:
    """Ask Linux for SCHED_FIFO for the calling thread; what was granted, as text (never raises)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (AttributeError, OSError) as exc:
        return f"normal ({type(exc).__name__}: real-time scheduling not permitted)"


@contextmanager
def realtime_threads(priority: int = REALTIME_PRIORITY) -> Iterator[bool]:
    """Threads started inside (Zenoh's runtime: app, net, acc) inherit SCHED_FIFO; the caller's policy is
    restored after. Without privilege nothing changes. Frames then keep flowing while the machine is busy."""
    try:
        old, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        yield False
        return
    try:
        yield True
    finally:
        try:
            os.sched_setscheduler(0, old, old_param)
        except OSError:
            pass


def zenoh_config(
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    lease_ms: int = 1000,
    config_file: str | os.PathLike | None = None,
    mode: str | None = None,
):
    """A Zenoh config (zenoh.Config): explicit endpoints, multicast scouting off, a short link lease, under the
    user's Zenoh file if given (`hardware_bridge.zenoh_config`: the merge rule). No listener unless `listen`
    asks for one; `mode` None: peer if it listens, else a client of what it connects to.

    The lease (transport/link/tx/lease, both ends) bounds how long a frozen peer goes unnoticed by
    liveliness; lost frames are caught much sooner by the frame watchdogs.
    """
    from hardware_bridge.zenoh_config import merged_config

    return merged_config(connect, listen, lease_ms, config_file, mode=mode).config


def realtime_publisher(session, key: str):
    """A publisher for real-time traffic: Priority.REAL_TIME, CongestionControl.DROP, express (no batching)."""
    import zenoh

    return session.declare_publisher(
        key, priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.DROP, express=True
    )


class Backend(Protocol):
    """What the bridge needs from a rig."""

    name: str

    def sample(self, seq: int, epoch: int) -> P.SensorFrame: ...

    def apply(self, tau_p1: float, tau_p2: float, v_s_cmd: float, safe_after_s: float | None) -> None: ...

    def close(self) -> None: ...


class EmulatorBackend:
    """The rig emulator behind the bridge (`emulator.RigEmulator`), integrated once per cycle."""

    name = "emulator"

    def __init__(self, effects: tuple[str, ...] = (), seed: int = 0, noise: bool = True, p_s0: float = 0.0) -> None:
        from hardware_bridge.emulator import EmulatorSettings, RigEmulator
        from umm_engine.lab.catalog import LabModel
        from umm_engine.lab.synth import parse_effect
        from umm_engine.model.params import table1

        lab = LabModel(table1(), tuple(parse_effect(e) for e in effects)) if effects else None
        x0 = np.zeros(12)
        x0[10] = p_s0
        self.rig = RigEmulator(x0, EmulatorSettings(noise=noise, seed=seed), lab)
        self.rig.x[:] = _rest(self.rig, x0)

    def sample(self, seq: int, epoch: int) -> P.SensorFrame:
        return self.rig.sample(seq, epoch)

    def apply(self, tau_p1: float, tau_p2: float, v_s_cmd: float, safe_after_s: float | None) -> None:
        self.rig.advance(tau_p1, tau_p2, v_s_cmd, safe_after_s)

    def close(self) -> None:
        pass


def _rest(rig, x0: np.ndarray) -> np.ndarray:
    """The emulated rig at rest in its safe state (no torque): the plumb equilibrium at x0's slider position."""
    from umm_engine.model.equilibrium import solve

    try:
        eq = solve(rig.model, float(x0[10]), "plumb")
        return eq.x_r.copy()
    except ValueError:
        return x0


@dataclass(frozen=True)
class BridgeConfig:
    """How `umm bridge` runs (times in s)."""

    robot: str
    backend: str = "emulator"  #: "emulator" or "twincat"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    Ts: float = 0.01
    watchdog_s: float = 0.05  #: no valid command this long -> safe state
    command_wait_s: float = 0.006  #: how long a cycle waits for the command answering its sensor frame
    drop_rate: float = 0.0  #: share of sensor frames dropped on purpose (fault injection)
    truth: bool = False  #: emulator: also publish the true state on umm/<robot>/truth
    lease_ms: int = 1000
    zenoh_config: str | None = None  #: the user's Zenoh JSON5 file (--zenoh-config / ZENOH_CONFIG), merged over ours
    zenoh_config_source: str | None = None  #: where it was named: "--zenoh-config" or "ZENOH_CONFIG"
    default_endpoint: str | None = None  #: listened on when neither the endpoints above nor the file name one
    effects: tuple[str, ...] = ()  #: emulator: hidden catalog effects, "NAME:param=value"
    noise: bool = True
    seed: int = 0
    status_period_s: float = 0.5
    theta_envelope: float = 2.5  #: |theta_p1|, |theta_p2| beyond this (rad) -> safe state (the guard)
    travel_margin: float = 0.005  #: the guard stops the slider at least this short of the travel (m)
    answers_window: int = 5  #: a command must answer one of the newest this many + 1 sensor frames
    extra: dict = field(default_factory=dict)  #: backend options (twincat: symbol map, AMS address)


class Bridge:
    """The bridge loop (module docstring). `run(stop)` until `stop` is set; `close()` releases Zenoh."""

    def __init__(self, cfg: BridgeConfig, backend: Backend) -> None:
        self.cfg = cfg
        self.backend = backend
        self.robot = P.check_robot_id(cfg.robot)
        self.epoch = random.getrandbits(32)
        self.cmd_counters = P.Counters()
        self._seq = P.SequenceTracker(self.cmd_counters)
        self._cond = threading.Condition()
        self._cmd: P.CommandFrame | None = None
        self._cmd_rx = -math.inf  #: perf_counter time of the newest valid command
        self.sent = self.dropped = self.overruns = self.safe_entries = self.late_commands = 0
        self._pub_seq, self._t_pub = -1, 0.0  #: the newest published sensor frame and when
        self.rtt = np.zeros(RTT_WINDOW)  #: sensor-to-command round trips, s (ring)
        self.n_rtt = 0
        self.safe = True
        self.safe_at: float | None = None  #: time.monotonic() when the safe state last began
        self.safe_after_command_s: float | None = None  #: ... how long after the last valid command, s
        self.seq = 0
        self._rng = random.Random(cfg.seed + 1)
        self.started = time.time()
        self.authority = CommandAuthority(cfg.answers_window)
        self.guard = Guard(
            GuardSettings(
                theta_max=cfg.theta_envelope, margin=cfg.travel_margin, hysteresis=min(0.1, cfg.theta_envelope / 2)
            )
        )
        self._sampled = -1  #: seq of the newest sensor frame sampled (published or dropped on purpose)
        self.safe_reason: str | None = "no command yet"  #: why the rig is in its safe state now
        # Zenoh's runtime threads and the Python thread that runs our callbacks (zenoh-python's pyo3 closure
        # thread, made at declare_subscriber) inherit SCHED_FIFO: a normal-priority callback thread holding the
        # GIL, preempted by some busy process, stalled this loop for 80-200 ms (priority inversion).
        self.zenoh = merged_config(
            cfg.connect,
            cfg.listen,
            cfg.lease_ms,
            cfg.zenoh_config,
            cfg.zenoh_config_source,
            mode=None,
            default_endpoint=cfg.default_endpoint,
            default_role="listen",
        )
        with realtime_threads():
            self.session, self.bound = open_session(self.zenoh)  # bound: the locators it really listens on
            self.pub = realtime_publisher(self.session, P.key_sensors(self.robot))
            self.pub_truth = realtime_publisher(self.session, P.key_truth(self.robot)) if cfg.truth else None
            self.pub_status = self.session.declare_publisher(P.key_status(self.robot))
            # the engines' tokens first (history: those already there), so the commander is known before its frames
            self.engines_sub = self.session.liveliness().declare_subscriber(
                P.key_alive(self.robot, "engine") + "/*", self._on_engine_token, history=True
            )
            self.sub = self.session.declare_subscriber(P.key_commands(self.robot), self._on_command)
            self.token = self.session.liveliness().declare_token(P.key_alive(self.robot, "bridge"))
        self._closed = False

    # ------------------------------------------------------------------------------------ commands
    def _on_command(self, sample) -> None:
        """Zenoh callback thread: decode, check, keep the newest valid command (no rig I/O here)."""
        try:
            cmd = P.decode_command(sample.payload.to_bytes())
        except P.FrameError as exc:
            self.cmd_counters.refuse(exc)
            return
        if self.authority.check(cmd, self.epoch, self._sampled) is not None:
            return  # not the bound commander, or not an answer to a recent frame of ours: refused, counted
        verdict = self._seq.check(cmd.epoch, cmd.seq)
        if verdict in ("duplicate", "reordered"):
            return
        self.cmd_counters.accepted += 1
        now = time.perf_counter()
        if cmd.sensor_epoch == self.epoch and cmd.answers == self._pub_seq:
            self.rtt[self.n_rtt % RTT_WINDOW] = now - self._t_pub
            self.n_rtt += 1
        with self._cond:
            self._cmd = cmd
            self._cmd_rx = time.perf_counter()
            self._cond.notify_all()

    def _on_engine_token(self, sample) -> None:
        """Zenoh callback: an engine's liveliness token appeared or went (binds and unbinds the commander)."""
        import zenoh

        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.authority.token_put(key)
        else:
            self.authority.token_delete(key)

    # ------------------------------------------------------------------------------------ the loop
    def run(self, stop: threading.Event) -> None:
        cfg = self.cfg
        period = cfg.Ts
        next_t = time.perf_counter()
        next_status = next_t
        while not stop.is_set():
            now = time.perf_counter()
            if now < next_t and stop.wait(next_t - now):
                break
            t_k = time.perf_counter()
            frame = self.backend.sample(self.seq, self.epoch)
            self._sampled = self.seq
            tripped = self.guard.envelope(frame)
            if cfg.drop_rate > 0 and self._rng.random() < cfg.drop_rate:
                self.dropped += 1
            else:
                self._pub_seq, self._t_pub = self.seq, time.perf_counter()
                self.pub.put(frame.encode())
                self.sent += 1
            if self.pub_truth is not None:
                self.pub_truth.put(P.encode_truth(self.epoch, self.seq, self.backend.rig.x))
            k = self.seq
            with self._cond:
                self._cond.wait_for(
                    lambda k=k: (
                        (self._cmd is not None and self._cmd.sensor_epoch == self.epoch and self._cmd.answers >= k)
                        or stop.is_set()
                    ),
                    timeout=max(0.0, t_k + cfg.command_wait_s - time.perf_counter()),
                )
                cmd, rx = self._cmd, self._cmd_rx
            if cmd is None or cmd.sensor_epoch != self.epoch or cmd.answers < k:
                self.late_commands += 1
            silence_end = rx + cfg.watchdog_s  # safe from here on unless a newer command arrives
            enabled = cmd is not None and bool(cmd.flags & P.CMD_ENABLE) and tripped is None
            if not enabled:
                safe_after: float | None = 0.0
            else:
                rel = silence_end - t_k
                safe_after = None if rel >= period else max(0.0, rel)
            if safe_after is not None and not self.safe:
                self.safe_entries += 1
                self.safe_at = time.monotonic() - (time.perf_counter() - (t_k + safe_after))  # when it began
                self.safe_after_command_s = (t_k + safe_after) - rx if math.isfinite(rx) else None
            if safe_after is not None:
                self.safe_reason = (
                    f"guard: {tripped}"
                    if tripped is not None
                    else "no command yet"
                    if cmd is None
                    else "commanded (enable off)"
                    if not cmd.flags & P.CMD_ENABLE
                    else f"watchdog: no valid command for {cfg.watchdog_s * 1e3:.0f} ms"
                )
            else:
                self.safe_reason = None
            self.safe = safe_after is not None
            if enabled:
                self.backend.apply(*self.guard.limit(cmd.tau_p1, cmd.tau_p2, cmd.v_s_cmd, frame.p_s), safe_after)
            else:
                self.backend.apply(0.0, 0.0, 0.0, 0.0)
            self.seq += 1
            if t_k >= next_status:
                self._status()
                next_status = t_k + cfg.status_period_s
            next_t += period
            end = time.perf_counter()
            if end > next_t + period:  # a whole period behind: skip rather than burst
                self.overruns += 1
                next_t = end
        self.backend.apply(0.0, 0.0, 0.0, 0.0)  # leave the rig in its safe state

    def status(self) -> dict[str, object]:
        """The status document (PROTOCOL.md); command refusals by reason include the authority's."""
        commands = self.cmd_counters.as_dict()
        commands["refused"] = {**commands["refused"], **self.authority.status()["refused"]}
        return {
            "robot": self.robot,
            "backend": self.backend.name,
            "epoch": self.epoch,
            "seq": self.seq,
            "safe_state": self.safe,
            "safe_entries": self.safe_entries,
            "safe_at_monotonic": self.safe_at,
            "safe_after_command_s": self.safe_after_command_s,
            "sensor_frames_sent": self.sent,
            "sensor_frames_dropped_on_purpose": self.dropped,
            "late_commands": self.late_commands,
            "overruns": self.overruns,
            "commands": commands,
            "rtt_us": self.rtt_summary(),
            "uptime_s": time.time() - self.started,
            "safe_reason": self.safe_reason,
            "authority": {**self.authority.status(), "now_unix": time.time()},
            "guard": self.guard.status(),
        }

    def rtt_summary(self) -> dict[str, float | int | None]:
        """Sensor frame published -> its command received, over the last RTT_WINDOW cycles, us."""
        n = min(self.n_rtt, RTT_WINDOW)
        if n == 0:
            return {"n": 0, "p50": None, "p99": None, "max": None}
        a = self.rtt[:n] * 1e6
        return {"n": n, "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

    def zenoh_status(self) -> dict[str, object]:
        """The Zenoh session: config file, mode, configured endpoints, locators listened on, open links."""
        return session_report(self.session, self.zenoh, self.bound)

    def _status(self) -> None:
        try:
            self.pub_status.put(P.encode_status({**self.status(), "zenoh": self.zenoh_status()}))
        except Exception:
            pass

    def close(self) -> None:
        """Undeclare in order (token, subscriber, publishers), then close the session."""
        if self._closed:
            return
        self._closed = True
        for ent in (self.token, self.sub, self.engines_sub, self.pub, self.pub_truth, self.pub_status):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:
                    pass
        self.session.close()
        self.backend.close()


def make_backend(cfg: BridgeConfig) -> Backend:
    if cfg.backend == "emulator":
        return EmulatorBackend(cfg.effects, cfg.seed, cfg.noise)
    if cfg.backend == "twincat":
        from hardware_bridge.twincat import TwinCATBackend, TwinCATSettings

        return TwinCATBackend(TwinCATSettings.from_extra(cfg.extra))
    raise ValueError(f"backend = {cfg.backend!r}: allowed 'emulator', 'twincat'")
