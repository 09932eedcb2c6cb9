"""The stability gate of a constrained schedule (mpc-c), as issue 13 asks: the unconstrained law's spectral radius at
every schedule point (eqs 28-30, the fallback) PLUS a closed-loop move at each of a few travel points, run through
the same `Supervisor` the live loop runs, on the simulated plant. A QP's constraints make the closed loop nonlinear,
so eigenvalues alone cannot judge it; the moves show it settles, holds its constraints and never falls back for an
infeasible QP.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from umm_engine.control.schedule import GainSchedule
from umm_engine.live.jobs import Move
from umm_engine.live.offline import run_job
from umm_engine.live.supervisor import SupervisorSettings
from umm_engine.model.dynamics import Model
from umm_engine.sim.settings import SimSettings, SliderDrive

#: Travel points the check starts a move from, as fractions of the travel (ends, middle, in between).
CHECK_FRACTIONS = (-0.85, -0.3, 0.3, 0.85)
#: A constrained state may exceed its bound by this fraction before the check calls it violated (soft bounds).
SOFT_TOLERANCE = 0.05


def check_constrained(
    schedule: GainSchedule,
    model: Model,
    *,
    fractions: Sequence[float] = CHECK_FRACTIONS,
    distance: float = 0.15,
    max_speed: float = 0.3,
    settle_s: float = 2.0,
    slider: str = "stepper",
) -> list[dict[str, object]]:
    """Problems of a constrained schedule (empty: accepted): unstable points, and per travel point a move of
    `distance` m towards the middle that does not settle within settle_s after its reference arrives, exceeds
    a state bound by more than SOFT_TOLERANCE, or meets an infeasible QP. Each problem has a message."""
    if schedule.qp is None:
        raise ValueError(f"schedule {schedule.name!r}: has no QP (only mpc-c schedules are checked here)")
    if not (math.isfinite(distance) and 0 < distance <= model.params.travel):
        raise ValueError(f"distance = {distance!r} m: must be in (0, {model.params.travel}] (the travel)")
    problems: list[dict[str, object]] = []
    for u in schedule.unstable_points():
        msg = (
            f"p_s_ref = {u['p_s_ref']:+.3f} m: the unconstrained law's spectral radius {u['spectral_radius']:.6f} >= 1"
        )
        problems.append({"kind": "spectral_radius", **u, "message": msg})
    qp, travel = schedule.qp, model.params.travel
    settings = SimSettings(slider=SliderDrive(mode=slider))
    sup_settings = SupervisorSettings(settle_timeout_s=settle_s, qp_budget_s=math.inf)
    for frac in fractions:
        p0 = float(np.clip(frac * travel, -travel, travel))
        target = float(np.clip(p0 - math.copysign(distance, p0 if p0 else -1.0), -travel, travel))
        run = run_job(model, model, schedule, (Move(target, 0.2, max_speed),), settings, p0=p0, supervisor=sup_settings)
        rep = run.meta["reports"][0]
        where = f"move {p0:+.3f} -> {target:+.3f} m"
        if rep["status"] != "done":
            problems.append({"kind": "move", "p_s": p0, "message": f"{where}: {rep['status']} ({rep['reason']})"})
        deg = 180.0 / math.pi
        for name, bound, scale, unit in (
            ("theta_p1", qp.bound[0], deg, "deg"),
            ("theta_p2", qp.bound[1], deg, "deg"),
            ("dp_s", qp.bound[3], 1.0, "m/s"),
        ):
            peak = float(np.max(np.abs(run.signal(name))))
            if peak > (1 + SOFT_TOLERANCE) * bound:
                msg = f"{where}: |{name}| reached {peak * scale:.4g} {unit}, bound {bound * scale:.4g} {unit}"
                problems.append({"kind": "constraint", "p_s": p0, "message": msg})
        stats = run.meta["qp"] or {}
        if stats.get("infeasible", 0):
            problems.append(
                {"kind": "infeasible", "p_s": p0, "message": f"{where}: {stats['infeasible']} infeasible QP(s)"}
            )
    return problems
