"""User effects compiled into the replay (umm_engine/model/effects/compiled.py, umm_engine/lab/replay.py): equal to
the Python path and to the equivalent catalog effect, the discovered-term style compiles, what numba cannot
compile falls back (with its reason) and still gives the right answer, the kernels are compiled once for every
user effect, and fitting a user effect runs compiled."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.lab import _replay_kernels as kernels
from umm_engine.lab.catalog import CATALOG, ActiveEffect, CustomEffect, LabModel, ParamSpec, custom_effect
from umm_engine.lab.excitation import Excitation
from umm_engine.lab.fitting import fit_effects
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.replay import Replayer, replay
from umm_engine.lab.synth import synthesize
from umm_engine.model.effects.compiled import user_layout


def _close(a: np.ndarray, b: np.ndarray, rtol: float = 1e-12) -> None:
    """Equal to rtol relative to the larger state magnitude (the replays' own tolerance)."""
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * (1 + np.abs(b).max()))


@pytest.fixture(scope="module")
def kinematic() -> Measurement:
    """Kinematic slider (the rig's stepper): the user effects see f_s as NaN."""
    meas, _ = synthesize([ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})], Excitation(duration=3.0), 4)
    return meas


@pytest.fixture(scope="module")
def force() -> Measurement:
    """Force-driven slider: f_s is an input the user effects see, p_s an output."""
    meas, _ = synthesize([], Excitation(duration=3.0), seed=5, slider_mode="force")
    return meas


# documented style (the catalog's force-type effects written by hand)
@custom_effect(params=CATALOG["pendulum_coulomb_friction"].params)
def user_coulomb(t, x, u, p):
    f = np.zeros(6)
    f[3] = p["torque"] * np.tanh(x[7] / 0.01)
    f[4] = p["torque"] * np.tanh(x[9] / 0.01)
    return f


@custom_effect(params=CATALOG["quadratic_damping_z"].params)
def user_quadratic_z(t, x, u, p):
    f = np.zeros(6)
    f[0] = p["c"] * abs(x[1]) * x[1]
    return f


@custom_effect(params=CATALOG["cubic_stiffness_z"].params)
def user_cubic_z(t, x, u, p):
    f = np.zeros(6)
    f[0] = p["k3"] * x[0] ** 3
    return f


# the style of discovered terms: abs, np.sign, np.sin, np.cos, small integer powers, products with the inputs
@custom_effect(
    params=[
        ParamSpec("a", "N m s^2/rad^2", -10.0, 10.0, 0.0, 1.0),
        ParamSpec("b", "N m", -1.0, 1.0, 0.0, 0.01),
        ParamSpec("c", "N", -1e4, 1e4, 0.0, 10.0),
    ]
)
def discovered_terms(t, x, u, p):
    F = np.zeros(6)
    F[3] = p["a"] * abs(x[7]) * x[7] + p["b"] * np.sign(x[9]) * np.cos(x[6]) ** 2
    F[4] = p["b"] * np.sin(x[8]) * x[9] ** 2
    F[0] = p["c"] * x[10] * x[0] + p["c"] * 1e-3 * x[1] ** 3
    F[2] = 1e-3 * p["b"] * u[0]
    return F


@custom_effect(params=[ParamSpec("w", "N m", -1.0, 1.0, 0.0, 0.01)])
def timed_push(t, x, u, p):
    """Time and the acting inputs reach the compiled effect as they reach the Python one (f_s NaN kinematic)."""
    F = np.zeros(6)
    F[3] = p["w"] * np.sin(2.0 * np.pi * 1.3 * t) + 0.01 * p["w"] * u[1]
    F[5] = 0.0 if np.isnan(u[2]) else 1e-3 * u[2]
    return F


@custom_effect()
def no_params(t, x, u, p):
    F = np.zeros(6)
    F[4] = 0.002 * x[9]
    return F


def test_a_user_effect_compiles_and_replays_as_the_catalog_effect_and_the_python_path(kinematic, force) -> None:
    for meas, user, name, values in (
        (kinematic, user_coulomb, "pendulum_coulomb_friction", {"torque": 0.02}),
        (kinematic, user_quadratic_z, "quadratic_damping_z", {"c": 3000.0}),
        (force, user_cubic_z, "cubic_stiffness_z", {"k3": 3e7}),
    ):
        rp = Replayer(meas)
        base = LabModel.for_measurement(meas)
        catalog = rp.run(base.with_effect(name, **values))
        model = base.with_effect(user, **values)
        assert model.compiled, model.effects_model.compiled_user.why
        compiled = rp.run(model, x0=catalog.x0)
        python = rp.run(model, x0=catalog.x0, compiled=False)
        assert compiled.compiled and compiled.why == ""
        assert not python.compiled and python.why == "compiled=False was asked"
        _close(compiled.x, catalog.x)
        _close(compiled.x, python.x)
        _close(compiled.f_s, python.f_s) if meas.slider_mode == "kinematic" else None
        off = rp.run(base, x0=catalog.x0)
        assert np.abs(off.x - compiled.x).max() > 1e-6, name  # the effect does act


