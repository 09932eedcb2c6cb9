"""A worker process for engine work that would hold the GIL: the server's loop thread must keep its deadlines.

Why a process: the server also runs the 100 Hz control loop in a thread, and a diagnose or a controller design
holds the CPU for seconds or milliseconds; inside the server's process it would hold the GIL and make the loop
miss deadlines. So such work runs in a child process (spawn, niced, SCHED_OTHER, one call at a time, SIGINT
ignored, exits when the server dies, even by kill -9) and the server only moves messages.

A task function is a module-level `func(args, progress) -> payload`; `progress(fraction | None, message)`
reaches the server at once. The messages both ways are the small frozen dataclasses below (pickled by the
multiprocessing queues); `None` in the inbox asks the child to exit.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import signal
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

#: Reports progress from inside a task function: (fraction 0..1 or None, message).
Progress = Callable[[float | None, str], None]
#: What the worker runs: a module-level function of (args, progress) returning a picklable payload.
TaskFunc = Callable[[dict, Progress], object]


@dataclass(frozen=True)
class WorkerCall:
    """Server -> worker: run `func(args, progress)` as task `task_id`."""

    task_id: str
    func: TaskFunc
    args: dict


@dataclass(frozen=True)
class WorkerProgress:
    """Worker -> server: a task's progress."""

    task_id: str
    fraction: float | None  #: 0..1, None where the task cannot estimate it
    message: str


@dataclass(frozen=True)
class WorkerDone:
    """Worker -> server: a task returned its payload."""

    task_id: str
    payload: object


@dataclass(frozen=True)
class WorkerFailed:
    """Worker -> server: a task raised; `value_error` tells bad input (ValueError) from a fault."""

    task_id: str
    message: str
    value_error: bool


WorkerMessage = WorkerProgress | WorkerDone | WorkerFailed


class WorkerError(Exception):
    """A task raised in the worker, or the worker died; `value_error` tells bad input (ValueError) from a fault."""

    def __init__(self, message: str, value_error: bool) -> None:
        super().__init__(message)
        self.value_error = value_error


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(3)  # the server is gone (kill -9 too): never linger as an orphan
        time.sleep(0.5)


def _child_main(inbox, outbox, parent_pid: int, nice: int) -> None:
    """The worker process: run calls from `inbox`, report progress and outcome on `outbox`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the server, which stops us
    with contextlib.suppress(AttributeError, OSError):  # the server's threads run SCHED_FIFO: not its workers
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(nice)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    while True:
        call: WorkerCall | None = inbox.get()
        if call is None:
            return

        def progress(fraction: float | None, message: str, _id: str = call.task_id) -> None:
            outbox.put(WorkerProgress(_id, fraction, message))

        try:
            outbox.put(WorkerDone(call.task_id, call.func(call.args, progress)))
        except Exception as exc:  # reported to the client; the worker lives on
            text = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            outbox.put(WorkerFailed(call.task_id, text, isinstance(exc, ValueError)))


class WorkerProcess:
    """One spawned child process running calls one at a time; restarted after a stop or a crash."""

    def __init__(self, name: str, nice: int = 10) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._name = name
        self._nice = nice
        self._proc = None
        self._inbox = self._outbox = None
        self._call_lock = threading.Lock()

    def ensure_started(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            return
        self._inbox, self._outbox = self._ctx.Queue(), self._ctx.Queue()  # fresh: a killed child may break old ones
        self._proc = self._ctx.Process(
            target=_child_main, name=self._name, daemon=True, args=(self._inbox, self._outbox, os.getpid(), self._nice)
        )
        self._proc.start()

    def send(self, task_id: str, func: TaskFunc, args: dict) -> None:
        self.ensure_started()
        self._inbox.put(WorkerCall(task_id, func, args))

    def receive(self, timeout: float) -> WorkerMessage | None:
        """The next message from the child, or None after `timeout` s."""
        try:
            return self._outbox.get(timeout=timeout) if self._outbox is not None else None
        except queue.Empty:
            return None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.exitcode

    def stop(self, polite: bool = False) -> None:
        """End the child: ask it (`polite`, when idle), else SIGTERM, then SIGKILL after 1 s."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if polite and proc.is_alive() and self._inbox is not None:
            with contextlib.suppress(Exception):
                self._inbox.put(None)
                proc.join(1.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(1.0)
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)
        for q in (self._inbox, self._outbox):
            if q is not None:
                q.cancel_join_thread()
                q.close()
        self._inbox = self._outbox = None

    def call(self, func: TaskFunc, args: dict, timeout: float) -> object:
        """Run one call and wait for its payload (WorkerError if it raised; TimeoutError, the child restarted)."""
        with self._call_lock:
            call_id = uuid.uuid4().hex
            self.send(call_id, func, args)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                msg = self.receive(0.1)
                if msg is None:
                    if not self.alive:
                        code = self.exitcode
                        self.stop()
                        raise WorkerError(f"the worker process died (exit code {code})", False)
                    continue
                if msg.task_id != call_id or isinstance(msg, WorkerProgress):
                    continue
                if isinstance(msg, WorkerDone):
                    return msg.payload
                raise WorkerError(msg.message, msg.value_error)
            self.stop()
            raise TimeoutError(f"no answer within {timeout:g} s")
