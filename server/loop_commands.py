"""The commands the engine loop takes from other threads, and the view of the running job it publishes.

Commands go into `EngineLoop.submit` (a queue the loop drains at the start of each tick); `done` is set once the
loop has acted, `error` then says why not.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from umm_engine.control.constrained import ConstrainedMPC
from umm_engine.control.schedule import GainSchedule
from umm_engine.control.shaping import ShaperSchedule


# Commands into the loop. `lease_id` is the control lease the request came with: the loop checks it again when
# it applies the change (`EngineLoop.authorize`), so a change accepted before someone else took the lease is
# refused, not applied under their lease. `done` is set once the loop has acted; `error` then says why not.
@dataclass(frozen=True)
class SetSchedule:
    schedule: GainSchedule
    info: dict  #: what /controller reports once applied
    lease_id: str | None = None
    shaper: ShaperSchedule | None = None  #: input shaping of the moves from the next one on (None: none)
    qp: ConstrainedMPC | None = None  #: the schedule's online QP solver, built outside the loop (mpc-c)
    done: threading.Event = field(default_factory=threading.Event)
    error: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class CancelJob:
    job_id: str
    reason: str = "cancelled by the operator"


@dataclass(frozen=True)
class Stop:
    """A safe stop: never refused (a stop is always allowed once the request passed its checks)."""

    done: threading.Event = field(default_factory=threading.Event)
    error: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Disturbance:
    pendulum: int  #: 1 or 2
    torque: float  #: N m
    duration_s: float
    lease_id: str | None = None
    done: threading.Event = field(default_factory=threading.Event)
    error: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class AckAlarm:
    """The operator acknowledges the alarm: refused while its cause is still present."""

    lease_id: str | None = None
    done: threading.Event = field(default_factory=threading.Event)
    error: list[str] = field(default_factory=list)
    acknowledged: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class JobView:
    """What /status shows of the running job, published by the loop (immutable: readers never see it half-made)."""

    job_id: str
    move_index: int
    moves: int
    phase: str
