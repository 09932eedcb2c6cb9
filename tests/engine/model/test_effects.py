"""The one effect model (umm_engine/model/effects/plant.py, transforms.py): the input effects' stream equals their
series, `PlantEffects` checks what it is given and says which kind of effect acts where."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.model.effects.active import ActiveEffect
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.effects.spec import EffectError
from umm_engine.model.effects.transforms import InputTransform, delay_split, lag_coefficients
from umm_engine.model.params import table1

TS = 0.01


def _zoh_inputs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A command record: steps, a ramp and noise on each of the three channels."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    u = np.column_stack(
        [
            np.where(t > 0.2, 0.4, 0.0) + 0.05 * rng.standard_normal(n),
            np.sin(7 * t) + 0.05 * rng.standard_normal(n),
            20.0 * t + rng.standard_normal(n),
        ]
    )
    return t, u


TRANSFORMS = [
    InputTransform(),
    InputTransform(gain=0.7),
    InputTransform(tau=0.02),
    InputTransform(tau=0.003),
    InputTransform(delay=0.013),
    InputTransform(delay=0.03),  # a whole number of samples
    InputTransform(delay=0.004),  # under one sample
    InputTransform(gain=1.3, tau=0.015, delay=0.027),
]


@pytest.mark.parametrize("tr", TRANSFORMS, ids=repr)
def test_the_stream_equals_the_series(tr: InputTransform) -> None:
    t, u = _zoh_inputs(400, seed=1)
    series = tr.series(t, u)
    stream = tr.stream(TS)  # starts settled at the first command, as the series does
    streamed = np.array([stream.step(row) for row in u])
    np.testing.assert_allclose(streamed, series, rtol=0, atol=1e-12)
    out = np.empty(3)
    again = tr.stream(TS)
    for k, row in enumerate(u):
        assert again.step(row, out=out) is out
        np.testing.assert_allclose(out, series[k], rtol=0, atol=1e-12)
    assert tr.identity == np.array_equal(series, u)


@pytest.mark.parametrize("tr", TRANSFORMS[1:], ids=repr)
def test_a_stream_from_rest_is_the_series_of_a_record_that_starts_at_rest(tr: InputTransform) -> None:
    """The rig emulator's start: commands were 0 before the first; the same as the series with zeros before."""
    t, u = _zoh_inputs(300, seed=2)
    pad = 10
    t_pad = np.arange(pad + len(t)) * TS
    series = tr.series(t_pad, np.vstack([np.zeros((pad, 3)), u]))[pad:]
    stream = tr.stream(TS, np.zeros(3))
    np.testing.assert_allclose(np.array([stream.step(row) for row in u]), series, rtol=0, atol=1e-12)


def test_the_transforms_coefficients() -> None:
    a, c = lag_coefficients(0.01, 0.02)
    assert a == pytest.approx(np.exp(-0.5)) and c == pytest.approx(2.0 * (1 - np.exp(-0.5)))
    assert delay_split(0.013, 0.01) == (1, pytest.approx(0.3))
    # a constant command passes every transform unchanged but for the gain on the torques
    stream = InputTransform(gain=2.0, tau=0.05, delay=0.02).stream(TS)
    for _ in range(5):
        np.testing.assert_allclose(stream.step(np.array([1.0, -1.0, 3.0])), [2.0, -2.0, 3.0], rtol=1e-14)
    with pytest.raises(ValueError, match="Ts"):
        InputTransform().stream(0.0)


def test_plant_effects_check_and_sort_what_acts_where() -> None:
    e = PlantEffects(
        (
            ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01}),
            ("actuator_lag", {"tau": 0.01}),
            "sensor_bias",  # all its offsets off
        ),
        stiffness=[[0.0, 5.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]],  # 3x3: on p_mz, alpha_m, beta_m
    )
    assert e.has_forces and not e.has_params and e.per_sample and e.bias() == {}
    assert e.K.shape == (6, 6) and e.K[0, 1] == 5.0 and not np.any(e.K[3:]) and not np.any(e.K[:, 3:])
    assert e.inputs == InputTransform(1.0, 0.01, 0.0)
    assert e.value("input_delay", "delay") == 0.0 and e.value("pendulum_coulomb_friction", "torque") == 0.01
    assert PlantEffects.of(e) is e and PlantEffects.of(None) == PlantEffects()
    assert PlantEffects.of([("cubic_stiffness_z", {"k3": 1e6})]).has_forces
    assert not PlantEffects((ActiveEffect("cubic_stiffness_z", {}),)).has_forces  # active at its off value
    assert PlantEffects(stiffness=np.zeros((6, 6))).stiffness == ()
    x = np.zeros(12)
    x[7] = 1.0
    np.testing.assert_allclose(e.generalized_force(0.0, x, np.zeros(3)), [0, 0, 0, 0.01 * np.tanh(100.0), 0, 0])
    with pytest.raises(EffectError, match="more than once"):
        PlantEffects(("actuator_lag", "actuator_lag"))
    with pytest.raises(EffectError, match="6x6"):
        PlantEffects(stiffness=np.ones((2, 2)))
    # the parameter effects: applied to a base, and left out of what a Model takes
    p = PlantEffects((ActiveEffect("payload_mass_error", {"delta_mass": 0.2}), ("stiffness_scale", {"scale_z": 2.0})))
    assert p.has_params and not p.without_params().active
    base = table1()
    assert p.params(base) == base.with_load(base.load_mass + 0.2).replace(K_z=2.0 * base.K_z)
    with pytest.raises(EffectError, match="delta_mass"):
        PlantEffects((ActiveEffect("payload_mass_error", {"delta_mass": -1.3}),)).params(base.with_load(0.5))


def test_sensor_bias_on_outputs_and_on_the_state() -> None:
    e = PlantEffects((ActiveEffect("sensor_bias", {"alpha_m": 1e-3, "p_s": -2e-4}),))
    x = np.arange(12.0)
    y = e.measure(x)
    assert y is not x and y[2] == 2.0 + 1e-3 and y[10] == 10.0 - 2e-4
    np.testing.assert_array_equal(np.delete(y, [2, 10]), np.delete(x, [2, 10]))
    out = e.transform_outputs({"alpha_m": np.zeros(3), "theta_p1": np.ones(3)})
    np.testing.assert_array_equal(out["alpha_m"], 1e-3) and np.testing.assert_array_equal(out["theta_p1"], 1.0)
    assert PlantEffects().measure(x) is x
