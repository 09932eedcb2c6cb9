"""Background tasks of the model lab: a persistent task registry and a worker process that runs them.

Why a process: the server also runs the 100 Hz control loop in a thread, and a diagnose holds the CPU for
seconds; inside the server's process it would hold the GIL and make the loop miss deadlines. So every job
runs in a child process (spawn, niced, one at a time, SIGINT ignored, exits when the server dies, even by
kill -9) and the server only moves messages and small files. A job is a module-level function
`func(args, progress) -> payload`; `progress(fraction | None, message)` reaches the task record at once.

Records: one JSON file per task, `<dir>/<id>.json`, written atomically (tmp + fsync + os.replace) on every
change of status and at most once a second while progress moves; the result beside it as `<id>.result.json`.
After a restart, finished tasks are listed again; tasks that were queued or running are marked failed with
"interrupted by a server restart".
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import multiprocessing
import os
import queue
import signal
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

STATUSES = ("queued", "running", "done", "failed", "cancelled")
ACTIVE = ("queued", "running")
INTERRUPTED = "interrupted by a server restart"
#: Finished task records kept on disk (oldest pruned at start).
MAX_KEPT = 500
#: Seconds between progress writes of a running task (a kill -9 loses at most this much progress).
PERSIST_EVERY_S = 1.0

Job = Callable[[dict, Callable[[float | None, str], None]], object]
#: Turns a job's payload into the result JSON (bytes), in the server process (e.g. records a ledger version).
Finish = Callable[[object], bytes]


class QueueFull(Exception):
    """More tasks are waiting than the queue takes."""


class TaskStateError(Exception):
    """The task cannot do what was asked in its current status (e.g. cancel a finished task)."""


class JobError(Exception):
    """A job raised in the worker; `value_error` tells bad input (ValueError) from a fault."""

    def __init__(self, message: str, value_error: bool) -> None:
        super().__init__(message)
        self.value_error = value_error


def now_iso() -> str:
    """UTC time, ISO 8601 with milliseconds (as the ledger writes it)."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def write_synced(path: Path, data: bytes | bytearray) -> None:
    """Write a file and fsync it (durable before it is renamed into place)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write(path: Path, data: bytes | bytearray) -> None:
    """Write a whole file or nothing: tmp beside it, fsync, os.replace."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    write_synced(tmp, data)
    os.replace(tmp, path)


