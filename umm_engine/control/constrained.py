"""Controller mpc-c: the constrained MPC of eqs 21-22 solved online as a QP at every sample, with eq 24's integral
action, the move's reference previewed over the horizon and a warm start.

The paper saturated an unconstrained MPC because its PLC could not run a QP solver (Sec. 3.1). Here the QP of
`qp_condense` is solved with DAQP (a dual active-set solver for small dense QPs; chosen by benchmarks/bench_qp.py)
inside the 10 ms tick: input bounds on the TOTAL input (holding input + integral action + MPC), pendulum angles
within +-theta_max, |dp_s| <= v_max and |p_s| <= travel (soft, never infeasible by construction). A failed or late
solve falls back to the unconstrained law (`design_from("mpc-c")`: MPC-I of the same weights) and is counted.
`check_constrained` is the stability gate of a constrained schedule (spectral radii plus closed-loop moves).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import daqp
import numpy as np

from umm_engine.control.presets import MPCCPreset
from umm_engine.control.qp_condense import QPSchedule, assemble, condense
from umm_engine.model.equilibrium import Equilibrium
from umm_engine.model.linearize import LinearModel

#: Solver statuses of daqp's exit flags that give a usable optimum (1 optimal, 2 soft-optimal).
_OK_FLAGS = {1: "optimal", 2: "soft-optimal"}
_FLAG_NAMES = {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration-limit", -5: "nonconvex"}
#: Solve times kept for the percentiles (the latest ones: 100 s of ticks); counters and max are over the life.
STATS_WINDOW = 10_000
#: DAQP's iteration limit: far above what a warm-started solve needs (a handful), a bound on a cold worst case.
ITER_LIMIT = 2000
#: DAQP's primal feasibility tolerance: its default 1e-6 (1 um on p_s) let warm and cold solves of a degenerate
#: active set (the travel bound at many steps) differ by 3 mN in u(0); at 1e-9 they agree to round-off.
PRIMAL_TOL = 1e-9


@dataclass(frozen=True)
class QPResult:
    """One solve: the total input u (3,) to apply (None-safe: zeros when not ok), and how it went."""

    u: np.ndarray
    ok: bool
    status: str  #: optimal, soft-optimal, iteration-limit, non-finite (measurement or reference), ...
    solve_s: float  #: wall time of assembling and solving, s
    slack: float = 0.0  #: the state constraints' relaxation (fraction of each bound); 0 when all hold


@dataclass(frozen=True)
class QPProblem:
    """This tick's dense QP: min 0.5 y'Hy + f'y, bl[:n] <= y <= bu[:n], bl[n:] <= A y <= bu[n:] (n = len(f))."""

    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    bu: np.ndarray
    bl: np.ndarray
    base0: np.ndarray  #: u(0) = base0 + y[:3]
    box_ok: bool


def qp_schedule_from(
    preset: MPCCPreset,
    p: np.ndarray,
    equilibria: Sequence[Equilibrium],
    linear: Sequence[LinearModel],
    terminal: Sequence[np.ndarray],
    travel: float,
    m_s: float,
    slider_drag: float,
) -> QPSchedule:
    """The QPSchedule of an `MPCCPreset` on a solved grid (terminal: each point's P from its MPC design)."""
    if preset.reading.fbi_on != "z":
        raise ValueError(
            f"reading fbi_on = {preset.reading.fbi_on!r}: mpc-c needs 'z' (K_fbi on the integrator, eq 28), the "
            "integral action the QP shifts its input bounds by"
        )
    return condense(
        p,
        equilibria,
        linear,
        terminal,
        Q=np.diag(preset.Q),
        R=np.diag(preset.R),
        u_max=np.asarray(preset.u_max, dtype=float),
        Np=preset.Np,
        Nc=preset.Nc,
        dT=preset.dT,
        Ts=preset.Ts,
        theta_max=math.radians(preset.theta_max_deg),
        v_max=preset.v_max,
        travel=travel,
        m_s=m_s,
        slider_drag=slider_drag,
    )


