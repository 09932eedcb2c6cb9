"""The effect catalog (umm_engine/lab/catalog.py): names and parameters as the issue's table gives them, bounds
and validation, compiled forces against their formulas, parameter changes, input and output transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from umm_engine.lab import catalog as cat
from umm_engine.lab.catalog import (
    CATALOG,
    ActiveEffect,
    CustomEffect,
    EffectError,
    LabModel,
    ParamSpec,
    custom_effect,
    delay_series,
    effect_forces,
    lag_series,
)
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1

#: The issue's table, verbatim: name -> parameters.
TABLE = {
    "pendulum_coulomb_friction": ("torque",),
    "slider_coulomb_friction": ("force",),
    "cubic_stiffness_z": ("k3",),
    "cubic_stiffness_alpha": ("k3",),
    "cross_stiffness_z_beta": ("k",),
    "quadratic_damping_z": ("c",),
    "input_delay": ("delay",),
    "actuator_lag": ("tau",),
    "torque_gain_error": ("gain",),
    "payload_mass_error": ("delta_mass",),
    "stiffness_scale": ("scale_z", "scale_alpha", "scale_beta"),
    "sensor_bias": ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s"),
}
UNITS = {"torque": "N m", "force": "N", "delay": "s", "tau": "s", "gain": "-", "delta_mass": "kg"}


def test_catalog_has_exactly_the_issue_table() -> None:
    assert {n: s.param_names for n, s in CATALOG.items()} == TABLE
    assert CATALOG["cubic_stiffness_z"].params[0].unit == "N/m^3"
    assert CATALOG["cubic_stiffness_alpha"].params[0].unit == "N m/rad^3"
    assert CATALOG["cross_stiffness_z_beta"].params[0].unit == "N/rad"
    assert CATALOG["quadratic_damping_z"].params[0].unit == "N s^2/m^2"
    for spec in CATALOG.values():
        for p in spec.params:
            if p.name in UNITS:
                assert p.unit == UNITS[p.name], (spec.name, p.name)
    assert [p.unit for p in CATALOG["sensor_bias"].params] == ["m", "rad", "rad", "rad", "rad", "m"]


@pytest.mark.parametrize("name", list(TABLE))
def test_every_entry_is_documented_and_bounded(name: str) -> None:
    spec = CATALOG[name]
    assert len(spec.meaning) > 20 and "\n" not in spec.meaning
    assert len(spec.signature) > 20
    assert spec.kind in cat.KINDS
    assert spec.visible_in and set(spec.visible_in) <= {"kinematic", "force"}
    for p in spec.params:
        assert p.lower <= p.off <= p.upper and p.lower <= p.typical <= p.upper and p.typical != p.off
        assert p.scale > 0
    assert spec.validate({}) == spec.off_values()
    spec.validate(spec.typical_values())


def test_visibility_and_kinds() -> None:
    assert CATALOG["slider_coulomb_friction"].visible_in == ("force",)
    assert all(s.visible("kinematic") for n, s in CATALOG.items() if n != "slider_coulomb_friction")
    kinds = {n: s.kind for n, s in CATALOG.items()}
    assert {n for n, k in kinds.items() if k == "force"} == {n for n, _ in cat.FORCE_LAYOUT}
    assert {n for n, k in kinds.items() if k == "params"} == {"payload_mass_error", "stiffness_scale"}
    assert {n for n, k in kinds.items() if k == "input"} == {"input_delay", "actuator_lag", "torque_gain_error"}
    assert kinds["sensor_bias"] == "output"


def test_validation_errors_name_effect_parameter_value_and_range() -> None:
    with pytest.raises(EffectError) as err:
        ActiveEffect("pendulum_coulomb_friction", {"torque": -0.1})
    msg = str(err.value)
    for fragment in ("'pendulum_coulomb_friction'", "'torque'", "-0.1", "N m", "[0, 0.5]"):
        assert fragment in msg, msg
    with pytest.raises(EffectError, match=r"'stiffness_scale'.*'scale_beta' = 9.0.*\[0.2, 5\]"):
        ActiveEffect("stiffness_scale", {"scale_beta": 9.0})
    with pytest.raises(EffectError, match=r"unknown parameter\(s\) \['k'\].*allowed \['torque'\]"):
        ActiveEffect("pendulum_coulomb_friction", {"k": 1.0})
    with pytest.raises(EffectError, match=r"unknown.*catalog"):
        ActiveEffect("pendulum_viscous_friction", {})
    with pytest.raises(EffectError, match="must be a number"):
        ActiveEffect("input_delay", {"delay": "10 ms"})
    with pytest.raises(EffectError, match="nan"):
        ActiveEffect("input_delay", {"delay": float("nan")})
    with pytest.raises(EffectError, match="more than once"):
        LabModel(table1(), (ActiveEffect("input_delay", {"delay": 0.01}), ActiveEffect("input_delay", {})))
    light = table1().with_load(0.2)
    with pytest.raises(EffectError, match=r"'payload_mass_error'.*'delta_mass' = -0.5 kg.*load -0.3"):
        LabModel(light, (ActiveEffect("payload_mass_error", {"delta_mass": -0.5}),))
    # missing parameters take their off value
    assert ActiveEffect("stiffness_scale", {"scale_z": 1.1}).values == {
        "scale_z": 1.1,
        "scale_alpha": 1.0,
        "scale_beta": 1.0,
    }


def _random_states(n: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    scale = np.array([3e-3, 0.05, 0.02, 0.1, 1e-3, 0.01, 0.2, 0.05, 0.2, 0.05, 0.1, 0.01])
    return rng.standard_normal((n, 12)) * scale


def test_compiled_forces_equal_their_formulas() -> None:
    values = {
        "pendulum_coulomb_friction": {"torque": 0.013},
        "slider_coulomb_friction": {"force": 2.5},
        "cubic_stiffness_z": {"k3": 3e6},
        "cubic_stiffness_alpha": {"k3": -4e4},
        "cross_stiffness_z_beta": {"k": 37.0},
        "quadratic_damping_z": {"c": 250.0},
    }
    model = LabModel(table1(), tuple(ActiveEffect(n, v) for n, v in values.items()))
    fp = model.force_vector()
    assert fp.shape == (cat.N_FORCE,) and fp[cat.FP_EPS_JOINT] == 0.01 and fp[cat.FP_EPS_SLIDER] == 0.001
    for x in _random_states(50):
        p_mz, dp_mz, alpha, beta = x[0], x[1], x[2], x[4]
        expected = np.array(
            [
                3e6 * p_mz**3 + 37.0 * beta + 250.0 * abs(dp_mz) * dp_mz,
                -4e4 * alpha**3,
                37.0 * p_mz,
                0.013 * math.tanh(x[7] / 0.01),
                0.013 * math.tanh(x[9] / 0.01),
                2.5 * math.tanh(x[11] / 0.001),
            ]
        )
        np.testing.assert_allclose(effect_forces(x, fp, np.empty(6)), expected, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(model.generalized_force(0.0, x, np.zeros(3)), expected, rtol=1e-13, atol=1e-16)
        # each effect alone touches only its rows
    one = LabModel(table1(), (ActiveEffect("cubic_stiffness_alpha", {"k3": 1e4}),))
    f = one.generalized_force(0.0, np.r_[0.0, 0.0, 0.1, np.zeros(9)], np.zeros(3))
    np.testing.assert_allclose(f, [0, 10.0, 0, 0, 0, 0], rtol=1e-14)
    np.testing.assert_array_equal(LabModel(table1()).force_vector()[:6], 0.0)


def test_pendulum_friction_sign_matches_the_physical_model() -> None:
    """Left-hand-side F_eff: the lab model's friction is what the physical Model of it subtracts on the right."""
    model = LabModel(table1(), (ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01}),))
    plant, plain = model.model(), Model(table1())
    for x in _random_states(20, seed=5):
        f = model.generalized_force(0.0, x, np.zeros(3))
        np.testing.assert_allclose(f[3:5], 0.01 * np.tanh(x[[7, 9]] / 0.01), rtol=1e-14)  # sign of the velocity
        dd = plant.rhs(0.0, x, np.zeros(3))[1::2] - plain.rhs(0.0, x, np.zeros(3))[1::2]
        np.testing.assert_allclose(plain.mass_matrix(x[0::2]) @ dd, -f, atol=1e-12)  # opposes the motion