def test_discovered_style_terms_time_and_inputs_compile_and_equal_the_python_path(kinematic, force) -> None:
    effects = (discovered_terms.activate(a=2.0, b=0.05, c=500.0), timed_push.activate(w=0.05), no_params.activate())
    for meas in (kinematic.slice(0, 120), force.slice(0, 120)):  # the first impulses and slider move
        rp = Replayer(meas)
        model = LabModel.for_measurement(meas, effects=effects)
        assert model.compiled, model.effects_model.compiled_user.why
        for horizon in (None, 4):  # the free run, and K-step prediction through the observer
            a = rp.run(model, horizon=horizon)
            b = rp.run(model, horizon=horizon, x0=a.x0, compiled=False)
            assert a.compiled and not b.compiled
            _close(a.x, b.x)
        assert np.abs(a.x - rp.run(LabModel.for_measurement(meas), x0=a.x0).x).max() > 1e-6


def test_the_kernels_are_compiled_once_for_every_user_effect(kinematic) -> None:
    rp = Replayer(kinematic)
    base = LabModel.for_measurement(kinematic)
    rp.run(base.with_effect(user_coulomb, torque=0.01))
    before = {k: len(getattr(kernels, k).signatures) for k in ("run_free", "run_observer")}
    for user, values in ((user_quadratic_z, {"c": 100.0}), (timed_push, {"w": 0.01}), (no_params, {})):
        rep = rp.run(base.with_effect(user, **values))
        assert rep.compiled
        rp.run(base)  # and the catalog-only model uses the same compiled kernels
    assert {k: len(getattr(kernels, k).signatures) for k in before} == before


def test_what_numba_cannot_compile_falls_back_and_still_gives_the_right_answer(kinematic) -> None:
    values = {"torque": 0.02}

    def friction_via_python(t, x, u, p):
        torque = dict(p)["torque"]  # numba has no dict(record): the Python path runs
        return np.array([0, 0, 0, torque * np.tanh(x[7] / 0.01), torque * np.tanh(x[9] / 0.01), 0.0])

    user = CustomEffect("friction_via_python", friction_via_python, CATALOG["pendulum_coulomb_friction"].params)
    rp = Replayer(kinematic)
    base = LabModel.for_measurement(kinematic)
    model = base.with_effect(user, **values)
    assert not model.compiled
    rep = rp.run(model)
    assert not rep.compiled and "friction_via_python" in rep.why and "numba cannot compile" in rep.why
    _close(rep.x, rp.run(base.with_effect("pendulum_coulomb_friction", **values), x0=rep.x0).x)
    with pytest.raises(ValueError, match="compiled=True: user effect 'friction_via_python'"):
        rp.run(model, compiled=True)


def test_a_compiled_form_that_disagrees_with_python_is_not_used(kinematic) -> None:
    """Python integers do not overflow, numba's int64 does: the probe states catch the difference."""

    @custom_effect()
    def big_integer(t, x, u, p):
        n = 3 + int(0.0 * x[0])
        F = np.zeros(6)
        F[3] = 1e-21 * n**41 * x[7]
        return F

    assert not LabModel.for_measurement(kinematic, effects=(big_integer.activate(),)).compiled
    assert "differs from Python" in big_integer.compiled_effect.why


def test_the_parameter_layout_and_the_wrong_shape() -> None:
    v = user_layout([discovered_terms, no_params, user_coulomb], [{"a": 1.0, "b": 2.0, "c": 3.0}, {}, {"torque": 4.0}])
    np.testing.assert_array_equal(v, [1.0, 2.0, 3.0, 0.0, 4.0])  # one unused slot for an effect without parameters
    short = CustomEffect("short_force", lambda t, x, u, p: np.zeros(3), ())
    assert short.compiled_effect.jit is None and "shape" in short.compiled_effect.why


def test_fitting_a_user_effect_runs_compiled(monkeypatch: pytest.MonkeyPatch) -> None:
    meas, _ = synthesize([ActiveEffect("pendulum_coulomb_friction", {"torque": 0.012})], Excitation(duration=4.0), 6)
    base = LabModel.for_measurement(meas)
    x0 = Replayer(meas).run(base.with_effect("pendulum_coulomb_friction", torque=0.012)).x0
    catalog = fit_effects(meas, base, ["pendulum_coulomb_friction"], max_nfev=8, x0=x0)

    def python_path(*args, **kwargs):
        raise AssertionError("the Python replay path ran while fitting a compilable user effect")

    monkeypatch.setattr(kernels, "advance_python", python_path)
    user = fit_effects(meas, base, ["user_coulomb"], customs=[user_coulomb], max_nfev=8, x0=x0)
    assert user.params["user_coulomb"]["torque"] == pytest.approx(catalog.params["pendulum_coulomb_friction"]["torque"])
    assert abs(user.params["user_coulomb"]["torque"] - 0.012) < 0.002
    assert user.nrmse_after == pytest.approx(catalog.nrmse_after, rel=1e-9)
    assert replay(meas, user.model, x0=x0).compiled


def plain_damping(t, x, u, p):
    F = np.zeros(6)
    F[3] = p["k"] * x[7]
    return F


def test_a_compiled_user_effect_pickles_without_its_compiled_forms() -> None:
    import pickle

    e = CustomEffect("plain_damping", plain_damping, (ParamSpec("k", "N m s/rad", 0.0, 1.0, 0.0, 0.1),))
    assert e.compiled_forces([e]).ok
    back = pickle.loads(pickle.dumps(e))
    assert "compiled_effect" not in back.__dict__ and "_compiled_sets" not in back.__dict__
    assert back.compiled_effect.jit is not None  # rebuilt on first use
