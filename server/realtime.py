"""What real time means for the service: thread priorities (SCHED_FIFO) and the loop's deadline statistics.

The engine loop runs at REALTIME_PRIORITY; every other thread that may hold the GIL (HTTP, recorder, console)
calls `service_priority` to run just below it, so none of them is preempted while holding the GIL and stalls
the loop (`service_priority` says why). `LoopStats` measures what the loop achieved: step time, wake-up
lateness and deadline misses.
"""

from __future__ import annotations

import os

import numpy as np

#: SCHED_FIFO priority of the loop thread when the OS allows it (1-99; kernel threads sit around 50).
REALTIME_PRIORITY = 20
#: SCHED_FIFO priority of every other thread of the service (HTTP, recorder, console), below the loop's.
SERVICE_PRIORITY = 10


def service_priority(priority: int = SERVICE_PRIORITY) -> str:
    """Put the calling thread, and every thread it starts later, in SCHED_FIFO `priority` (by default below the
    loop, which asks for REALTIME_PRIORITY the same way); what the OS granted, as text.

    Why: the loop needs the GIL each tick. A normal-priority thread holding the GIL and preempted by some
    other busy process stalls the real-time loop behind it (priority inversion: 80 ms gaps under load).
    Threads that may hold the GIL therefore all run real-time; spawned worker processes drop back to normal
    (`server.worker`). Without privilege nothing changes.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (AttributeError, OSError) as exc:
        return f"normal ({type(exc).__name__}: real-time scheduling not permitted)"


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

        return {
            "period_s": self.period,
            "ticks": self.ticks,
            "deadline_misses": self.misses,
            "skipped_ticks": self.skipped,
            "miss_ratio": self.misses / self.ticks if self.ticks else 0.0,
            "step_us": {"p50": pct(step, 50), "p99": pct(step, 99), "max": float(self.max_step * 1e6)},
            "wake_late_us": {"p50": pct(late, 50), "p99": pct(late, 99), "max": pct(late, 100)},
            "window_ticks": n,
        }