def test_parameter_effects_change_params() -> None:
    base = table1()
    model = LabModel(
        base,
        (
            ActiveEffect("payload_mass_error", {"delta_mass": -0.3}),
            ActiveEffect("stiffness_scale", {"scale_z": 1.2, "scale_alpha": 0.8, "scale_beta": 1.1}),
        ),
    )
    p = model.params()
    assert p.m_s == pytest.approx(base.m_s - 0.3) and p.load_mass == pytest.approx(1.043)
    assert p.I_s[0] == pytest.approx(base.I_s[0] * (base.m_s - 0.3) / base.m_s)
    assert (p.K_z, p.K_a, p.K_b) == pytest.approx((1500.0, 116.0, 781.0))
    assert p.K_za == base.K_za and p.B_z == base.B_z
    assert LabModel(base).params() == base
    assert model.base == base  # the base is untouched


def _zoh_mean(t: np.ndarray, u: np.ndarray, signal, fine: int = 400) -> np.ndarray:
    """Per-sample mean over [t_k, t_k + Ts) of signal(tt) evaluated on a fine grid (midpoint rule)."""
    Ts = t[1] - t[0]
    out = np.empty_like(u)
    for k in range(len(t)):
        tt = t[k] + (np.arange(fine) + 0.5) * Ts / fine
        out[k] = signal(tt).mean()
    return out


