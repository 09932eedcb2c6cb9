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
from umm_engine.live.supervisor import Supervisor, SupervisorSettings
from umm_engine.model.dynamics import Model
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings, SliderDrive, stepper_velocity

#: Travel points the check starts a move from, as fractions of the travel (ends, middle, in between).
CHECK_FRACTIONS = (-0.85, -0.3, 0.3, 0.85)
#: A constrained state may exceed its bound by this fraction before the check calls it violated (soft bounds).
SOFT_TOLERANCE = 0.05


def run_move(
    schedule: GainSchedule,
    model: Model,
    p0: float,
    move: Move,
    settings: SimSettings,
    supervisor: SupervisorSettings | None = None,
    max_s: float = 30.0,
) -> tuple[Supervisor, np.ndarray]:
    """One move from rest at p0 as the live loop runs it (stepper slider: f_s -> velocity command); returns the
    supervisor (its last_job's report, qp_stats) and the measured states (k, 12)."""
    sup = Supervisor(schedule, model, p0, supervisor)
    plant = SimPlant(model, schedule.law_at(p0)["x_r"], settings)
    sup.start_job("check", (move,), 0.0)
    stepper = settings.slider.mode == "stepper"
    rows, k, n_max = [], 0, round(max_s / schedule.Ts)
    while sup.busy and k < n_max:
        meas = plant.measure()
        rows.append(meas.copy())
        u = sup.step(k * schedule.Ts, meas)
        v = stepper_velocity(u[2], meas[11], model, schedule.Ts, settings.slider.v_max) if stepper else 0.0
        plant.step(u, 0, 0, v)
        k += 1
    if sup.busy:
        sup.cancel(k * schedule.Ts, f"not done within {max_s:g} s")
    return sup, np.array(rows)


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
        sup, X = run_move(schedule, model, p0, Move(target, 0.2, max_speed), settings, sup_settings)
        rep = sup.last_job.reports[0]
        where = f"move {p0:+.3f} -> {target:+.3f} m"
        if rep.status != "done":
            problems.append({"kind": "move", "p_s": p0, "message": f"{where}: {rep.status} ({rep.reason})"})
        peaks = {
            "theta_p1": (np.max(np.abs(X[:, 6])), qp.bound[0]),
            "theta_p2": (np.max(np.abs(X[:, 8])), qp.bound[1]),
            "dp_s": (np.max(np.abs(X[:, 11])), qp.bound[3]),
        }
        for name, (peak, bound) in peaks.items():
            if peak > (1 + SOFT_TOLERANCE) * bound:
                problems.append(
                    {
                        "kind": "constraint",
                        "p_s": p0,
                        "message": f"{where}: |{name}| reached {peak:.4g}, bound {bound:.4g}",
                    }
                )
        stats = sup.qp_stats or {}
        if stats.get("infeasible", 0):
            problems.append(
                {"kind": "infeasible", "p_s": p0, "message": f"{where}: {stats['infeasible']} infeasible QP(s)"}
            )
    return problems