def plain_json(x: object) -> object:
    """JSON types only: numpy to lists and floats, non-finite floats to None (strict JSON has no NaN)."""
    if isinstance(x, Mapping):
        return {str(k): plain_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain_json(v) for v in x]
    if hasattr(x, "tolist") and callable(x.tolist):
        return plain_json(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def json_bytes(doc: object) -> bytes:
    """Compact strict JSON of `doc` (after plain_json)."""
    return json.dumps(plain_json(doc), allow_nan=False, separators=(",", ":")).encode()


@dataclass
class TaskRecord:
    """One background task as the API shows it (the result lives in its own file)."""

    id: str
    kind: str  #: "compare", "diagnose", "fit"
    dataset_id: str
    params: dict  #: the request that started it
    status: str = "queued"
    progress: float | None = None  #: 0..1 where the job can estimate it
    message: str = ""  #: latest progress message
    created_at: str = field(default_factory=now_iso)
    started_at: str | None = None
    finished_at: str | None = None
    error: str | None = None
    has_result: bool = False

    def as_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------------------------------ worker side


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(3)  # the server is gone (kill -9 too): never linger as an orphan
        time.sleep(0.5)


def _child_main(inbox, outbox, parent_pid: int, nice: int) -> None:
    """The worker process: run jobs from `inbox`, report progress and outcome on `outbox`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the server, which stops us
    with contextlib.suppress(AttributeError, OSError):  # the server's threads run SCHED_FIFO: not its workers
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(nice)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    while True:
        job = inbox.get()
        if job is None:
            return
        task_id, func, args = job

        def progress(fraction: float | None, message: str, _id: str = task_id) -> None:
            outbox.put(("progress", _id, fraction, message))

        try:
            outbox.put(("done", task_id, func(args, progress)))
        except Exception as exc:  # reported to the client; the worker lives on
            text = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            outbox.put(("failed", task_id, text, isinstance(exc, ValueError)))


class WorkerProcess:
    """One spawned child process running jobs one at a time; restarted after a stop or a crash."""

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

    def send(self, task_id: str, func: Job, args: dict) -> None:
        self.ensure_started()
        self._inbox.put((task_id, func, args))

    def receive(self, timeout: float) -> tuple | None:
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

    def call(self, func: Job, args: dict, timeout: float) -> object:
        """Run one job and wait for its payload (JobError if it raised; TimeoutError, the child restarted)."""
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
                        raise JobError(f"the worker process died (exit code {code})", False)
                    continue
                if msg[1] != call_id or msg[0] == "progress":
                    continue
                if msg[0] == "done":
                    return msg[2]
                raise JobError(msg[2], msg[3])
            self.stop()
            raise TimeoutError(f"no answer within {timeout:g} s")


# ------------------------------------------------------------------------------------------ server side


class TaskRunner:
    """The task registry and its dispatcher thread: one job at a time in the worker, a bounded queue behind."""

    def __init__(self, directory: Path, worker: WorkerProcess, max_queued: int = 8) -> None:
        self._dir = directory
        self._dir.mkdir(parents=True, exist_ok=True)
        self._worker = worker
        self._max_queued = max_queued
        self._lock = threading.Condition()
        self._tasks: dict[str, TaskRecord] = {}
        self._queue: deque[tuple[str, Job, dict, Finish | None]] = deque()
        self._stopping = False
        self._load()
        self._thread = threading.Thread(target=self._dispatch, name="umm-lab-tasks", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------------------------------- reads
    def records(self) -> list[TaskRecord]:
        """Every task, in creation order (copies)."""
        with self._lock:
            return [TaskRecord(**t.as_dict()) for t in sorted(self._tasks.values(), key=lambda t: t.created_at)]

    def get(self, task_id: str) -> TaskRecord:
        """A copy of the task; KeyError if there is none with that id."""
        with self._lock:
            return TaskRecord(**self._tasks[task_id].as_dict())

    def result_bytes(self, task_id: str) -> bytes | None:
        """The stored result JSON of a finished task, or None."""
        path = self._dir / f"{task_id}.result.json"
        try:
            return path.read_bytes()
        except OSError:
            return None

    def active_for(self, dataset_id: str) -> list[str]:
        """Ids of queued or running tasks on a dataset."""
        with self._lock:
            return [t.id for t in self._tasks.values() if t.dataset_id == dataset_id and t.status in ACTIVE]

    # ------------------------------------------------------------------------------------- writes
    def submit(
        self, kind: str, dataset_id: str, params: dict, func: Job, args: dict, finish: Finish | None = None
    ) -> TaskRecord:
        """Queue a job; QueueFull when `max_queued` tasks are already waiting."""
        with self._lock:
            if self._stopping:
                raise QueueFull("the lab is shutting down")
            if len(self._queue) >= self._max_queued:
                raise QueueFull(
                    f"{len(self._queue)} lab tasks are already waiting (at most {self._max_queued}); "
                    "wait for one to finish or cancel one (DELETE /tasks/{id})"
                )
            task = TaskRecord(f"t{uuid.uuid4().hex[:12]}", kind, dataset_id, params)
            self._tasks[task.id] = task
            self._persist(task)
            self._queue.append((task.id, func, args, finish))
            self._lock.notify_all()
            return TaskRecord(**task.as_dict())

    def cancel(self, task_id: str) -> TaskRecord:
        """Cancel a queued or running task (the worker is stopped); TaskStateError if it has finished."""
        with self._lock:
            task = self._tasks[task_id]
            if task.status not in ACTIVE:
                raise TaskStateError(f"task {task_id} is {task.status}; only queued or running tasks can be cancelled")
            self._queue = deque(q for q in self._queue if q[0] != task_id)
            self._finish(task, "cancelled", message="cancelled by the client")
            self._lock.notify_all()
            return TaskRecord(**task.as_dict())

    def close(self) -> None:
        """Stop the dispatcher and the worker promptly; unfinished tasks are marked interrupted."""
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        self._thread.join(5.0)
        self._worker.stop(polite=True)
        with self._lock:
            for task in self._tasks.values():
                if task.status in ACTIVE:
                    self._finish(task, "failed", error=INTERRUPTED)

    # ------------------------------------------------------------------------------------ private
    def _load(self) -> None:
        for tmp in self._dir.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        records = []
        for path in self._dir.glob("t*.json"):
            if path.name.endswith(".result.json"):
                continue
            try:
                records.append(TaskRecord(**json.loads(path.read_text())))
            except (OSError, ValueError, TypeError):
                continue  # a foreign or damaged file: not ours to list
        records.sort(key=lambda t: t.created_at)
        finished = [t for t in records if t.status not in ACTIVE]
        for old in finished[: max(0, len(finished) - MAX_KEPT)]:
            for suffix in (".json", ".result.json"):
                (self._dir / f"{old.id}{suffix}").unlink(missing_ok=True)
            records.remove(old)
        for task in records:
            self._tasks[task.id] = task
            if task.status in ACTIVE:
                self._finish(task, "failed", error=INTERRUPTED)

    def _persist(self, task: TaskRecord) -> None:
        atomic_write(self._dir / f"{task.id}.json", json.dumps(task.as_dict(), allow_nan=False).encode())

    def _finish(self, task: TaskRecord, status: str, error: str | None = None, message: str | None = None) -> None:
        task.status, task.finished_at = status, now_iso()
        if error is not None:
            task.error = error
        if message is not None:
            task.message = message
        if status == "done":
            task.progress = 1.0
        self._persist(task)

    def _next(self) -> tuple[str, Job, dict, Finish | None] | None:
        with self._lock:
            while not self._queue and not self._stopping:
                self._lock.wait()
            if self._stopping:
                return None
            item = self._queue.popleft()
            task = self._tasks[item[0]]
            task.status, task.started_at, task.progress, task.message = "running", now_iso(), 0.0, "starting"
            self._persist(task)
            return item

    def _dispatch(self) -> None:
        while (item := self._next()) is not None:
            try:
                self._run(*item)
            except Exception as exc:  # never let the dispatcher die: the task fails, the next one runs
                with self._lock:
                    task = self._tasks[item[0]]
                    if task.status == "running":
                        self._finish(task, "failed", error=f"internal error: {type(exc).__name__}: {exc}")

    def _run(self, task_id: str, func: Job, args: dict, finish: Finish | None) -> None:
        self._worker.send(task_id, func, args)
        last_write = time.monotonic()
        while True:
            msg = self._worker.receive(0.1)
            with self._lock:
                task = self._tasks[task_id]
                stop = task.status != "running" or self._stopping  # cancelled, or shutting down
                died = msg is None and not stop and not self._worker.alive
                if died:
                    self._finish(
                        task, "failed", error=f"the lab worker process died (exit code {self._worker.exitcode})"
                    )
                if msg is not None and not stop and msg[1] == task_id:
                    if msg[0] == "progress":
                        if msg[2] is not None:
                            task.progress = max(0.0, min(1.0, float(msg[2])))
                        task.message = str(msg[3])
                        if time.monotonic() - last_write >= PERSIST_EVERY_S:
                            self._persist(task)
                            last_write = time.monotonic()
                    elif msg[0] == "failed":
                        self._finish(task, "failed", error=msg[2])
                        return
                    else:
                        break  # done
            if stop or died:
                self._worker.stop()  # outside the lock: it may take a second
                return
        # The payload becomes the result file outside the lock (finish may write the ledger).
        try:
            data = finish(msg[2]) if finish is not None else msg[2]
        except ValueError as exc:
            with self._lock:
                if task.status == "running":
                    self._finish(task, "failed", error=str(exc))
            return
        with self._lock:
            if task.status == "running":
                atomic_write(self._dir / f"{task_id}.result.json", data)
                task.has_result = True
                self._finish(task, "done", message="done")