def _zoh(t: np.ndarray, u: np.ndarray):
    def f(tt):
        idx = np.clip(np.floor((tt - t[0]) / (t[1] - t[0]) + 1e-9).astype(int), 0, len(t) - 1)
        return np.where(tt < t[0], u[0], u[idx])

    return f


def test_input_delay_is_the_exact_mean_of_the_delayed_zoh_input() -> None:
    t = np.arange(80) * 0.01
    u = np.random.default_rng(1).standard_normal(80)
    np.testing.assert_allclose(delay_series(t, u, 0.03), np.r_[np.full(3, u[0]), u[:-3]], atol=1e-14)
    for d in (0.0137, 0.005, 0.0421):
        expected = _zoh_mean(t, u, lambda tt, d=d: _zoh(t, u)(tt - d))
        np.testing.assert_allclose(delay_series(t, u, d), expected, atol=2e-3 * np.abs(u).max())


def test_actuator_lag_is_the_exact_zoh_response_of_a_first_order_lag() -> None:
    t = np.arange(60) * 0.01
    u = np.random.default_rng(2).standard_normal(60)
    tau = 0.023
    # continuous response of tau y' + y = u(t) to the ZOH input, starting settled at u[0], averaged per sample
    a = np.exp(-0.01 / tau)

    def response(tt):
        y = np.empty_like(tt)
        k = np.clip(np.floor(tt / 0.01 + 1e-12).astype(int), 0, 59)
        y_k = np.empty(61)
        y_k[0] = u[0]
        for i in range(60):
            y_k[i + 1] = a * y_k[i] + (1 - a) * u[i]
        s = tt - t[k]
        y[:] = u[k] + (y_k[k] - u[k]) * np.exp(-s / tau)
        return y

    np.testing.assert_allclose(lag_series(t, u, tau), _zoh_mean(t, u, response, fine=2000), atol=1e-5)
    # and against a brute-force Euler integration of the ODE
    fine = 24000
    dt = 0.6 / fine
    y, ys = u[0], []
    for i in range(fine):
        y += dt / tau * (u[min(int(i * dt / 0.01 + 1e-9), 59)] - y)
        ys.append(y)
    brute = np.array(ys).reshape(60, -1).mean(axis=1)
    np.testing.assert_allclose(lag_series(t, u, tau), brute, atol=2e-3)
    np.testing.assert_array_equal(lag_series(t, u, 0.0), u)


