"""The model lab's background tasks: a persistent task registry and the dispatcher that runs them in a worker.

Tasks run one at a time in a `server.worker.WorkerProcess` (why a process: that module says), behind a bounded
queue. A task function is `func(args, progress) -> payload`; `progress(fraction | None, message)` reaches the
task record at once.

Records: one JSON file per task, `<dir>/<id>.json`, written atomically (tmp + fsync + os.replace) on every
change of status and at most once a second while progress moves; the result beside it as `<id>.result.json`.
After a restart, finished tasks are listed again; tasks that were queued or running are marked failed with
"interrupted by a server restart".
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

from server.files import atomic_write, now_iso
from server.worker import TaskFunc, WorkerDone, WorkerFailed, WorkerProcess, WorkerProgress

STATUSES = ("queued", "running", "done", "failed", "cancelled")
ACTIVE = ("queued", "running")
INTERRUPTED = "interrupted by a server restart"
#: Finished task records kept on disk (oldest pruned at start).
MAX_KEPT = 500
#: Seconds between progress writes of a running task (a kill -9 loses at most this much progress).
PERSIST_EVERY_S = 1.0

#: Turns a task's payload into the result JSON (bytes), in the server process (e.g. records a ledger version).
Finish = Callable[[object], bytes]


class _Queued(NamedTuple):
    """A submitted task waiting for the worker."""

    task_id: str
    func: TaskFunc
    args: dict
    finish: Finish | None


class QueueFull(Exception):
    """More tasks are waiting than the queue takes."""


class TaskStateError(Exception):
    """The task cannot do what was asked in its current status (e.g. cancel a finished task)."""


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


class TaskRunner:
    """The task registry and its dispatcher thread: one job at a time in the worker, a bounded queue behind."""

    def __init__(self, directory: Path, worker: WorkerProcess, max_queued: int = 8) -> None:
        self._dir = directory
        self._dir.mkdir(parents=True, exist_ok=True)
        self._worker = worker
        self._max_queued = max_queued
        self._lock = threading.Condition()
        self._tasks: dict[str, TaskRecord] = {}
        self._queue: deque[_Queued] = deque()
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
        self, kind: str, dataset_id: str, params: dict, func: TaskFunc, args: dict, finish: Finish | None = None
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
            self._queue.append(_Queued(task.id, func, args, finish))
            self._lock.notify_all()
            return TaskRecord(**task.as_dict())

    def cancel(self, task_id: str) -> TaskRecord:
        """Cancel a queued or running task (the worker is stopped); TaskStateError if it has finished."""
        with self._lock:
            task = self._tasks[task_id]
            if task.status not in ACTIVE:
                raise TaskStateError(f"task {task_id} is {task.status}; only queued or running tasks can be cancelled")
            self._queue = deque(q for q in self._queue if q.task_id != task_id)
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

    def _next(self) -> _Queued | None:
        with self._lock:
            while not self._queue and not self._stopping:
                self._lock.wait()
            if self._stopping:
                return None
            item = self._queue.popleft()
            task = self._tasks[item.task_id]
            task.status, task.started_at, task.progress, task.message = "running", now_iso(), 0.0, "starting"
            self._persist(task)
            return item

    def _dispatch(self) -> None:
        while (item := self._next()) is not None:
            try:
                self._run(*item)
            except Exception as exc:  # never let the dispatcher die: the task fails, the next one runs
                with self._lock:
                    task = self._tasks[item.task_id]
                    if task.status == "running":
                        self._finish(task, "failed", error=f"internal error: {type(exc).__name__}: {exc}")

    def _run(self, task_id: str, func: TaskFunc, args: dict, finish: Finish | None) -> None:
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
                if msg is not None and not stop and msg.task_id == task_id:
                    if isinstance(msg, WorkerProgress):
                        if msg.fraction is not None:
                            task.progress = max(0.0, min(1.0, float(msg.fraction)))
                        task.message = str(msg.message)
                        if time.monotonic() - last_write >= PERSIST_EVERY_S:
                            self._persist(task)
                            last_write = time.monotonic()
                    elif isinstance(msg, WorkerFailed):
                        self._finish(task, "failed", error=msg.message)
                        return
                    elif isinstance(msg, WorkerDone):
                        break
            if stop or died:
                self._worker.stop()  # outside the lock: it may take a second
                return
        # The payload becomes the result file outside the lock (finish may write the ledger).
        try:
            data = finish(msg.payload) if finish is not None else msg.payload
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
