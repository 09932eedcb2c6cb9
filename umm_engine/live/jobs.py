"""A pick-and-place job: its moves (`Move`, the bounds every caller checks against), the per-move reports the
supervisor fills in (`MoveReport`), the events it emits (`Event`) and the running job's state (`JobState`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from umm_engine.control.trajectory import Quintic, Shaped
from umm_engine.errors import FieldError

#: Slowest reference speed a move may ask for, m/s: the whole travel in under 10 minutes. Slower is a typo (a
#: 1e-100 m/s move overflowed the planner and killed the engine loop, issue 11).
MIN_SPEED = 1e-3
#: The rig's top slider speed, m/s (Sec. 4.2).
MAX_SPEED = 0.3
MAX_DWELL_S = 3600.0


@dataclass(frozen=True)
class Move:
    """One pick-and-place move: go to p_s_target, settle, wait dwell_s."""

    p_s_target: float  #: slider target, m
    dwell_s: float = 0.0  #: wait after arrival, s
    max_speed: float = MAX_SPEED  #: reference speed limit, m/s

    def check(self, travel: float, where: str = "move") -> None:
        """FieldError (a ValueError) naming the field, the value and what is allowed."""
        if not (math.isfinite(self.p_s_target) and abs(self.p_s_target) <= travel):
            raise FieldError(
                f"{where}.p_s_target",
                f"{where}.p_s_target = {self.p_s_target!r} m: must be within +-{travel} m (slider travel)",
            )
        if not (math.isfinite(self.dwell_s) and 0.0 <= self.dwell_s <= MAX_DWELL_S):
            raise FieldError(
                f"{where}.dwell_s", f"{where}.dwell_s = {self.dwell_s!r} s: must be in [0, {MAX_DWELL_S:g}]"
            )
        if not (math.isfinite(self.max_speed) and MIN_SPEED <= self.max_speed <= MAX_SPEED):
            raise FieldError(
                f"{where}.max_speed",
                f"{where}.max_speed = {self.max_speed!r} m/s: must be in [{MIN_SPEED:g}, {MAX_SPEED:g}]",
            )


@dataclass
class MoveReport:
    """Per-move metrics, filled in as the move runs (lengths mm, angles deg, times s from the move's start)."""

    index: int
    p_s_target: float
    dwell_s: float
    max_speed: float
    status: str = "pending"  #: pending, moving, settling, dwell, done, failed, cancelled
    t_start: float | None = None  #: loop time at start, s
    trajectory_s: float | None = None  #: planned reference duration, s
    arrival_time_s: float | None = None  #: from start until arrived (within tolerance for settle_hold_s)
    duration_s: float | None = None  #: from start until done (dwell included)
    final_error_mm: float | None = None  #: |p_s - target| when done
    overshoot_mm: float = 0.0  #: largest excursion past the target in the direction of travel
    max_tracking_error_mm: float = 0.0  #: largest |p_s - p_s_ref|
    max_p_mz_mm: float = 0.0  #: largest |p_mz - p_mz_r| (out-of-plane vibration about the operating point)
    max_alpha_m_deg: float = 0.0
    max_beta_m_deg: float = 0.0
    residual_p_mz_mm: float = 0.0  #: largest |p_mz - p_mz_r| after arrival (during the dwell)
    max_abs_tau_p1: float = 0.0  #: N m
    max_abs_tau_p2: float = 0.0  #: N m
    max_abs_f_s: float = 0.0  #: N
    reason: str | None = None  #: why it failed or was cancelled

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Event:
    """Something the caller should record: kind is move_started, move_arrived, move_done, job_done,
    job_failed or job_cancelled."""

    kind: str
    job_id: str
    t: float
    move_index: int | None = None
    reason: str | None = None


@dataclass
class JobState:
    """A running job: its moves, their reports, and where it is (the supervisor's own state)."""

    job_id: str
    moves: tuple[Move, ...]
    reports: list[MoveReport]
    index: int = 0
    traj: Quintic | Shaped | None = None
    settle_count: int = 0
    dwell_end: float = 0.0
    sign: float = 1.0
