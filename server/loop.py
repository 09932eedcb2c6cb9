"""The real-time engine loop: one thread, Ts = 0.01 s, controller + rig, independent of HTTP load.

Each tick: apply queued commands, start the next queued job when idle, `Supervisor.step`, step the rig, write
the sample into a ring buffer (telemetry and recorder read it) and hand events to the recorder. Nothing in a
tick waits on I/O, a lock held by HTTP, or the network: commands arrive through a queue, jobs through a
deque, and disk writes happen in the recorder thread. Each tick's step time and lateness are measured.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from server.store import SIGNALS
from umm_engine import _kernels as _k
from umm_engine.schedule import GainSchedule
from umm_engine.simulate import SimulationDiverged
from umm_engine.supervisor import Event, Move, Supervisor

N_SIGNALS = len(SIGNALS)
#: SCHED_FIFO priority of the loop thread when the OS allows it (1-99; kernel threads sit around 50).
REALTIME_PRIORITY = 20
#: SCHED_FIFO priority of every other thread of the service (HTTP, recorder, console), below the loop's.
SERVICE_PRIORITY = 10
_COL = {name: i for i, name in enumerate(SIGNALS)}


def service_priority(priority: int = SERVICE_PRIORITY) -> str:
    """Put the calling thread, and every thread it starts later, in SCHED_FIFO `priority` (by default below the
    loop, which asks for REALTIME_PRIORITY the same way); what the OS granted, as text.

    Why: the loop needs the GIL each tick. A normal-priority thread holding the GIL and preempted by some
    other busy process stalls the real-time loop behind it (priority inversion: 80 ms gaps under load).
    Threads that may hold the GIL therefore all run real-time; spawned worker processes drop back to normal
    (`tasks._child_main`). Without privilege nothing changes.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (AttributeError, OSError) as exc:
        return f"normal ({type(exc).__name__}: real-time scheduling not permitted)"


