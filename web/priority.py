"""Scheduling of the console's threads, so that they never make the engine loop wait (priority inversion).

The loop thread runs at SCHED_FIFO 20 (server.loop) but needs the GIL every 10 ms. If a console thread holds
the GIL and the OS preempts it for another process (a browser rendering on the same machine, say), the loop
waits until that thread runs again: tens of milliseconds. So the console's threads ask for SCHED_FIFO at a
lower priority, REALTIME_PRIORITY: above every normal process, below the loop. The update thread and viser's
event loop keep it; a GUI callback doing real work (a tuning check: 0.4 s of Python) takes it for the
duration (`boosted()`). Without the privilege (CAP_SYS_NICE) nothing changes.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

#: Below the engine loop's server.loop.REALTIME_PRIORITY = 20.
REALTIME_PRIORITY = 10


def boost() -> str:
    """SCHED_FIFO REALTIME_PRIORITY for the calling thread, if permitted; what the OS granted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
        return f"SCHED_FIFO priority {REALTIME_PRIORITY}"
    except (AttributeError, OSError) as exc:
        return f"normal ({type(exc).__name__}: real-time scheduling not permitted)"


@contextlib.contextmanager
def boosted() -> Iterator[None]:
    """The calling thread at REALTIME_PRIORITY for the block, then back to its own scheduling."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        yield
        return
    boost()
    try:
        yield
    finally:
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:
            pass