def test_transform_inputs_applies_gain_lag_delay_to_the_right_columns() -> None:
    t = np.arange(50) * 0.01
    rng = np.random.default_rng(4)
    u = rng.standard_normal((50, 3))
    base = table1()
    gain = LabModel(base, (ActiveEffect("torque_gain_error", {"gain": 0.8}),)).transform_inputs(t, u)
    np.testing.assert_allclose(gain[:, :2], 0.8 * u[:, :2])
    np.testing.assert_array_equal(gain[:, 2], u[:, 2])
    lag = LabModel(base, (ActiveEffect("actuator_lag", {"tau": 0.02}),)).transform_inputs(t, u)
    np.testing.assert_allclose(lag[:, 0], lag_series(t, u[:, 0], 0.02))
    np.testing.assert_array_equal(lag[:, 2], u[:, 2])
    delay = LabModel(base, (ActiveEffect("input_delay", {"delay": 0.02}),)).transform_inputs(t, u)
    np.testing.assert_allclose(delay[2:], u[:-2])  # torques and f_s
    both = LabModel(
        base, (ActiveEffect("input_delay", {"delay": 0.01}), ActiveEffect("torque_gain_error", {"gain": 2.0}))
    )
    np.testing.assert_allclose(both.transform_inputs(t, u)[1:, :2], 2.0 * u[:-1, :2])
    np.testing.assert_array_equal(LabModel(base).transform_inputs(t, u), u)
    assert u is not LabModel(base).transform_inputs(t, u)


def test_sensor_bias_adds_to_the_named_channels() -> None:
    model = LabModel(table1(), (ActiveEffect("sensor_bias", {"p_mz": 1e-4, "theta_p2": -2e-3}),))
    outputs = {"p_mz": np.zeros(3), "alpha_m": np.ones(3), "theta_p2": np.full(3, 0.5)}
    out = model.transform_outputs(outputs)
    np.testing.assert_allclose(out["p_mz"], 1e-4)
    np.testing.assert_array_equal(out["alpha_m"], 1.0)
    np.testing.assert_allclose(out["theta_p2"], 0.498)
    assert model.bias() == {"p_mz": 1e-4, "theta_p2": -2e-3}


def test_user_effect_is_declared_passed_explicitly_and_checked() -> None:
    @custom_effect(params=[ParamSpec("k", "N m s^3/rad^3", 0.0, 10.0, 0.0, 0.1)], meaning="cubic joint damping")
    def test_cubic_joint_damping(t, x, u, p):
        f = np.zeros(6)
        f[3], f[4] = p["k"] * x[7] ** 3, p["k"] * x[9] ** 3
        return f

    assert isinstance(test_cubic_joint_damping, CustomEffect)
    assert not hasattr(cat, "register")  # no registry: the decorator only builds the effect
    users = (test_cubic_joint_damping,)
    assert cat.lookup("test_cubic_joint_damping", users).kind == "custom"
    with pytest.raises(EffectError, match=r"unknown; catalog"):  # nothing was registered by the decorator
        cat.lookup("test_cubic_joint_damping")
    with pytest.raises(EffectError, match=r"unknown; catalog.*CustomEffect"):
        ActiveEffect("test_cubic_joint_damping", {"k": 2.0})
    e = ActiveEffect.of("test_cubic_joint_damping", {"k": 2.0}, users)
    assert e.custom is test_cubic_joint_damping and e == test_cubic_joint_damping.activate(k=2.0)
    model = LabModel(table1(), (e, ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})))
    assert model.compiled  # numba compiles this user effect: the replay's kernels run it (model.effects.compiled)
    x = np.zeros(12)
    x[7] = 0.5
    f = model.generalized_force(0.0, x, np.zeros(3))
    assert f[3] == pytest.approx(2.0 * 0.125 + 0.01 * math.tanh(50.0)) and f[4] == 0.0
    with pytest.raises(EffectError, match=r"'test_cubic_joint_damping'.*'k' = 11.0"):
        test_cubic_joint_damping.activate(k=11.0)
    assert model.free_parameters()[0][1].name == "k"
    np.testing.assert_allclose(model.with_vector([3.0, 0.02]).vector(), [3.0, 0.02])
    # an active user effect is found by name in its model, and a CustomEffect can be given directly
    assert model.with_effect("test_cubic_joint_damping", k=4.0).effect("test_cubic_joint_damping").custom is e.custom
    assert LabModel(table1()).with_effect(test_cubic_joint_damping, k=1.0).value("test_cubic_joint_damping", "k") == 1.0

    with pytest.raises(EffectError, match="catalog effect"):
        custom_effect("input_delay")(lambda t, x, u, p: np.zeros(6))
    with pytest.raises(EffectError, match="catalog effect"):
        CustomEffect("input_delay", lambda t, x, u, p: np.zeros(6), ())
    bad = CustomEffect("bad_shape", lambda t, x, u, p: np.zeros(3), ())
    with pytest.raises(EffectError, match=r"shape \(3,\)"):
        LabModel(table1(), (bad.activate(),)).generalized_force(0.0, np.zeros(12), np.zeros(3))


