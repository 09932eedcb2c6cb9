"""The live controller: pick-and-place moves, gain-scheduled control, bumpless retuning and safe stop.

`Supervisor.step(t, measurement) -> u` is what the real-time loop calls every Ts. It follows the current
move's minimum-jerk slider reference (`trajectory.py`), evaluates the `GainSchedule` interpolated at the
reference (eqs 24/27 as an `AffineLaw`, with integral action eq 14 and conditional-integration anti-windup),
adds the slider's force feed-forward m_s ddp_s_ref + c dp_s_ref, and judges each move: arrived (within tolerance and at
rest), dwelt, done; or failed after a timeout. A new schedule (retune, another controller) is switched in
bumplessly: the integral action carries over and the remaining jump in u fades out with time constant
`bumpless_tau_s`. The job, its moves and reports are in `jobs.py`. Pure computation: the caller owns threads, clocks
and I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.control.constrained import ConstrainedMPC
from umm_engine.control.law_kernels import affine_law, integrate
from umm_engine.control.schedule import GainSchedule
from umm_engine.control.trajectory import Quintic, Shaped, plan_move, plan_stop
from umm_engine.live.jobs import Event, JobState, Move, MoveReport
from umm_engine.model.dynamics import Model


@dataclass(frozen=True)
class SupervisorSettings:
    """How moves are run and judged."""

    max_accel: float = 1.0  #: reference acceleration limit, m/s^2
    settle_tol: float = 5e-4  #: arrival: |p_s - target| below this, m, ...
    settle_hold_s: float = 0.3  #: ... continuously for this long, s (at rest: a moving slider leaves the band)
    settle_timeout_s: float = 30.0  #: a move not arrived this long after its trajectory ends has failed, s
    bumpless_tau_s: float = 1.0  #: fade-out time constant of the input offset left by a schedule switch, s
    feedforward: bool = True  #: add m_s ddp_s_ref + c dp_s_ref to the slider force
    qp_budget_s: float = 0.004  #: mpc-c: a QP solve slower than this is not applied (the unconstrained law is), s

    def __post_init__(self) -> None:
        b = self.qp_budget_s
        if isinstance(b, bool) or not isinstance(b, (int, float)) or math.isnan(b) or b < 0:
            raise ValueError(f"qp_budget_s = {b!r} s: must be a number >= 0 (inf: never late)")


class Supervisor:
    """Runs jobs of moves through a gain-scheduled controller; `step(t, x) -> u` once per Ts."""

    def __init__(
        self,
        schedule: GainSchedule,
        model: Model,
        p0: float,
        settings: SupervisorSettings | None = None,
        anti_windup: bool = True,
        shaper: object | None = None,
    ) -> None:
        self.model = model
        #: input shaping of each move's reference: a shaper (`times`, `amplitudes`) or an object whose
        #: `at(p_s_target)` gives the one for a move to p_s_target (`control.shaping`); None: the plain quintic
        self.shaper = shaper
        self.settings = settings or SupervisorSettings()
        self.anti_windup = anti_windup
        self.schedule = schedule
        self.Ts = schedule.Ts
        self.travel = model.params.travel
        if not (math.isfinite(p0) and abs(p0) <= self.travel):
            raise ValueError(f"p0 = {p0!r} m: must be within +-{self.travel} m (slider travel)")
        self._pending: GainSchedule | None = None
        self._pending_qp: ConstrainedMPC | None = None
        self.p_s_ref, self.dp_s_ref, self.ddp_s_ref = float(p0), 0.0, 0.0
        self._traj: Quintic | Shaped | None = None
        self.z = np.zeros(3)
        self.b = np.zeros(3)  #: bumpless offset, fading
        self.raw = np.zeros(3)
        self.u = np.zeros(3)
        self.x_r = np.zeros(12)
        self.r = np.zeros(3)
        self._kz = np.zeros((3, 3))
        self._fade = math.exp(-self.Ts / self.settings.bumpless_tau_s)
        self._m_s = model.params.m_s
        self._c = model.params.slider_drag
        self.job: JobState | None = None
        self.last_job: JobState | None = None  #: the most recent job that ended (its reports stay readable)
        self.events: list[Event] = []
        self._qp = self._qp_for(schedule)  #: mpc-c's online QP (None for a schedule without one)
        self._t = 0.0
        self._aw = np.zeros(3)  #: the saturation indicator the anti-windup sees when the QP's input applies

    # ------------------------------------------------------------------------------------------ commands
    def set_schedule(self, schedule: GainSchedule, qp: ConstrainedMPC | None = None) -> None:
        """Switch to another schedule at the next step, bumplessly. `qp`: its online QP solver built beforehand
        (`solver_for`; the live loop passes one so no tick pays the construction), else built at the switch."""
        if abs(schedule.Ts - self.Ts) > 1e-12:
            raise ValueError(f"schedule Ts = {schedule.Ts} s: the loop runs at Ts = {self.Ts} s")
        if qp is not None and qp.qp is not getattr(schedule, "qp", None):
            raise ValueError("qp: pass the solver of this schedule's own QP (solver_for(schedule)), or None")
        self._pending = schedule
        self._pending_qp = qp

    def start_job(self, job_id: str, moves: tuple[Move, ...], t: float) -> None:
        """Start a job now (the caller queues jobs; one runs at a time)."""
        if self.job is not None:
            raise RuntimeError(f"job {self.job.job_id!r} is still running")
        if not moves:
            raise ValueError("moves: need at least one move")
        for i, m in enumerate(moves):
            m.check(self.travel, f"moves[{i}]")
        reports = [MoveReport(i, m.p_s_target, m.dwell_s, m.max_speed) for i, m in enumerate(moves)]
        self.job = JobState(job_id, tuple(moves), reports)
        if self._traj is None:  # else the first move starts once the reference has come to rest (step())
            self._begin_move(t)

    def cancel(self, t: float, reason: str = "cancelled") -> None:
        """End the running job (if any) and come to rest smoothly where the reference is."""
        job = self.job
        if job is not None:
            rep = job.reports[job.index]
            rep.status, rep.reason = "cancelled", reason
            for r in job.reports[job.index + 1 :]:
                r.status, r.reason = "cancelled", reason
            self.events.append(Event("job_cancelled", job.job_id, t, job.index, reason))
            self.job, self.last_job = None, job
        self._traj = plan_stop(
            t, self.p_s_ref, self.dp_s_ref, self.ddp_s_ref, self.settings.max_accel, -self.travel, self.travel
        )

    def hold(self, t: float) -> None:
        """Safe stop: cancel the job, bring the reference to rest within the acceleration limit and hold it
        there (the pendulums regulate to their equilibrium at that slider position)."""
        self.cancel(t, "stopped")

    def reanchor(self, p_s: float) -> None:
        """Restart from rest at slider position p_s (m; clamped to the travel), integrators and offset cleared:
        after the rig stood in its safe state without us (a lost and returned bridge), hold where it is."""
        if self.job is not None:
            raise RuntimeError(f"job {self.job.job_id!r} is running: cancel it first")
        self.p_s_ref = float(min(max(p_s, -self.travel), self.travel))
        self.dp_s_ref = self.ddp_s_ref = 0.0
        self._traj = None
        self.z[:] = 0.0
        self.b[:] = 0.0
        if self._qp is not None:
            self._qp.reset()

    def pop_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    @property
    def busy(self) -> bool:
        return self.job is not None

    @property
    def rest_position(self) -> float:
        """Where the slider reference comes to rest: the current trajectory's end, or the reference itself, m."""
        return self.p_s_ref if self._traj is None else self._traj.p1

    @property
    def moving(self) -> bool:
        """The slider reference is still following a trajectory."""
        return self._traj is not None

    def preview(self, t: float, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p_s_ref, dp_s_ref, ddp_s_ref) the supervisor will follow at t + offsets (s): the running move's
        reference (shaped), at rest where it ends; the current reference held when no move runs."""
        n = len(offsets)
        p, v, a = np.full(n, self.p_s_ref), np.zeros(n), np.zeros(n)
        traj = self._traj
        if traj is not None:
            for i, dt in enumerate(offsets):
                p[i], v[i], a[i] = traj.sample(t + float(dt))
            np.clip(p, -self.travel, self.travel, out=p)
        return p, v, a

    # ------------------------------------------------------------------------------------------ the loop
    def step(self, t: float, meas: np.ndarray) -> np.ndarray:
        """The input [tau_p1, tau_p2, f_s] for measured state `meas` (12,) at loop time t (s), held over Ts.

        Returns an internal array, overwritten on the next call. `raw`, `x_r`, `r` hold this step's
        unsaturated output, operating point and output reference.
        """
        if self._traj is not None:
            p, self.dp_s_ref, self.ddp_s_ref = self._traj.sample(t)
            self.p_s_ref = min(max(p, -self.travel), self.travel)  # a safety net: plans stay inside already
            if t >= self._traj.t_end:
                self._traj = None
        job = self.job
        if job is not None and job.traj is None and self._traj is None:
            self._begin_move(t)  # a job queued while the reference was still stopping
        ff = self._m_s * self.ddp_s_ref + self._c * self.dp_s_ref if self.settings.feedforward else 0.0
        self._t = t
        if self._pending is not None:
            self._switch(meas, ff)
        s = self.schedule
        affine_law(
            meas,
            self.p_s_ref,
            self.dp_s_ref,
            ff,
            self.b,
            self.z,
            s.p,
            s.x_r,
            s.u_r,
            s.r,
            s.Kx,
            s.Kz,
            s.Ke,
            s.u_min,
            s.u_max,
            self.raw,
            self.u,
            self.x_r,
            self.r,
            self._kz,
        )
        sat = self.raw
        if self._qp is not None and self._qp_apply(meas, ff):
            sat = self._aw
        integrate(self.z, meas, self.r, sat, self.u, self._kz, self.anti_windup)
        self.b *= self._fade
        if self.job is not None and self.job.traj is not None:
            self._judge(t, meas)
        return self.u

    def _switch(self, meas: np.ndarray, ff: float) -> None:
        """Carry the integral action over to the pending schedule and offset the rest of the jump in u."""
        old, new = self.schedule, self._pending
        self._pending = None
        u_old, raw, xr, r, kz_old = np.zeros(3), np.zeros(3), np.zeros(12), np.zeros(3), np.zeros((3, 3))
        affine_law(
            meas,
            self.p_s_ref,
            self.dp_s_ref,
            ff,
            self.b,
            self.z,
            old.p,
            old.x_r,
            old.u_r,
            old.r,
            old.Kx,
            old.Kz,
            old.Ke,
            old.u_min,
            old.u_max,
            raw,
            u_old,
            xr,
            r,
            kz_old,
        )
        if self._qp is not None:
            u_old = self._qp_u(self._qp, meas, kz_old @ self.z + self.b, ff, u_old)
        integral = kz_old @ self.z
        u_new, kz_new = np.zeros(3), np.zeros((3, 3))
        zero = np.zeros(3)
        affine_law(
            meas,
            self.p_s_ref,
            self.dp_s_ref,
            ff,
            zero,
            zero,
            new.p,
            new.x_r,
            new.u_r,
            new.r,
            new.Kx,
            new.Kz,
            new.Ke,
            new.u_min,
            new.u_max,
            raw,
            u_new,
            xr,
            r,
            kz_new,
        )
        z_new = np.linalg.lstsq(kz_new, integral, rcond=1e-9)[0] if np.any(kz_new) else np.zeros(3)
        affine_law(
            meas,
            self.p_s_ref,
            self.dp_s_ref,
            ff,
            zero,
            z_new,
            new.p,
            new.x_r,
            new.u_r,
            new.r,
            new.Kx,
            new.Kz,
            new.Ke,
            new.u_min,
            new.u_max,
            raw,
            u_new,
            xr,
            r,
            kz_new,
        )
        new_qp = self._pending_qp if self._pending_qp is not None else self._qp_for(new)
        self._pending_qp = None
        if new_qp is not None:
            raw = self._qp_u(new_qp, meas, kz_new @ z_new, ff, raw)
        self.z[:] = z_new
        self.b[:] = u_old - raw
        self.schedule = new
        self._qp = new_qp

    # ------------------------------------------------------------------------------------------ mpc-c's QP
    def _qp_for(self, schedule: GainSchedule) -> ConstrainedMPC | None:
        return solver_for(schedule, self.settings)

    @property
    def qp(self) -> ConstrainedMPC | None:
        """The running schedule's online QP solver (mpc-c), or None."""
        return self._qp

    @property
    def qp_stats(self) -> dict[str, float | int] | None:
        """The online QP's counters (solves, fallbacks, infeasible, late) and solve times, or None without one."""
        return None if self._qp is None else self._qp.stats

    def _qp_u(
        self, qp: ConstrainedMPC, meas: np.ndarray, z_term: np.ndarray, ff: float, fallback: np.ndarray
    ) -> np.ndarray:
        """The QP's input now, or `fallback` when the solve fails (a switch's bumpless offset uses it)."""
        res = qp.solve(meas, z_term, *self.preview(self._t, qp.preview_offsets), ff)
        return res.u if res.ok else fallback

    def _qp_apply(self, meas: np.ndarray, ff: float) -> bool:
        """Apply the QP's input (`ConstrainedMPC.apply`: a failed or late solve keeps the law's u, counted)."""
        qp = self._qp
        preview = self.preview(self._t, qp.preview_offsets)
        return qp.apply(meas, self._kz @ self.z + self.b, preview, ff, self.settings.qp_budget_s, self.u, self._aw)

    # ------------------------------------------------------------------------------------------ moves
    def _begin_move(self, t: float) -> None:
        job = self.job
        m = job.moves[job.index]
        self._traj = plan_move(
            t, self.p_s_ref, m.p_s_target, m.max_speed, self.settings.max_accel, self.dp_s_ref, self.ddp_s_ref
        )
        if self.shaper is not None:
            sh = self.shaper.at(m.p_s_target) if hasattr(self.shaper, "at") else self.shaper
            self._traj = Shaped(self._traj, tuple(sh.times), tuple(sh.amplitudes))
        job.traj = self._traj
        job.settle_count = 0
        job.sign = 1.0 if m.p_s_target >= self.p_s_ref else -1.0
        rep = job.reports[job.index]
        rep.status, rep.t_start, rep.trajectory_s = "moving", t, self._traj.T
        self.events.append(Event("move_started", job.job_id, t, job.index))

    def _judge(self, t: float, x: np.ndarray) -> None:
        job = self.job
        m = job.moves[job.index]
        rep = job.reports[job.index]
        cfg = self.settings
        err = x[10] - m.p_s_target
        rep.overshoot_mm = max(rep.overshoot_mm, job.sign * err * 1e3)
        rep.max_tracking_error_mm = max(rep.max_tracking_error_mm, abs(x[10] - self.p_s_ref) * 1e3)
        dz = abs(x[0] - self.x_r[0]) * 1e3
        rep.max_p_mz_mm = max(rep.max_p_mz_mm, dz)
        rep.max_alpha_m_deg = max(rep.max_alpha_m_deg, math.degrees(abs(x[2] - self.x_r[2])))
        rep.max_beta_m_deg = max(rep.max_beta_m_deg, math.degrees(abs(x[4] - self.x_r[4])))
        rep.max_abs_tau_p1 = max(rep.max_abs_tau_p1, abs(self.u[0]))
        rep.max_abs_tau_p2 = max(rep.max_abs_tau_p2, abs(self.u[1]))
        rep.max_abs_f_s = max(rep.max_abs_f_s, abs(self.u[2]))
        traj_end = job.traj.t_end
        if rep.status == "moving" and t >= traj_end:
            rep.status = "settling"
        if rep.status == "settling":
            if abs(err) <= cfg.settle_tol:
                job.settle_count += 1
            else:
                job.settle_count = 0
            if job.settle_count * self.Ts >= cfg.settle_hold_s - 1e-9:
                rep.status, rep.arrival_time_s = "dwell", t - rep.t_start
                job.dwell_end = t + m.dwell_s
                self.events.append(Event("move_arrived", job.job_id, t, job.index))
            elif t > traj_end + cfg.settle_timeout_s:
                rep.status = "failed"
                rep.reason = (
                    f"not settled within {cfg.settle_tol * 1e3:.1f} mm of {m.p_s_target} m "
                    f"{cfg.settle_timeout_s:.0f} s after the reference arrived (p_s = {x[10]:.4f} m)"
                )
                rep.final_error_mm = abs(err) * 1e3
                for r in job.reports[job.index + 1 :]:
                    r.status, r.reason = "cancelled", "an earlier move failed"
                self.events.append(Event("job_failed", job.job_id, t, job.index, rep.reason))
                self.job, self.last_job = None, job
                return
        if rep.status == "dwell":
            rep.residual_p_mz_mm = max(rep.residual_p_mz_mm, dz)
            if t >= job.dwell_end - 1e-9:
                rep.status, rep.duration_s, rep.final_error_mm = "done", t - rep.t_start, abs(err) * 1e3
                self.events.append(Event("move_done", job.job_id, t, job.index))
                job.index += 1
                if job.index == len(job.moves):
                    self.events.append(Event("job_done", job.job_id, t))
                    self.job, self.last_job = None, job
                else:
                    self._begin_move(t)


def solver_for(schedule: GainSchedule, settings: SupervisorSettings | None = None) -> ConstrainedMPC | None:
    """The online QP solver of a schedule with one (mpc-c), built and warmed up (~ms; the first in a process
    loads DAQP and the compiled assembly), or None."""
    qp = getattr(schedule, "qp", None)
    feedforward = (settings or SupervisorSettings()).feedforward
    return None if qp is None else ConstrainedMPC(qp, feedforward=feedforward)


def reports_of(sup: Supervisor) -> list[dict[str, object]] | None:
    """The running job's per-move reports (copies), or None when idle."""
    return None if sup.job is None else [r.as_dict() for r in sup.job.reports]
