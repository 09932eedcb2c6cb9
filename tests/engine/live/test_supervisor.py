"""The live controller (umm_engine/live/supervisor.py) on the simulated rig: pick-and-place jobs, the interpolated law,
bumpless switching, cancel and hold, input checks, failed moves and an allocation-free hot path.

References are the physics (the plant must reach the targets and come to rest), the schedule's own interpolated
law (`GainSchedule.law_at`) evaluated here in plain numpy, and the definitions of bumpless transfer.
"""

from __future__ import annotations

import gc
import math
import tracemalloc
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from umm_engine.control.presets import CONTROLLER_NAMES, get_preset
from umm_engine.control.schedule import GainSchedule, build_schedule, operating_points
from umm_engine.control.tuning import apply_tuning
from umm_engine.live.jobs import Move
from umm_engine.live.supervisor import Supervisor, SupervisorSettings, reports_of
from umm_engine.model import equilibrium as _eq
from umm_engine.model.dynamics import C_OUT, Model
from umm_engine.model.params import table1
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings

TS = 0.01
JOB = (Move(0.12, 0.2), Move(-0.2, 0.0), Move(0.25, 0.5, max_speed=0.2))


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module")
def schedules(model: Model) -> dict[str, GainSchedule]:
    """The shipped "ours" schedules, plus mpc-i with another tuning (R x 4: same integral gains)."""
    ops = operating_points(model, "least-tilt")
    out = {name: build_schedule(name, model, "ours", ops=ops) for name in CONTROLLER_NAMES}
    pre = get_preset("mpc-i", "ours")
    out["mpc-i-tuned"] = build_schedule("mpc-i", model, apply_tuning(pre, {"R": [4.0 * r for r in pre.R]}), ops=ops)
    return out


@dataclass
class Trace:
    """What a run saw, one row per sample."""

    t: list[float] = field(default_factory=list)
    meas: list[np.ndarray] = field(default_factory=list)
    x: list[np.ndarray] = field(default_factory=list)  #: true state at the sample
    u: list[np.ndarray] = field(default_factory=list)
    ref: list[tuple[float, float, float]] = field(
        default_factory=list
    )  #: p_s_ref, dp_s_ref, ddp_s_ref used by the step
    z_before: list[np.ndarray] = field(default_factory=list)

    def array(self, name: str) -> np.ndarray:
        return np.array(getattr(self, name))


def _rig(
    model: Model,
    schedule: GainSchedule,
    p0: float,
    noise: float = 0.0,
    seed: int = 0,
    settings: SupervisorSettings | None = None,
) -> tuple[Supervisor, SimPlant]:
    eq = _eq.solve(model, p0, schedule.policy)
    return (
        Supervisor(schedule, model, p0, settings),
        SimPlant(model, eq.x_r, SimSettings(noise_scale=noise, seed=seed)),
    )


def _run(
    sup: Supervisor,
    plant: SimPlant,
    k0: int,
    n: int,
    trace: Trace | None = None,
    until_idle: bool = False,
    actions: dict | None = None,
) -> int:
    """Run samples k0 .. k0 + n - 1 (or until the job ends); actions[k](t) runs before step k. Returns next k."""
    k = k0
    while k < k0 + n:
        t = k * TS
        if actions and k in actions:
            actions[k](t)
        meas = plant.measure().copy()
        if trace is not None:
            trace.t.append(t)
            trace.meas.append(meas)
            trace.x.append(plant.x.copy())
            trace.z_before.append(sup.z.copy())
        u = sup.step(t, meas).copy()
        if trace is not None:
            trace.u.append(u)
            trace.ref.append((sup.p_s_ref, sup.dp_s_ref, sup.ddp_s_ref))
        plant.step(u)
        k += 1
        if until_idle and not sup.busy:
            break
    return k


