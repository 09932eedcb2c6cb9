"""The steppable simulated rig (umm_engine/sim/plant.py): rest at equilibrium, agreement with the closed-loop simulator
(compiled and Python paths), sensor noise statistics and seeding, and leaving the physical envelope."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.control.design import make_controller
from umm_engine.model import equilibrium as _eq
from umm_engine.model import kernels as K
from umm_engine.model.dynamics import Model
from umm_engine.model.effects.active import ActiveEffect
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.params import table1
from umm_engine.sim.plant import SimPlant
from umm_engine.sim.settings import (
    DEFAULT_NOISE_STD,
    TRAVEL_MARGIN,
    Pulse,
    SimSettings,
    SimulationDiverged,
    SliderDrive,
)
from umm_engine.sim.simulate import run_closed_loop

MOVES = ((0.0, 0.0), (0.3, -0.12), (1.2, 0.08))
PULSES = (Pulse(0.5, 0.05, 0.4, 1), Pulse(1.5, 0.03, -0.3, 2))


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(table1())


@pytest.mark.parametrize("policy", ["least-tilt", "plumb", "paper"])
@pytest.mark.parametrize("p_s_ref", [-0.25, 0.0, 0.15])
@pytest.mark.parametrize("mode", ["force", "stepper"])
def test_equilibrium_with_its_holding_input_stays_at_rest(model: Model, policy: str, p_s_ref: float, mode: str) -> None:
    eq = _eq.solve(model, p_s_ref, policy)
    plant = SimPlant(model, eq.x_r, SimSettings(slider=SliderDrive(mode=mode)))
    for _ in range(500):  # 5 s
        f = plant.step(eq.u_r)
    assert np.max(np.abs(plant.x - eq.x_r)) < 1e-12
    assert plant.t == pytest.approx(5.0, abs=1e-9)
    # In stepper mode (v_s_cmd = 0) the force the rail exerts to hold the slider is the holding force.
    assert f == pytest.approx(eq.u_r[2], abs=1e-10)
    np.testing.assert_array_equal(plant.measure(), plant.x)  # noise off: the sensors see the state


def test_a_displaced_plant_moves(model: Model) -> None:
    """Control for the rest test: off equilibrium (or with the wrong input) the plant does not stay put."""
    eq = _eq.solve(model, 0.1, "least-tilt")
    x0 = eq.x_r.copy()
    x0[0] += 1e-3  # 1 mm of out-of-plane displacement
    plant = SimPlant(model, x0)
    for _ in range(20):
        plant.step(eq.u_r)
    assert np.max(np.abs(plant.x - eq.x_r)) > 1e-4
    plant = SimPlant(model, eq.x_r)
    plant.step(eq.u_r + np.array([0.1, 0.0, 0.0]))
    assert abs(plant.x[7]) > 1e-4  # a pendulum torque spins the pendulum


@pytest.mark.parametrize("controller", ["mpc-i", "open-loop"])
@pytest.mark.parametrize("mode", ["force", "stepper"])
def test_plant_replays_the_compiled_closed_loop_exactly(model: Model, controller: str, mode: str) -> None:
    settings = SimSettings(duration=2.0, slider=SliderDrive(mode=mode))
    run = run_closed_loop(model, model, make_controller(controller, model, 0.0), MOVES, PULSES, settings)
    assert run.meta["compiled"]
    plant = SimPlant(model, run.x[0], settings)
    for s in range(len(run.t)):
        np.testing.assert_allclose(plant.x, run.x[s], rtol=0, atol=1e-12, err_msg=f"sample {s}")
        # The acting input split back into command and disturbance, as the live loop passes them.
        u = run.u[s].copy()
        u[:2] -= run.tau_d[s]
        f = plant.step(u, run.tau_d[s, 0], run.tau_d[s, 1], 0.0 if mode == "force" else run.v_s_cmd[s])
        assert f == pytest.approx(run.u[s, 2], abs=1e-10)
    # The last step against the kernel called directly with the same substeps.
    x = run.x[-1].copy()
    K.rk4(
        x,
        run.u[-1].copy(),
        np.zeros(6),
        model.K_ext,
        0 if mode == "force" else 1,
        0.0 if mode == "force" else run.v_s_cmd[-1],
        settings.slider.tau_v,
        settings.slider.a_max,
        model.p,
        model.k,
        settings.dt,
        settings.substeps,
    )
    np.testing.assert_allclose(plant.x, x, rtol=0, atol=1e-12)


def test_plant_matches_the_kernel_on_a_multisine(model: Model) -> None:
    """An arbitrary bounded input sequence (no controller): SimPlant == rk4 with Ts/dt substeps per sample."""
    settings = SimSettings()
    eq = _eq.solve(model, -0.05, "least-tilt")
    plant = SimPlant(model, eq.x_r, settings)
    x = eq.x_r.copy()
    t = np.arange(200) * settings.Ts
    U = eq.u_r + np.column_stack([0.2 * np.sin(7 * t), 0.15 * np.sin(11 * t + 1), 2.0 * np.sin(3 * t)])
    for u in U:
        plant.step(u)
        K.rk4(
            x, u.copy(), np.zeros(6), model.K_ext, 0, 0.0, 0.01, 5.0, model.p, model.k, settings.dt, settings.substeps
        )
    np.testing.assert_allclose(plant.x, x, rtol=0, atol=1e-12)
    assert np.max(np.abs(plant.x - eq.x_r)) > 1e-3  # it did move


def test_stiffness_effects_stay_on_the_compiled_path(model: Model) -> None:
    K6 = np.zeros((6, 6))
    K6[0, 0] = 200.0
    stiff = Model(table1(), effects=PlantEffects(stiffness=K6))
    assert stiff.compiled
    settings = SimSettings(duration=1.0)
    run = run_closed_loop(stiff, stiff, make_controller("lqr-i", stiff, 0.0), MOVES, PULSES, settings)
    plant = SimPlant(stiff, run.x[0], settings)
    for s in range(len(run.t)):
        plant.step(run.u[s])
    x_end = run.x[-1].copy()
    K.rk4(x_end, run.u[-1].copy(), np.zeros(6), stiff.K_ext, 0, 0.0, 0.01, 5.0, stiff.p, stiff.k, 0.001, 10)
    np.testing.assert_allclose(plant.x, x_end, rtol=0, atol=1e-12)


def test_non_compiled_effect_takes_the_python_path_and_agrees_with_the_generic_loop(model: Model) -> None:
    friction = Model(table1(), effects=(ActiveEffect("pendulum_coulomb_friction", {"torque": 0.02}),))
    assert not friction.compiled
    settings = SimSettings(duration=1.0)
    run = run_closed_loop(friction, friction, make_controller("mpc-i", friction, 0.0), MOVES, PULSES, settings)
    assert not run.meta["compiled"]
    plant = SimPlant(friction, run.x[0], settings)
    frictionless = SimPlant(model, run.x[0], settings)
    for s in range(len(run.t)):
        np.testing.assert_allclose(plant.x, run.x[s], rtol=0, atol=1e-12, err_msg=f"sample {s}")
        u = run.u[s].copy()
        u[:2] -= run.tau_d[s]
        f = plant.step(u, run.tau_d[s, 0], run.tau_d[s, 1])
        frictionless.step(run.u[s])
        assert f == pytest.approx(run.u[s, 2], abs=1e-12)
    # The friction torque (0.02 N m) really acted: the same inputs give a different pendulum motion without it.
    assert np.max(np.abs(frictionless.x[[6, 7, 8, 9]] - plant.x[[6, 7, 8, 9]])) > 1e-4


@pytest.mark.parametrize("mode", ["force", "stepper"])
def test_input_and_sensor_effects_act_sample_by_sample_as_in_the_generic_loop(mode: str) -> None:
    """The plant's input effects (gain, lag, delay) stream the held command, its sensor bias shows in measure()."""
    effects = (
        ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01}),
        ActiveEffect("torque_gain_error", {"gain": 0.85}),
        ActiveEffect("actuator_lag", {"tau": 0.02}),
        ActiveEffect("input_delay", {"delay": 0.015}),
    )
    plant_model = Model(table1(), effects)
    nominal = Model(table1())
    settings = SimSettings(duration=1.0, slider=SliderDrive(mode=mode))
    run = run_closed_loop(plant_model, nominal, make_controller("mpc-i", nominal, 0.0), MOVES, PULSES, settings)
    assert not run.meta["compiled"]
    plant = SimPlant(plant_model, run.x[0], settings)
    for s in range(len(run.t)):
        np.testing.assert_allclose(plant.x, run.x[s], rtol=0, atol=1e-12, err_msg=f"sample {s}")
        u = run.u[s].copy()
        u[:2] -= run.tau_d[s]
        f = plant.step(u, run.tau_d[s, 0], run.tau_d[s, 1], v_s_cmd=0.0 if mode == "force" else run.v_s_cmd[s])
        if mode == "stepper":  # the drive force that acted (force mode records the commanded f_s)
            assert f == pytest.approx(run.u[s, 2], abs=1e-12)
    plain = run_closed_loop(nominal, nominal, make_controller("mpc-i", nominal, 0.0), MOVES, PULSES, settings)
    assert np.max(np.abs(plain.x[:, 6] - run.x[:, 6])) > 1e-3  # the effects act
    biased = SimPlant(Model(table1(), (ActiveEffect("sensor_bias", {"theta_p2": 1e-3}),)), run.x[0], settings)
    np.testing.assert_allclose(biased.measure() - run.x[0], [0] * 8 + [1e-3] + [0] * 3, rtol=0, atol=1e-15)
    assert biased.model.compiled and biased.model.effects.per_sample