def test_effect_sets_are_independent_values() -> None:
    """Two sets with a user effect of the same name do not interfere: no state is kept between calls."""
    from umm_engine.lab.synth import parse_effect

    def push(gain: float) -> CustomEffect:
        return custom_effect("user_push", params=[ParamSpec("a", "N", 0.0, 10.0, 0.0, 1.0)], meaning=f"push x{gain}")(
            lambda t, x, u, p: np.full(6, gain * p["a"])
        )

    one, two = cat.EffectSet([push(1.0)]), cat.EffectSet([push(2.0)])
    assert one.names == two.names == ("user_push",) and "user_push" in one and len(two) == 1
    assert one.get("user_push") is not two.get("user_push") and one.get("nope") is None
    assert one.lookup("user_push").meaning == "push x1.0" and two.lookup("user_push").meaning == "push x2.0"
    assert cat.EffectSet.of(one) is one and cat.EffectSet.of(list(one)) == one
    for _ in range(2):  # alternate: whichever was used last must not win
        for users, gain in ((one, 1.0), (two, 2.0), (list(one), 1.0)):
            model = LabModel(table1(), (parse_effect("user_push:a=3", users),))
            assert model.generalized_force(0.0, np.zeros(12), np.zeros(3))[0] == pytest.approx(3.0 * gain)
            assert ActiveEffect.of("user_push", {}, users).custom is cat.EffectSet.of(users).get("user_push")
    with pytest.raises(EffectError, match=r"unknown; catalog \[.*\], user effects \['user_push'\]"):
        one.lookup("user_pull")
    with pytest.raises(EffectError, match=r"unknown; catalog \[.*\], user effects \['user_push'\]"):
        parse_effect("user_pull", two)
    with pytest.raises(EffectError, match=r"\['user_push'\] given more than once"):
        cat.EffectSet([*one, *two])
    with pytest.raises(EffectError, match="not a CustomEffect"):
        cat.EffectSet(["user_push"])
    assert parse_effect("pendulum_coulomb_friction", one).custom is None  # catalog names still resolve


def test_for_measurement_applies_load_and_position() -> None:
    from umm_engine.lab.measurement import measurement_from_arrays

    n = 20
    cols = {c: np.zeros(n) for c in ("tau_p1", "tau_p2", "p_s", "p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2")}
    t = np.arange(n) * 0.01
    m = measurement_from_arrays(t, cols, load_mass_kg=0.7, p_mx=-0.1, p_my=0.05)
    model = LabModel.for_measurement(m)
    assert model.params().load_mass == 0.7 and model.params().p_mx == -0.1
    assert np.any(model.K_ext() != 0) and np.all(model.K_ext()[3:] == 0)
    centred = LabModel.for_measurement(measurement_from_arrays(t, cols, p_mx=0.0, p_my=0.0))
    assert centred.params() == table1() and not np.any(centred.K_ext())
    # the physical model of the same plant: the changed parameters, the coupling as its constant stiffness
    plant = model.with_effect("payload_mass_error", delta_mass=0.1).model()
    assert plant.params == model.params().with_load(0.7 + 0.1) and plant.compiled
    np.testing.assert_array_equal(plant.K_ext, model.K_ext())