class SampleRing:
    """The last `capacity` samples (rows of SIGNALS); `seq` counts every sample ever written."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.capacity = capacity
        self.data = np.zeros((capacity, N_SIGNALS))
        self.seq = 0  #: number of samples written; the newest is seq - 1

    def write(self, row: np.ndarray) -> None:
        self.data[self.seq % self.capacity] = row
        self.seq += 1  # published after the row is complete

    def latest(self) -> tuple[int, np.ndarray] | None:
        s = self.seq
        return None if s == 0 else (s - 1, self.data[(s - 1) % self.capacity].copy())

    def since(self, start: int, stop: int | None = None) -> np.ndarray:
        """Rows with sequence numbers in [start, stop) still held (a copy)."""
        stop = self.seq if stop is None else min(stop, self.seq)
        start = max(start, stop - self.capacity + 1)
        if stop <= start:
            return np.zeros((0, N_SIGNALS))
        idx = np.arange(start, stop) % self.capacity
        return self.data[idx].copy()


class LoopStats:
    """Step-time and lateness statistics over the last `window` ticks, and counts since start."""

    def __init__(self, period: float, window: int = 6000) -> None:
        self.period = period
        self.ticks = 0
        self.misses = 0  #: ticks that ended after their deadline (the next tick's start), skipped ticks included
        self.skipped = 0  #: ticks dropped to catch up after falling a whole period behind
        self._step = np.zeros(window)
        self._late = np.zeros(window)
        self._n = 0
        self.max_step = 0.0

    def record(self, step_s: float, late_s: float) -> None:
        i = self._n % len(self._step)
        self._step[i] = step_s
        self._late[i] = late_s
        self._n += 1
        self.ticks += 1
        if step_s > self.max_step:
            self.max_step = step_s

    def summary(self) -> dict[str, object]:
        n = min(self._n, len(self._step))
        step = self._step[:n] * 1e6
        late = self._late[:n] * 1e6

        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if len(a) else None

        return {"period_s": self.period, "ticks": self.ticks, "deadline_misses": self.misses,
                "skipped_ticks": self.skipped,
                "miss_ratio": self.misses / self.ticks if self.ticks else 0.0,
                "step_us": {"p50": pct(step, 50), "p99": pct(step, 99), "max": float(self.max_step * 1e6)},
                "wake_late_us": {"p50": pct(late, 50), "p99": pct(late, 99), "max": pct(late, 100)},
                "window_ticks": n}


@dataclass(frozen=True)
class SetSchedule:
    schedule: GainSchedule
    info: dict  #: what /controller reports once applied
    done: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class CancelJob:
    job_id: str
    reason: str = "cancelled by the operator"


@dataclass(frozen=True)
class Stop:
    done: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class Disturbance:
    pendulum: int  #: 1 or 2
    torque: float  #: N m
    duration_s: float


class EngineLoop:
    """Runs `supervisor` on `rig` every Ts in its own thread; `submit()` commands from any thread."""

    def __init__(self, rig, supervisor: Supervisor, controller_info: dict, Ts: float = 0.01,
                 ring: SampleRing | None = None, realtime: bool = True) -> None:
        self.rig = rig
        self.sup = supervisor
        self.Ts = Ts
        self.ring = ring or SampleRing()
        self.stats = LoopStats(Ts)
        self.controller = dict(controller_info)
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()  #: (kind, seq, payload) for the recorder
        self.jobs: deque[tuple[str, tuple[Move, ...]]] = deque()
        self.jobs_lock = threading.Lock()
        self.current_job: str | None = None
        self.alarm: str | None = None
        self.k = 0  #: tick count; loop time t = k Ts
        self._pulses: list[list[float]] = []  #: [pendulum, torque, samples left]
        self._row = np.zeros(N_SIGNALS)
        self._q = np.zeros(6)
        self._pe = np.zeros(3)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.want_realtime = realtime
        self.scheduling = "normal"  #: what the OS granted the loop thread
        self._paced = bool(getattr(rig, "paced", False))  #: a networked rig (Zenoh): ticks follow its frames
        self._watching = bool(getattr(getattr(rig, "cfg", None), "read_only", False))  #: watch another engine
        self._rig_lost = False
        self._anchored = 0  #: the rig connection the controller was last re-anchored on

    # ------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Run the first tick here (it compiles or loads the numba kernels: up to a second), then the thread."""
        self.tick()
        self.stats = LoopStats(self.Ts)
        self._thread = threading.Thread(target=self._run, name="umm-engine-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def t(self) -> float:
        return self.k * self.Ts

    def submit(self, cmd: object) -> None:
        self.commands.put(cmd)

    def enqueue_job(self, job_id: str, moves: tuple[Move, ...]) -> None:
        with self.jobs_lock:
            self.jobs.append((job_id, moves))

    def dequeue_job(self, job_id: str) -> bool:
        """Remove a queued (not yet started) job; False if it is not in the queue."""
        with self.jobs_lock:
            for item in self.jobs:
                if item[0] == job_id:
                    self.jobs.remove(item)
                    return True
        return False

    def queued_ids(self) -> list[str]:
        with self.jobs_lock:
            return [j for j, _ in self.jobs]

    # ------------------------------------------------------------------------------------ the loop
    def _run(self) -> None:
        if self.want_realtime:  # SCHED_FIFO for this thread; without privilege it stays as it is
            self.scheduling = service_priority(REALTIME_PRIORITY)
        if self._paced:
            self._run_paced()
            return
        period = self.Ts
        next_t = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            if now < next_t:
                time.sleep(next_t - now)
            start = time.perf_counter()
            self.tick()
            end = time.perf_counter()
            self.stats.record(end - start, max(0.0, start - next_t))
            deadline = next_t + period
            if end > deadline:
                self.stats.misses += 1
            next_t = deadline
            if end > next_t + period:  # a whole period behind: drop ticks rather than run a burst
                behind = int((end - next_t) / period)
                next_t += behind * period
                self.stats.misses += behind
                self.stats.skipped += behind

    def _run_paced(self) -> None:
        """The loop on a networked rig: each tick starts when its sensor frame arrives (`rig.wait`), or at the
        nominal time plus a grace when none came (the rig then predicts); a miss is a command that left later
        than `rig.cfg.deadline_s` after its frame."""
        period = self.Ts
        grace, budget = self.rig.cfg.frame_grace_s, self.rig.cfg.deadline_s
        next_t = time.perf_counter() + period
        while not self._stop.is_set():
            rx = self.rig.wait(next_t + grace)
            start = time.perf_counter()
            self.tick()
            end = time.perf_counter()
            self.stats.record(end - start, max(0.0, start - (rx if rx is not None else next_t)))
            if rx is not None and end - rx > budget:
                self.stats.misses += 1
            next_t = (rx if rx is not None else next_t) + period
            if end > next_t + period:
                next_t = end

    def _watch_rig(self, t: float, meas: np.ndarray) -> None:
        """A networked rig lost -> stop jobs, alarm; back -> clear the alarm, re-anchor at the measured p_s."""
        lost = self.rig.lost
        if lost and not self._rig_lost:
            self._rig_lost = True
            self.alarm = self.rig.alarm
            with self.jobs_lock:
                dropped = [j for j, _ in self.jobs]
                self.jobs.clear()
            for j in dropped:
                self.outbox.put(("job_dropped", self.ring.seq, {"job_id": j, "reason": self.alarm}))
            if self.sup.busy:
                self.sup.cancel(t, self.alarm or "bridge lost")
                self._handle(self.sup.pop_events())
        elif not lost and (self._rig_lost or self.rig.connections != self._anchored):
            self._rig_lost = False
            self._anchored = self.rig.connections
            if self.alarm is not None and self.alarm.startswith("bridge "):
                self.alarm = None
            if self.sup.busy:
                self.sup.cancel(t, "bridge reconnected")
                self._handle(self.sup.pop_events())
            self.sup.reanchor(float(meas[10]))  # the rig stood in its safe state: hold where it is

    def tick(self) -> None:
        """One control period (public so tests and benchmarks can drive the loop without the clock)."""
        t = self.k * self.Ts
        self._apply_commands(t)
        if not self.sup.busy and self.current_job is None and not self.sup.moving and not self._rig_lost:
            self._start_next(t)
        meas = self.rig.measure()
        if self._paced:
            self._watch_rig(t, meas)
        u = self.sup.step(t, meas)
        td1 = td2 = 0.0
        if self._pulses:
            td1, td2 = self._disturbance()
        try:
            f_s = self.rig.step(u, td1, td2)
        except SimulationDiverged as exc:
            self._diverged(t, str(exc))
            f_s = 0.0
        self._write_row(t, meas, u, td1, td2, f_s)
        events = self.sup.pop_events() if self.sup.events else None
        if events:
            self._handle(events)
        self.k += 1

    def _write_row(self, t, meas, u, td1, td2, f_s) -> None:
        """One sample in SIGNALS order: the rig's true state when it knows it (the simulator), else the
        measurement; the input that acted (disturbance included), references, end effector, raw command."""
        row = self._row
        x = self.rig.x if hasattr(self.rig, "x") else meas
        row[0] = t
        row[1:13] = x
        if self._watching:  # a read-only rig: the inputs seen on the wire, not this engine's idle controller
            row[13], row[14], _ = self.rig.observed_input()
        else:
            row[13] = u[0] + td1
            row[14] = u[1] + td2
        row[15] = f_s
        row[16] = self.sup.p_ref
        row[17] = self.sup.r[0]
        row[18] = self.sup.r[1]
        self._q[:] = x[0::2]
        _k.end_effector(self._q, self.sup.model.p, self._pe)
        row[19:22] = self._pe
        row[22] = td1
        row[23] = td2
        row[24:27] = self.sup.raw
        row[27] = getattr(self.rig, "last_v_cmd", math.nan)  # the stepper velocity sent (a networked rig)
        self.ring.write(row)

    def _disturbance(self) -> tuple[float, float]:
        d = [0.0, 0.0]
        for p in self._pulses:
            d[int(p[0]) - 1] += p[1]
            p[2] -= 1
        self._pulses = [p for p in self._pulses if p[2] > 0]
        return d[0], d[1]

    def _start_next(self, t: float) -> None:
        with self.jobs_lock:
            if not self.jobs:
                return
            job_id, moves = self.jobs.popleft()
        self.sup.start_job(job_id, moves, t)
        self.current_job = job_id
        self.outbox.put(("job_started", self.ring.seq, {"job_id": job_id, "t": t,
                                                        "controller": dict(self.controller)}))
        self._handle(self.sup.pop_events())

    def _handle(self, events: list[Event]) -> None:
        seq = self.ring.seq
        reports = [r.as_dict() for r in self.sup.job.reports] if self.sup.job is not None else None
        for e in events:
            payload = {"event": e, "reports": reports}
            if e.kind in ("job_done", "job_failed", "job_cancelled"):
                payload["reports"] = self._final_reports
                self.current_job = None
            self.outbox.put((e.kind, seq, payload))

    @property
    def _final_reports(self) -> list[dict] | None:
        job = self.sup.last_job
        return None if job is None else [r.as_dict() for r in job.reports]

    def _apply_commands(self, t: float) -> None:
        while True:
            try:
                cmd = self.commands.get_nowait()
            except queue.Empty:
                return
            if isinstance(cmd, SetSchedule):
                self.sup.set_schedule(cmd.schedule)
                self.controller = dict(cmd.info)
                cmd.done.set()
            elif isinstance(cmd, CancelJob):
                if self.current_job == cmd.job_id and self.sup.busy:
                    self.sup.cancel(t, cmd.reason)
                    self._handle(self.sup.pop_events())
            elif isinstance(cmd, Stop):
                with self.jobs_lock:
                    dropped = [j for j, _ in self.jobs]
                    self.jobs.clear()
                for j in dropped:
                    self.outbox.put(("job_dropped", self.ring.seq, {"job_id": j, "reason": "stopped"}))
                self._pulses.clear()
                self.sup.hold(t)
                self._handle(self.sup.pop_events())
                cmd.done.set()
            elif isinstance(cmd, Disturbance):
                self._pulses.append([cmd.pendulum, cmd.torque, max(1, round(cmd.duration_s / self.Ts))])

    def _diverged(self, t: float, why: str) -> None:
        """The simulated plant left its envelope: cancel, put the rig back at rest at the reference, alarm."""
        self.alarm = f"t = {t:.2f} s: {why}; the simulator was reset to rest"
        if self.sup.busy:
            self.sup.cancel(t, why)
            self._handle(self.sup.pop_events())
        law = self.sup.schedule.law_at(self.sup.p_ref)
        self.rig.reset(law["x_r"])
        self.sup.z[:] = 0.0
        self.sup.b[:] = 0.0
