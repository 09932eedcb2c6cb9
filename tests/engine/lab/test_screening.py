"""Linearised output sensitivities against the nonlinear replay, and the fits built on them.

The sensitivities (`screening.output_sensitivities`) come from the sensitivity equation along the replayed
trajectory; the reference is the nonlinear replay itself, differenced centrally with a small parameter step
(initial state held, as diagnose holds it). They must agree for every catalog parameter.
"""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.lab.catalog import CATALOG, ActiveEffect, EffectError, LabModel
from umm_engine.lab.excitation import Excitation
from umm_engine.lab.fitting import channel_scales
from umm_engine.lab.refine import refine
from umm_engine.lab.replay import Replayer
from umm_engine.lab.screening import linear_step, output_sensitivities
from umm_engine.lab.synth import synthesize

EXC = Excitation(duration=10.0)
#: Relative L2 disagreement allowed (all channels together). The smooth-sign frictions switch within
#: 0.01 rad/s (0.001 m/s), faster than a sample: their forcing is the least exact.
TOL = 0.005
TOL_FRICTION = 0.05


def _relative_error(meas, model, rp, x0, sens, j, effect, param) -> float:
    spec = CATALOG[effect].param(param)
    step = 1e-4 * abs(spec.scale)
    value = model.value(effect, param)
    lo = value - step if value - step >= spec.lower else value
    hi = value + step
    reps = [
        rp.run(model.with_effect(effect, **{**model.effects_dict().get(effect, {}), param: v}), x0=x0) for v in (lo, hi)
    ]
    num = den = 0.0
    for c in meas.output_channels:
        fd = (reps[1].outputs[c] - reps[0].outputs[c]) / (hi - lo)
        num += float(np.sum((fd - sens.columns[c][:, j]) ** 2))
        den += float(np.sum(fd**2))
    return np.sqrt(num / den)


@pytest.mark.parametrize("slider_mode", ["kinematic", "force"])
def test_sensitivities_agree_with_finite_differences_of_the_replay(slider_mode: str) -> None:
    meas, _ = synthesize([], EXC, seed=4, slider_mode=slider_mode)
    model = LabModel.for_measurement(meas)
    rp = Replayer(meas)
    rep = rp.run(model)
    params = [(n, p.name) for n, s in CATALOG.items() if s.visible(meas.slider_mode) for p in s.params]
    for accurate in (True, False):
        sens = output_sensitivities(meas, model, rep.x, params, accurate=accurate)
        for j, (effect, param) in enumerate(params):
            err = _relative_error(meas, model, rp, rep.x0, sens, j, effect, param)
            tol = TOL_FRICTION if "coulomb" in effect else TOL
            assert err <= (tol if accurate else 4 * tol), (effect, param, accurate, err)


def test_sensitivities_about_an_active_effect() -> None:
    # Linearised about a model that already has effects (as diagnose on top of a fitted model does).
    truth = [ActiveEffect("torque_gain_error", {"gain": 0.8}), ActiveEffect("cubic_stiffness_z", {"k3": 1e7})]
    meas, _ = synthesize(truth, EXC, seed=5)
    model = LabModel.for_measurement(meas, effects=truth)
    rp = Replayer(meas)
    rep = rp.run(model)
    params = [("torque_gain_error", "gain"), ("cubic_stiffness_z", "k3"), ("input_delay", "delay")]
    sens = output_sensitivities(meas, model, rep.x, params)
    for j, (effect, param) in enumerate(params):
        assert _relative_error(meas, model, rp, rep.x0, sens, j, effect, param) <= TOL, (effect, param)


def test_sensitivities_check_their_inputs() -> None:
    meas, _ = synthesize([], Excitation(duration=2.0), seed=1)
    model = LabModel.for_measurement(meas)
    with pytest.raises(ValueError, match=r"x: shape \(5, 12\)"):
        output_sensitivities(meas, model, np.zeros((5, 12)), [("input_delay", "delay")])
    x = Replayer(meas).run(model).x
    with pytest.raises(EffectError, match="'no_such_effect' is not a catalog effect"):
        output_sensitivities(meas, model, x, [("no_such_effect", "k")])


def test_linear_step_solves_a_linear_problem_within_bounds() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(size=(200, 2))
    theta = np.array([1.0, 0.0])
    truth = np.array([1.5, -0.2])
    r = J @ (truth - theta)
    free = linear_step(J, r, theta, np.array([0.0, -1.0]), np.array([3.0, 1.0]), np.array([1.0, 0.1]))
    assert np.allclose(free, truth, atol=1e-9)
    boxed = linear_step(J, r, theta, np.array([0.0, -0.1]), np.array([1.2, 1.0]), np.array([1.0, 0.1]))
    assert boxed[0] == pytest.approx(1.2) and boxed[1] >= -0.1 - 1e-12


def test_refine_recovers_a_parameter_in_few_replays() -> None:
    meas, _ = synthesize([ActiveEffect("input_delay", {"delay": 0.02})], EXC, seed=6)
    base = LabModel.for_measurement(meas)
    rp = Replayer(meas)
    x0 = rp.initial_state(base.with_effect("input_delay", delay=0.01))
    scales = channel_scales(meas)
    fit = refine(meas, rp, base, [("input_delay", "delay")], np.array([0.01]), x0, scales, slice(0, meas.n), 10)
    assert abs(fit.theta[0] - 0.02) < 1e-3, fit.theta
    assert fit.replays <= 10 and fit.sensitivity_passes <= 10
    assert fit.model.value("input_delay", "delay") == pytest.approx(fit.theta[0])
    with pytest.raises(ValueError, match="max_nfev = 0"):
        refine(meas, rp, base, [("input_delay", "delay")], np.array([0.01]), x0, scales, slice(0, meas.n), 0)