def _hand_law(
    model: Model,
    s: GainSchedule,
    meas: np.ndarray,
    ref: tuple[float, float, float],
    z: np.ndarray,
    b: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(raw, u, Kz) of the interpolated law at the reference, in numpy: u = sat(u_r + ff + Kx (x - x_r) + Kz z
    + Ke (r - C x) + b) with x_r, r following the reference and ff = m_s ddp_s_ref + c dp_s_ref on the slider force."""
    p, v, a = ref
    L = s.law_at(p)
    x_r = L["x_r"].copy()
    x_r[10], x_r[11] = p, v
    r = L["r"].copy()
    r[2] = p
    u_r = L["u_r"].copy()
    u_r[2] += model.params.m_s * a + model.params.slider_drag * v
    raw = u_r + L["Kx"] @ (meas - x_r) + L["Kz"] @ z + L["Ke"] @ (r - C_OUT @ meas)
    if b is not None:
        raw = raw + b
    return raw, np.clip(raw, L["u_min"], L["u_max"]), L["Kz"]


# ------------------------------------------------------------------------------------------ jobs


@pytest.mark.parametrize("noise", [0.0, 1.0])
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_three_move_job_ends_done(model: Model, schedules: dict[str, GainSchedule], name: str, noise: float) -> None:
    sup, plant = _rig(model, schedules[name], 0.0, noise, seed=4)
    sup.start_job("job-1", JOB, 0.0)
    assert sup.busy and reports_of(sup)[0]["status"] == "moving"
    trace = Trace()
    end = _run(sup, plant, 0, 6000, trace, until_idle=True)
    assert not sup.busy and reports_of(sup) is None, f"job still running after {end * TS:.1f} s"
    events = sup.pop_events()
    assert sup.pop_events() == []
    expected = [(kind, i) for i in range(len(JOB)) for kind in ("move_started", "move_arrived", "move_done")]
    assert [(e.kind, e.move_index) for e in events] == [*expected, ("job_done", None)]
    assert all(e.job_id == "job-1" and e.reason is None for e in events)
    times = [e.t for e in events]
    assert times == sorted(times)
    for i in range(len(JOB) - 1):  # the next move starts the sample the previous one is done
        assert events[3 * i + 2].t == events[3 * i + 3].t
    reports = sup.last_job.reports
    x = trace.array("x")
    for i, (mv, rep) in enumerate(zip(JOB, reports, strict=True)):
        assert rep.status == "done" and rep.reason is None
        assert rep.final_error_mm is not None and rep.final_error_mm < 1.0, (i, rep.final_error_mm)
        assert math.isfinite(rep.arrival_time_s) and math.isfinite(rep.duration_s)
        # Arrival is judged after the reference has arrived and the slider stayed in the band settle_hold_s.
        assert rep.arrival_time_s >= rep.trajectory_s + sup.settings.settle_hold_s - TS - 1e-9
        assert rep.duration_s == pytest.approx(rep.arrival_time_s + mv.dwell_s, abs=TS + 1e-9)
        # The true slider did get there: at the sample the move was done it was within 1 mm of the target.
        k_done = round(events[3 * i + 2].t / TS)
        assert abs(x[k_done, 10] - mv.p_s_target) < 1e-3
        # Sanity, not tuning: the slider follows the reference and overshoots less than a quarter of the move
        # (ours: up to about 16 mm for mpc-i / lqr-i, which trade slider tracking for platform vibration).
        distance_mm = abs(mv.p_s_target - (JOB[i - 1].p_s_target if i else 0.0)) * 1e3
        assert rep.max_tracking_error_mm < 0.25 * distance_mm and rep.overshoot_mm < 0.25 * distance_mm
    # At the end the slider rests at the last target (true state), within travel throughout.
    assert abs(plant.x[10] - JOB[-1].p_s_target) < 1e-3 and abs(plant.x[11]) < 5e-3
    assert np.max(np.abs(x[:, 10])) <= model.params.travel


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_step_is_the_interpolated_law_with_integral_action(
    model: Model, schedules: dict[str, GainSchedule], name: str
) -> None:
    s = schedules[name]
    if s.qp is not None:  # mpc-c: here its unconstrained law (the fallback); the QP's input: test_supervisor_qp.py
        s = replace(s, qp=None)
    sup, plant = _rig(model, s, -0.1, noise=1.0, seed=2)
    sup.start_job("j", (Move(0.15, 0.0), Move(-0.05, 0.0)), 0.0)
    trace = Trace()
    _run(sup, plant, 0, 400, trace)
    z = trace.array("z_before")
    saturated = 0
    for k in range(len(trace.t) - 1):
        raw, u, _ = _hand_law(model, s, trace.meas[k], trace.ref[k], z[k])
        np.testing.assert_allclose(trace.u[k], u, rtol=0, atol=1e-9, err_msg=f"{name} sample {k}")
        # Eq 14: z(k+1) = z(k) + e(k), an integrator frozen only when its input is saturated.
        e = np.array([0.0, 0.0, trace.ref[k][0]]) - C_OUT @ trace.meas[k]
        e[:2] += s.law_at(trace.ref[k][0])["r"][:2]
        dz = z[k + 1] - z[k]
        if np.array_equal(raw, u):
            np.testing.assert_allclose(dz, e, rtol=0, atol=1e-12)
        else:
            saturated += 1
            assert all(abs(d - ei) < 1e-12 or d == 0.0 for d, ei in zip(dz, e, strict=True))
    assert saturated < len(trace.t) // 2
    # The reference is the planned minimum-jerk move: starts at p0 and never exceeds the move's limits.
    ref = np.array(trace.ref)
    assert ref[0, 0] == pytest.approx(-0.1, abs=1e-12)
    assert np.max(np.abs(ref[:, 1])) <= 0.3 + 1e-12 and np.max(np.abs(ref[:, 2])) <= sup.settings.max_accel + 1e-9


def test_feedforward_off_leaves_the_holding_force(model: Model, schedules: dict[str, GainSchedule]) -> None:
    s = schedules["lqr-i"]
    on, plant = _rig(model, s, 0.0)
    off = Supervisor(s, model, 0.0, SupervisorSettings(feedforward=False))
    for sup in (on, off):
        sup.start_job("j", (Move(0.2),), 0.0)
    meas = plant.measure().copy()
    for k in range(40):
        u_on = on.step(k * TS, meas).copy()
        u_off = off.step(k * TS, meas).copy()
        ff = model.params.m_s * on.ddp_s_ref + model.params.slider_drag * on.dp_s_ref
        # Same measurements, same z: the only difference is the feed-forward on the slider force (unsaturated).
        if abs(u_on[2]) < 10.0 and abs(u_off[2]) < 10.0:
            np.testing.assert_allclose(u_on - u_off, [0.0, 0.0, ff], rtol=0, atol=1e-12)
    assert ff != 0.0


# ------------------------------------------------------------------------------------------ bumpless switching


@pytest.mark.parametrize("target", ["mpc-i-tuned", "lqr-i", "mpc-pi"])
def test_bumpless_switch(model: Model, schedules: dict[str, GainSchedule], target: str) -> None:
    """Two identical supervisors on the same measurements; one switches schedule at sample K mid-move."""
    old, new = schedules["mpc-i"], schedules[target]
    a, plant = _rig(model, old, 0.0)
    b = Supervisor(old, model, 0.0)
    for sup in (a, b):
        sup.start_job("j", (Move(0.2, 5.0),), 0.0)
    K, N = 50, 400
    fade = math.exp(-TS / b.settings.bumpless_tau_s)
    ua, ub, zb, meas_, refs = [], [], [], [], []
    for k in range(K + N + 1):
        t = k * TS
        meas = plant.measure().copy()
        if k == K:
            b.set_schedule(new)
            z_at_switch = a.z.copy()
            assert b.schedule is old  # the switch happens in the next step
        zb.append(b.z.copy())
        ua.append(a.step(t, meas).copy())
        ub.append(b.step(t, meas).copy())
        meas_.append(meas)
        refs.append((a.p_s_ref, a.dp_s_ref, a.ddp_s_ref))
        assert (b.p_s_ref, b.dp_s_ref, b.ddp_s_ref) == refs[-1]
        plant.step(ua[-1])  # the plant follows the unswitched supervisor
    ua, ub = np.array(ua), np.array(ub)
    assert b.schedule is new
    np.testing.assert_array_equal(ub[:K], ua[:K])
    # At the switch sample the output is the unswitched one's ...
    np.testing.assert_allclose(ub[K], ua[K], rtol=0, atol=1e-9)
    # ... although the new law alone (integral action carried over: Kz_new z_new = Kz_old z_old) would jump.
    _, _, kz_old = _hand_law(model, old, meas_[K], refs[K], z_at_switch)
    kz_new = new.law_at(refs[K][0])["Kz"]
    z_new = np.linalg.solve(kz_new, kz_old @ z_at_switch)
    raw_new, u_new, _ = _hand_law(model, new, meas_[K], refs[K], z_new)
    jump = np.max(np.abs(u_new - ua[K]))
    assert jump > 0.05, f"the schedules barely differ here ({jump:.3g}): the test would not see a missing offset"
    offset = ua[K] - raw_new
    # After the switch: the new law plus the offset, decaying with time constant bumpless_tau_s.
    for n in range(1, N + 1):
        _, u_exp, _ = _hand_law(model, new, meas_[K + n], refs[K + n], zb[K + n], b=offset * fade**n)
        np.testing.assert_allclose(ub[K + n], u_exp, rtol=0, atol=1e-9, err_msg=f"{target}: sample K + {n}")
    np.testing.assert_allclose(kz_new @ zb[K + 1], kz_old @ z_at_switch + kz_new @ (zb[K + 1] - z_new), atol=1e-12)
    # The offset fades: 3 s later (three time constants) the two outputs differ far less than the bare jump.
    if target == "mpc-i-tuned":  # same integral gains, so the laws agree once the plant is near rest
        assert np.max(np.abs(ub[K + 300] - ua[K + 300])) < 0.2 * jump
        assert np.max(np.abs(ub[K + 1] - ua[K + 1])) < 0.1 * jump  # no jump one sample later either


def test_set_schedule_refuses_another_sample_time(model: Model, schedules: dict[str, GainSchedule]) -> None:
    sup = Supervisor(schedules["mpc-i"], model, 0.0)
    with pytest.raises(ValueError, match="Ts"):
        sup.set_schedule(replace(schedules["lqr-i"], Ts=0.02))


# ------------------------------------------------------------------------------------------ cancel and hold


def test_cancel_mid_move_comes_to_rest_smoothly(model: Model, schedules: dict[str, GainSchedule]) -> None:
    sup, plant = _rig(model, schedules["mpc-i"], -0.1, noise=1.0, seed=9)
    sup.start_job("j", (Move(0.2), Move(0.0)), 0.0)
    K = 80
    trace = Trace()
    _run(sup, plant, 0, 500, trace, actions={K: lambda t: sup.cancel(t, "operator")})
    ref = np.array(trace.ref)
    assert abs(ref[K - 1, 1]) > 0.1  # it was moving fast when cancelled
    events = sup.pop_events()
    assert [(e.kind, e.move_index, e.reason) for e in events] == [
        ("move_started", 0, None),
        ("job_cancelled", 0, "operator"),
    ]
    assert events[-1].t == pytest.approx(K * TS)
    assert not sup.busy and [r.status for r in sup.last_job.reports] == ["cancelled", "cancelled"]
    assert all(r.reason == "operator" for r in sup.last_job.reports)
    # The reference is smooth through the cancel: position and velocity continuous, acceleration bounded.
    a_max = sup.settings.max_accel
    assert np.max(np.abs(np.diff(ref[:, 0]))) <= 0.3 * TS * 1.01
    assert np.max(np.abs(np.diff(ref[:, 1]))) <= 1.5 * a_max * TS
    assert np.max(np.abs(ref[:, 2])) <= 1.5 * a_max
    assert np.all(ref[K:, 1] >= -1e-12)  # it stops ahead, never reverses
    assert ref[-1, 1] == 0.0 and ref[-1, 2] == 0.0 and np.all(ref[-100:, 0] == ref[-1, 0])
    stop = ref[-1, 0]
    assert ref[K - 1, 0] < stop < 0.2 and abs(stop) <= model.params.travel
    # The slider comes to rest at the stop point, inside the travel all along.
    x = trace.array("x")
    assert np.max(np.abs(x[:, 10])) <= model.params.travel
    assert abs(plant.x[10] - stop) < 1e-3 and abs(plant.x[11]) < 5e-3


def test_cancel_near_the_end_of_travel_keeps_the_reference_inside(
    model: Model, schedules: dict[str, GainSchedule]
) -> None:
    travel = model.params.travel
    sup, plant = _rig(model, schedules["mpc-i"], 0.0, settings=SupervisorSettings(max_accel=0.5))
    sup.start_job("j", (Move(travel),), 0.0)
    trace = Trace()
    _run(sup, plant, 0, 400, trace, actions={119: lambda t: sup.cancel(t)})
    assert max(r[0] for r in trace.ref) <= travel


def test_hold_while_settling_stops_the_job_and_holds_the_reference(
    model: Model, schedules: dict[str, GainSchedule]
) -> None:
    sup, plant = _rig(model, schedules["mpc-pi"], 0.0)
    sup.start_job("j", (Move(0.2, 1.0), Move(-0.1)), 0.0)
    K = 150  # after the first trajectory (about 1.3 s), while settling: the reference is at rest at 0.2 m
    trace = Trace()
    _run(sup, plant, 0, K + 400, trace, actions={K: lambda t: sup.hold(t)})
    events = sup.pop_events()
    assert events[-1].kind == "job_cancelled" and events[-1].reason == "stopped"
    assert "move_done" not in [e.kind for e in events]
    assert not sup.busy and [r.status for r in sup.last_job.reports] == ["cancelled", "cancelled"]
    assert sup.p_s_ref == pytest.approx(0.2, abs=1e-12) and sup.dp_s_ref == 0.0 and not sup.moving
    assert abs(plant.x[10] - 0.2) < 5e-4 and abs(plant.x[11]) < 5e-3
    # Holding again while idle changes nothing and reports nothing.
    k = K + 400
    k = _run(sup, plant, k, 1, actions={k: lambda t: sup.hold(t)})
    assert sup.p_s_ref == pytest.approx(0.2, abs=1e-12) and sup.pop_events() == []


def test_hold_mid_move_stops_within_the_acceleration_limit(model: Model, schedules: dict[str, GainSchedule]) -> None:
    sup, plant = _rig(model, schedules["mpc-pi"], 0.0)  # the tightest slider tracking of the four
    sup.start_job("j", (Move(0.2),), 0.0)
    K = 60  # 0.6 s into the move: the reference is at full speed
    trace = Trace()
    _run(sup, plant, 0, 400, trace, actions={K: lambda t: sup.hold(t)})
    ref = np.array(trace.ref)
    assert ref[K - 1, 1] > 0.25
    assert np.max(np.abs(ref[K:, 2])) <= sup.settings.max_accel * (1 + 1e-6)
    assert np.all(ref[K:, 1] >= -1e-12)  # it does not reverse
    stop = sup.p_s_ref
    assert ref[K - 1, 0] < stop < 0.2 and not sup.moving
    # The slider comes to rest at the stop point (no reversal, no slam past it).
    assert np.max(trace.array("x")[:, 10]) - stop < 5e-3
    assert abs(plant.x[10] - stop) < 1e-3


def test_a_job_started_while_stopping_respects_its_limits(model: Model, schedules: dict[str, GainSchedule]) -> None:
    sup, plant = _rig(model, schedules["mpc-i"], 0.0)
    sup.start_job("first", (Move(0.2),), 0.0)
    trace = Trace()
    _run(
        sup,
        plant,
        0,
        400,
        trace,
        actions={60: lambda t: sup.cancel(t), 61: lambda t: sup.start_job("next", (Move(-0.1),), t)},
    )
    ref = np.array(trace.ref)
    assert ref[60, 1] > 0.25  # still moving fast when the next job starts
    assert np.max(np.abs(ref[61:, 1])) <= 0.3 + 1e-9
    assert np.max(np.abs(ref[61:, 2])) <= sup.settings.max_accel * (1 + 1e-6)


# ------------------------------------------------------------------------------------------ checks and failures


@pytest.mark.parametrize(
    ("moves", "fragment"),
    [
        ((Move(0.1), Move(0.3)), "moves[1].p_s_target = 0.3"),
        ((Move(-0.2951),), "moves[0].p_s_target = -0.2951"),
        ((Move(math.nan),), "moves[0].p_s_target = nan"),
        ((Move(math.inf),), "moves[0].p_s_target = inf"),
        ((Move(0.1), Move(0.0), Move(0.2, dwell_s=-1.0)), "moves[2].dwell_s = -1.0"),
        ((Move(0.1, dwell_s=math.nan),), "moves[0].dwell_s = nan"),
        ((Move(0.1, dwell_s=4000.0),), "moves[0].dwell_s = 4000.0"),
        ((Move(0.1, max_speed=0.0),), "moves[0].max_speed = 0.0"),
        ((Move(0.0), Move(0.1, max_speed=0.5)), "moves[1].max_speed = 0.5"),
        ((Move(0.1, max_speed=math.nan),), "moves[0].max_speed = nan"),
    ],
)
def test_bad_moves_are_refused_naming_the_field(
    model: Model, schedules: dict[str, GainSchedule], moves: tuple, fragment: str
) -> None:
    sup = Supervisor(schedules["mpc-i"], model, 0.0)
    with pytest.raises(ValueError) as info:
        sup.start_job("bad", moves, 0.0)
    assert fragment in str(info.value), str(info.value)
    assert not sup.busy and sup.events == [] and sup.p_s_ref == 0.0


def test_empty_and_overlapping_jobs_are_refused(model: Model, schedules: dict[str, GainSchedule]) -> None:
    sup = Supervisor(schedules["mpc-i"], model, 0.0)
    with pytest.raises(ValueError, match="moves"):
        sup.start_job("empty", (), 0.0)
    sup.start_job("one", (Move(0.1),), 0.0)
    with pytest.raises(RuntimeError, match="one"):
        sup.start_job("two", (Move(0.2),), 0.0)
    assert sup.job.job_id == "one"


def test_a_move_that_cannot_settle_fails_the_job(model: Model, schedules: dict[str, GainSchedule]) -> None:
    cfg = SupervisorSettings(settle_tol=1e-9, settle_timeout_s=0.05)
    sup, plant = _rig(model, schedules["lqr-i"], 0.0, noise=1.0, settings=cfg)
    sup.start_job("doomed", (Move(0.1), Move(0.0)), 0.0)
    _run(sup, plant, 0, 2000, until_idle=True)
    assert not sup.busy
    events = sup.pop_events()
    assert [e.kind for e in events] == ["move_started", "job_failed"]
    failed = events[-1]
    assert failed.move_index == 0 and failed.job_id == "doomed"
    assert "not settled" in failed.reason and "0.1 m" in failed.reason
    first, second = sup.last_job.reports
    assert first.status == "failed" and first.reason == failed.reason and first.arrival_time_s is None
    assert first.final_error_mm is not None and first.final_error_mm > 1e-6
    assert second.status == "cancelled" and second.reason == "an earlier move failed"
    # It failed once the timeout after the reference's arrival had passed, not before.
    t_end = first.t_start + first.trajectory_s
    assert t_end + cfg.settle_timeout_s < failed.t <= t_end + cfg.settle_timeout_s + 2 * TS


# ------------------------------------------------------------------------------------------ the hot path


def test_step_allocates_nothing_on_the_hot_path(model: Model, schedules: dict[str, GainSchedule]) -> None:
    sup, plant = _rig(model, schedules["mpc-i"], 0.0, noise=1.0, seed=3)
    sup.start_job("long", (Move(0.2, 60.0),), 0.0)
    k = _run(sup, plant, 0, 300)  # warm-up: compiled, mid-dwell
    gc.collect()
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for _ in range(1000):
            t = k * TS
            plant.step(sup.step(t, plant.measure()))
            k += 1
        gc.collect()  # drops free-listed argument tuples, which tracemalloc would count as held
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert sup.busy
    assert after - before < 4096, f"{after - before} B held after 1000 steps"