class ConstrainedMPC:
    """Solves the mpc-c QP each sample, warm-started from the previous solve; `stats` counts its life."""

    def __init__(
        self, qp: QPSchedule, feedforward: bool = True, warm: bool = True, iter_limit: int = ITER_LIMIT
    ) -> None:
        if isinstance(iter_limit, bool) or not isinstance(iter_limit, int) or iter_limit < 1:
            raise ValueError(f"iter_limit = {iter_limit!r}: must be an integer >= 1")
        self.qp = qp
        self.feedforward = bool(feedforward)
        self.warm = bool(warm)
        self.iter_limit = iter_limit
        nv, nr = qp.nv, qp.n_rows
        self._H = np.zeros((nv, nv))
        self._f = np.zeros(nv)
        self._A = np.zeros((nr, nv))
        self._bu = np.zeros(nv + nr)
        self._bl = np.zeros(nv + nr)
        self._base0 = np.zeros(3)
        self._sense = np.zeros(nv + nr, dtype=np.int32)
        self._lam: np.ndarray | None = None
        self._times = np.zeros(STATS_WINDOW)  #: ring of the latest solve times, s
        self._max_s = 0.0
        self.solves = self.fallbacks = self.infeasible = self.late = 0
        #: called with a copy of every tick's QP (benchmarks replay them on other solvers); None: not recorded
        self.recorder: Callable[[QPProblem], None] | None = None
        self._warm_up()

    def _warm_up(self) -> None:
        """One uncounted solve at rest at the first grid point: the compiled assembly and the solver load here,
        not in the first tick (measured: the first solve of a process took 13-25 ms, so it was late)."""
        q = self.qp
        rest = np.full(q.Np + 1, float(q.p[0])), np.zeros(q.Np + 1), np.zeros(q.Np + 1)
        if self._assemble(q.x_r[0], np.zeros(3), *rest, 0.0):
            daqp.solve(self._H, self._f, self._A, self._bu, self._bl, self._sense, primal_tol=PRIMAL_TOL)

    @property
    def preview_offsets(self) -> np.ndarray:
        """k dT for k = 0..Np: where the reference is wanted, s after now."""
        return self.qp.preview_offsets

    def problem(
        self,
        meas: np.ndarray,
        z_term: np.ndarray,
        p_ref: np.ndarray,
        dp_ref: np.ndarray,
        ddp_ref: np.ndarray,
        ff: float,
    ) -> QPProblem:
        """This tick's QP (copies), for solving elsewhere (the benchmark) or inspecting."""
        return self._copy(self._assemble(meas, z_term, p_ref, dp_ref, ddp_ref, ff))

    def _copy(self, box: bool) -> QPProblem:
        return QPProblem(
            self._H.copy(), self._f.copy(), self._A.copy(), self._bu.copy(), self._bl.copy(), self._base0.copy(), box
        )

    def _assemble(self, meas, z_term, p_ref, dp_ref, ddp_ref, ff) -> bool:
        q = self.qp
        n = q.Np + 1
        for name, v in (("p_ref", p_ref), ("dp_ref", dp_ref), ("ddp_ref", ddp_ref)):
            if np.shape(v) != (n,):
                raise ValueError(f"{name}: shape {np.shape(v)}, need ({n},) (the reference at t + k dT, k = 0..Np)")
        return assemble(
            np.asarray(meas, dtype=float),
            np.asarray(z_term, dtype=float),
            np.asarray(p_ref, dtype=float),
            np.asarray(dp_ref, dtype=float),
            np.asarray(ddp_ref, dtype=float),
            float(ff),
            self.feedforward,
            q.p,
            q.x_r,
            q.u_r,
            q.A,
            q.B,
            q.H,
            q.G,
            q.SPhi,
            q.interpolate,
            q.u_min,
            q.u_max,
            q.bound,
            q.m_s,
            q.slider_drag,
            q.Np,
            q.Nc,
            self._H,
            self._f,
            self._A,
            self._bu,
            self._bl,
            self._base0,
        )

    def solve(
        self,
        meas: np.ndarray,
        z_term: np.ndarray,
        p_ref: np.ndarray,
        dp_ref: np.ndarray,
        ddp_ref: np.ndarray,
        ff: float,
    ) -> QPResult:
        """The input for measured state meas (12,); z_term (3,) the integral action's input; the reference at
        t + k dT (k = 0..Np) and the slider force feed-forward now. Not ok: apply the unconstrained law."""
        t0 = time.perf_counter()
        box = self._assemble(meas, z_term, p_ref, dp_ref, ddp_ref, ff)
        self.solves += 1
        if self.recorder is not None:
            self.recorder(self._copy(box))
        if not box:
            self._lam = None
            return self._fail("non-finite", t0)
        kw = {"dual_start": self._lam} if (self.warm and self._lam is not None) else {}
        self._sense[:] = 0
        y, _, flag, info = daqp.solve(
            self._H,
            self._f,
            self._A,
            self._bu,
            self._bl,
            self._sense,
            iter_limit=self.iter_limit,
            primal_tol=PRIMAL_TOL,
            **kw,
        )
        if flag not in _OK_FLAGS or not np.all(np.isfinite(y)):
            self._lam = None
            return self._fail(_FLAG_NAMES.get(flag, f"exitflag {flag}"), t0)
        self._lam = np.array(info["lam"], dtype=float)
        u = self._base0 + y[:3]
        dt = self._record(t0)
        return QPResult(u=u, ok=True, status=_OK_FLAGS[flag], solve_s=dt, slack=float(y[-1]))

    def apply(
        self,
        meas: np.ndarray,
        z_term: np.ndarray,
        preview: tuple[np.ndarray, np.ndarray, np.ndarray],
        ff: float,
        budget_s: float,
        u_out: np.ndarray,
        aw_out: np.ndarray,
    ) -> bool:
        """One tick: solve; if ok within budget_s write the input to u_out and, for the anti-windup, aw_out = u with
        +-1 added where an input sits at its bound (the integrators see it as saturated). Else count the fallback,
        leave both, return False: the caller applies the unconstrained law."""
        res = self.solve(meas, z_term, *preview, ff)
        if not res.ok or res.solve_s > budget_s:
            self.count_fallback(late=res.ok)
            return False
        lo, hi = self.qp.u_min, self.qp.u_max
        tol = 1e-6 * np.maximum(1.0, hi)
        np.clip(res.u, lo, hi, out=u_out)
        aw_out[:] = u_out + (u_out >= hi - tol) - (u_out <= lo + tol)
        return True

    def _fail(self, status: str, t0: float) -> QPResult:
        self.infeasible += 1
        dt = self._record(t0)
        return QPResult(u=np.zeros(3), ok=False, status=status, solve_s=dt)

    def _record(self, t0: float) -> float:
        dt = time.perf_counter() - t0
        self._times[(self.solves - 1) % STATS_WINDOW] = dt
        self._max_s = max(self._max_s, dt)
        return dt

    def count_fallback(self, late: bool) -> None:
        """The caller applied the unconstrained law this tick (late: the solve overran its budget)."""
        self.fallbacks += 1
        if late:
            self.late += 1

    def reset(self) -> None:
        """Forget the warm start (after a jump: a switch, a re-anchor)."""
        self._lam = None

    @property
    def stats(self) -> dict[str, float | int]:
        """Counters and max solve time over this solver's life; p50/p99 over the latest STATS_WINDOW solves (ms)."""
        t = self._times[: min(self.solves, STATS_WINDOW)] * 1e3
        pct = (lambda q: float(np.percentile(t, q))) if t.size else (lambda q: 0.0)
        return {
            "solves": self.solves,
            "fallbacks": self.fallbacks,
            "infeasible": self.infeasible,
            "late": self.late,
            "p50_ms": pct(50),
            "p99_ms": pct(99),
            "max_ms": self._max_s * 1e3,
        }
