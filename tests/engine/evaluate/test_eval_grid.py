"""The scorecard's grid and variants: stable keys, only meaningful cases, and variants that change the plant alone."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.evaluate.cases import REGISTRY, build_grid, scenario_specs, select_rows
from umm_engine.evaluate.score import nominal_model, run_case, schedule_for
from umm_engine.evaluate.variants import VARIANTS, variant
from umm_engine.model import equilibrium
from umm_engine.model.linearize import linearize, modes
from umm_engine.model.params import table1
from umm_engine.sim.scenarios import LOAD2_KG


def test_keys_are_unique_and_file_name_safe() -> None:
    grid = build_grid()
    keys = [c.key for c in grid]
    assert len(keys) == len(set(keys)) > 100
    assert all("/" not in k and " " not in k for k in keys)
    assert len({r.key for r in REGISTRY}) == len(REGISTRY)


def test_grid_leaves_out_cases_the_variant_cannot_change() -> None:
    specs = {s.name: s for s in scenario_specs()}
    for c in build_grid():
        if c.scenario.slider == "stepper":
            assert c.variant.name != "slider-friction"  # an imposed stepper motion hides rail friction
        if specs[c.scenario.name].noise_scale >= 1.0:
            assert c.variant.name != "noise"
        assert c.scenario.kind in c.row.kinds


def test_unknown_names_are_refused_naming_what_is_allowed() -> None:
    with pytest.raises(ValueError, match=r"controller = 'mpc-x'.*mpc-pi"):
        select_rows(("mpc-x",))
    with pytest.raises(ValueError, match=r"scenario = 'paper-9'.*paper-4.1"):
        build_grid(None, ("paper-9",))
    with pytest.raises(ValueError, match=r"variant = 'wind'.*stiffness\+20"):
        variant("wind")
    assert {r.key for r in select_rows(("mpc-i",))} == {"mpc-i/paper-sim", "mpc-i/paper-exp", "mpc-i/ours"}
    assert [r.key for r in select_rows(("mpc-i/ours", "mpc-i/ours"))] == ["mpc-i/ours"]
    twice = build_grid(select_rows(("lqr-i",)), ("paper-4.1", "paper-4.1"), ("nominal", "nominal"))
    assert [c.key for c in twice] == ["lqr-i_ours__paper-4.1__nominal"]  # each case once


def _heave_hz(model) -> float:
    eq = equilibrium.solve(model, 0.0, "plumb")
    return next(m.frequency_hz for m in modes(linearize(model, eq.x_r, eq.u_r), model, top=1) if m.states[0] == "p_mz")


def test_stiffness_variant_changes_the_plant_physics_not_the_controllers_model() -> None:
    base = table1()
    nominal = VARIANTS["nominal"].plant_model(base)
    stiff = VARIANTS["stiffness+20"].plant_model(base)
    assert stiff.params.K_z == pytest.approx(1.2 * base.K_z) and stiff.params.K_a == pytest.approx(1.2 * base.K_a)
    # the heave mode of an undamped spring-mass goes as sqrt(K): +20 % stiffness -> sqrt(1.2) in frequency
    assert _heave_hz(stiff) / _heave_hz(nominal) == pytest.approx(np.sqrt(1.2), rel=0.02)
    # the controller is designed on the nominal model whatever the variant
    cases = [c for c in build_grid(select_rows(("mpc-pi/ours",)), ("paper-4.1",), ("nominal", "stiffness+20"))]
    s0, s1 = (schedule_for(c) for c in cases)
    assert np.array_equal(s0.Kx, s1.Kx) and np.array_equal(s0.rho, s1.rho)
    assert nominal_model().params == base
    # and the runs differ: the plant is not the nominal one
    (r0, run0), (r1, run1) = (run_case(c, s0) for c in cases)
    assert r0.status == r1.status == "ok"
    assert np.max(np.abs(run0.x[:, 0] - run1.x[:, 0])) > 1e-5


def test_load_delay_noise_and_friction_variants() -> None:
    base = table1()
    load = VARIANTS["load+0.7kg"].plant_model(base)
    assert load.params.m_s == pytest.approx(base.m_s + LOAD2_KG)
    delay = VARIANTS["delay-20ms"].plant_model(base)
    assert delay.effects.inputs.delay == pytest.approx(0.02) and delay.effects.per_sample
    friction = VARIANTS["slider-friction"].plant_model(base)
    assert friction.effects.value("slider_coulomb_friction", "force") == 1.0
    from umm_engine.sim.settings import SimSettings

    assert VARIANTS["noise"].settings(SimSettings()).noise_scale == 1.0
    assert VARIANTS["nominal"].settings(SimSettings(noise_scale=0.5)).noise_scale == 0.5
    for name in ("nominal", "stiffness+20", "noise"):
        assert not VARIANTS[name].plant_model(base).effects.per_sample
