"""The supervisor's mpc-c hook: the QP's input is applied, a late solve falls back to the unconstrained law (the
same law exactly) and is counted, the integrators freeze while the QP holds an input at its bound, and a switch to
and from mpc-c is bumpless."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from umm_engine.control.presets import get_preset
from umm_engine.control.schedule import build_schedule, operating_points
from umm_engine.live.jobs import Move
from umm_engine.live.supervisor import Supervisor, SupervisorSettings
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import SimSettings, SliderDrive, stepper_velocity

P0 = -0.1


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.fixture(scope="module")
def ops(model):
    return operating_points(model, "plumb", 9)


@pytest.fixture(scope="module")
def mpcc(model, ops):
    return build_schedule("mpc-c", model, "ours", ops=ops)


@pytest.fixture(scope="module")
def mpci(model, ops):
    return build_schedule("mpc-i", model, "ours", policy="plumb", ops=ops)


def _drive(model, sup, plant, n, t0=0, on_tick=None):
    """n ticks of the live loop's order (measure, step, drive the stepper); returns the inputs (n, 3)."""
    out = np.zeros((n, 3))
    for k in range(t0, t0 + n):
        if on_tick is not None:
            on_tick(k, sup)
        meas = plant.measure()
        u = sup.step(k * 0.01, meas)
        out[k - t0] = u
        plant.step(u, 0, 0, stepper_velocity(u[2], meas[11], model, 0.01, 0.3))
    return out


def _setup(model, sched, settings=None, anti_windup=True):
    sup = Supervisor(sched, model, P0, settings or SupervisorSettings(qp_budget_s=math.inf), anti_windup=anti_windup)
    plant = SimPlant(model, sched.law_at(P0)["x_r"], SimSettings(slider=SliderDrive(mode="stepper")))
    sup.start_job("j", (Move(P0 + 0.15, 0.5),), 0.0)
    return sup, plant


def test_qp_stats_only_with_a_qp(model, mpcc, mpci) -> None:
    assert Supervisor(mpci, model, 0.0).qp_stats is None and Supervisor(mpci, model, 0.0).qp is None
    sup, plant = _setup(model, mpcc)
    _drive(model, sup, plant, 50)
    s = sup.qp_stats
    assert s["solves"] == 50 and s["fallbacks"] == s["late"] == s["infeasible"] == 0
    assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]


def test_a_late_solve_applies_the_unconstrained_law(model, mpcc) -> None:
    """Budget 0: every solve is late, so the run is the unconstrained schedule's (qp=None) to the last bit."""
    late, plant_a = _setup(model, mpcc, SupervisorSettings(qp_budget_s=0.0))
    plain, plant_b = _setup(model, dataclasses.replace(mpcc, qp=None), SupervisorSettings(qp_budget_s=0.0))
    ua, ub = _drive(model, late, plant_a, 120), _drive(model, plain, plant_b, 120)
    np.testing.assert_array_equal(ua, ub)
    s = late.qp_stats
    assert s["solves"] == s["fallbacks"] == s["late"] == 120 and s["infeasible"] == 0
    # and the QP, on time, does apply something else
    on_time, plant_c = _setup(model, mpcc)
    assert np.max(np.abs(_drive(model, on_time, plant_c, 120) - ua)) > 1e-3


def test_integrators_freeze_while_the_qp_holds_an_input_at_its_bound(model, ops) -> None:
    """f_s bound 1.5 N: the move's acceleration needs more, the QP holds f_s at the bound, and while it does the
    slider's integrator does not move in the direction that pushes f_s further out (it does without anti-windup)."""
    pre = dataclasses.replace(get_preset("mpc-c", "ours"), u_max=(3.0, 3.0, 1.5))
    sched = build_schedule("mpc-c", model, pre, ops=ops)
    assert np.all(sched.Kz[:, 2, 2] > 0)
    held = {True: 0, False: 0}
    for aw in (True, False):
        sup, plant = _setup(model, sched, anti_windup=aw)
        for k in range(150):
            meas = plant.measure()
            z0 = sup.z.copy()
            u = sup.step(k * 0.01, meas).copy()
            e = sup.r[2] - meas[10]
            if abs(u[2]) >= 1.5 - 1e-9 and np.sign(u[2]) * e * sched.Kz[0, 2, 2] > 0:
                held[aw] += 1
                if aw:
                    assert sup.z[2] == z0[2], k
                else:
                    assert sup.z[2] == pytest.approx(z0[2] + e, abs=1e-15)
            plant.step(u, 0, 0, stepper_velocity(u[2], meas[11], model, 0.01, 0.3))
        assert sup.qp_stats["fallbacks"] == 0
    assert held[True] >= 5 and held[False] >= 5  # the case did hold f_s at its bound


@pytest.mark.parametrize("direction", ["to", "from"])
def test_switch_to_and_from_mpc_c_is_bumpless(model, mpcc, mpci, direction: str) -> None:
    """Mid-move, the tick of the switch applies what the old controller would have (a twin that does not switch),
    and the input stays continuous after it (no tick-to-tick step larger than the move's own)."""
    old, new = (mpci, mpcc) if direction == "to" else (mpcc, mpci)
    twin, plant_t = _setup(model, old)
    sw, plant_s = _setup(model, old)
    k_sw = 40

    def switch(k, sup):
        if k == k_sw:
            sup.set_schedule(new)

    ut = _drive(model, twin, plant_t, k_sw + 1)
    us = _drive(model, sw, plant_s, k_sw + 1, on_tick=switch)
    np.testing.assert_allclose(us, ut, rtol=0, atol=1e-9)  # the switch tick equals the old controller's input
    assert sw.schedule is new and (sw.qp is None) == (new.qp is None)
    after = _drive(model, sw, plant_s, 60, t0=k_sw + 1)
    steps = np.abs(np.diff(np.vstack([us, after]), axis=0))
    # no step larger than either controller takes on its own over the same move
    alone = [_drive(model, *_setup(model, sched), k_sw + 60) for sched in (old, new)]
    own = np.max([np.abs(np.diff(a, axis=0)).max(axis=0) for a in alone], axis=0)
    assert np.all(steps[k_sw - 1 : k_sw + 3] <= 1.5 * own + 1e-6), (steps[k_sw - 1 : k_sw + 3], own)
    assert sw.qp_stats is None or sw.qp_stats["fallbacks"] == 0


@pytest.mark.parametrize("bad", [-0.001, float("nan"), "4 ms", True])
def test_qp_budget_is_checked(bad) -> None:
    with pytest.raises(ValueError, match=r"qp_budget_s = .* must be a number >= 0"):
        SupervisorSettings(qp_budget_s=bad)