def test_noise_has_the_configured_std_and_is_reproducible(model: Model) -> None:
    eq = _eq.solve(model, 0.1, "least-tilt")
    scale, n = 2.5, 4000
    std = np.asarray(DEFAULT_NOISE_STD) * scale
    plant = SimPlant(model, eq.x_r, SimSettings(noise_scale=scale, seed=11))
    M = np.array([plant.measure().copy() for _ in range(n)])
    err = M - eq.x_r
    # Sample std within 10 % (about 9 standard errors at n = 4000), mean within 5 standard errors.
    np.testing.assert_allclose(err.std(axis=0), std, rtol=0.1)
    assert np.all(np.abs(err.mean(axis=0)) < 5 * std / np.sqrt(n))
    # Independent across channels and samples (no channel copies another, no sample repeats).
    C = np.corrcoef(err.T)
    assert np.max(np.abs(C - np.eye(12))) < 0.1
    assert np.max(np.abs(np.corrcoef(err[:-1, 0], err[1:, 0])[0, 1])) < 0.1
    np.testing.assert_array_equal(plant.x, eq.x_r)  # measuring does not disturb the state
    # Same seed: the same noise; another seed: other noise.
    again = SimPlant(model, eq.x_r, SimSettings(noise_scale=scale, seed=11))
    np.testing.assert_array_equal(np.array([again.measure().copy() for _ in range(n)]), M)
    other = SimPlant(model, eq.x_r, SimSettings(noise_scale=scale, seed=12))
    assert not np.allclose(other.measure(), M[0])


def test_noisy_closed_loop_through_the_plant_reproduces_the_simulator(model: Model) -> None:
    """The same controller closed through SimPlant.measure()/step() gives run_closed_loop's noisy run: the noise
    stream of a seed is the simulator's, sample by sample."""
    settings = SimSettings(duration=2.0, noise_scale=1.0, seed=5)
    run = run_closed_loop(model, model, make_controller("mpc-i", model, 0.0), ((0.0, 0.05),), (), settings)
    ctrl = make_controller("mpc-i", model, 0.05)
    plant = SimPlant(model, run.x[0], settings)
    for s in range(len(run.t)):
        np.testing.assert_allclose(plant.x, run.x[s], rtol=0, atol=1e-11, err_msg=f"sample {s}")
        plant.step(ctrl.step(plant.measure()))
    quiet = run_closed_loop(
        model, model, make_controller("mpc-i", model, 0.0), ((0.0, 0.05),), (), SimSettings(duration=2.0)
    )
    assert np.max(np.abs(quiet.x - run.x)) > 1e-6  # the noise did change the run


def test_noise_does_not_enter_the_dynamics(model: Model) -> None:
    eq = _eq.solve(model, 0.0, "least-tilt")
    noisy = SimPlant(model, eq.x_r, SimSettings(noise_scale=3.0, seed=1))
    clean = SimPlant(model, eq.x_r)
    for k in range(100):
        u = eq.u_r + np.array([0.05 * np.sin(0.1 * k), 0.0, 1.0])
        noisy.measure()
        noisy.step(u)
        clean.step(u)
    np.testing.assert_array_equal(noisy.x, clean.x)


def test_leaving_the_travel_raises(model: Model) -> None:
    eq = _eq.solve(model, 0.28, "least-tilt")
    plant = SimPlant(model, eq.x_r)
    push = eq.u_r + np.array([0.0, 0.0, 8.0])
    with pytest.raises(SimulationDiverged, match="travel"):
        for _ in range(1000):
            plant.step(push)
    assert abs(plant.x[10]) > model.params.travel + TRAVEL_MARGIN
    assert abs(plant.x[10]) < model.params.travel + TRAVEL_MARGIN + 0.01  # stopped at the first sample past it
    eq = _eq.solve(model, -0.28, "least-tilt")
    plant = SimPlant(model, eq.x_r, SimSettings(slider=SliderDrive(mode="stepper")))
    with pytest.raises(SimulationDiverged, match="travel"):
        for _ in range(1000):
            plant.step(eq.u_r, v_s_cmd=-0.3)


def test_non_finite_state_raises(model: Model) -> None:
    eq = _eq.solve(model, 0.0, "least-tilt")
    plant = SimPlant(model, eq.x_r)
    with pytest.raises(SimulationDiverged, match="non-finite"):
        plant.step(np.array([np.nan, 0.0, 0.0]))


@pytest.mark.parametrize("x0", [np.zeros(11), np.zeros((12, 1)), np.full(12, np.nan)])
def test_bad_initial_state_is_refused(model: Model, x0: np.ndarray) -> None:
    with pytest.raises(ValueError, match="x0"):
        SimPlant(model, x0)
