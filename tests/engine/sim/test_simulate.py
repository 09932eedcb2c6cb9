"""Closed-loop simulator: compiled vs reference path, paper-4.1 results, robustness, CSV re-simulation."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.control.design import make_controller
from umm_engine.control.presets import Reading
from umm_engine.model import kernels as K
from umm_engine.model.dynamics import Model
from umm_engine.model.effects.active import ActiveEffect
from umm_engine.sim import scenarios
from umm_engine.sim.metrics import compute_metrics
from umm_engine.sim.run import CSV_COLUMNS, read_csv_columns
from umm_engine.sim.settings import Pulse, SimSettings, SimulationDiverged, SliderDrive
from umm_engine.sim.simulate import disturbance_table, run_closed_loop

CONTROLLERS = ("open-loop", "mpc-i", "mpc-pi", "lqr-i")


def _run(scenario_name: str, controller: str, preset: str = "ours", **settings) -> object:
    sc = scenarios.build(scenario_name)
    nominal = sc.nominal_model()
    ctrl = make_controller(controller, nominal, sc.moves[0][1], preset=preset)
    return run_closed_loop(
        sc.plant_model(),
        nominal,
        ctrl,
        sc.moves,
        sc.pulses,
        SimSettings(duration=settings.pop("duration", sc.duration), **settings),
    )


@pytest.fixture(scope="module")
def paper41() -> dict[str, object]:
    return {name: _run("paper-4.1", name) for name in CONTROLLERS}


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("mode", ["force", "stepper"])
def test_compiled_and_reference_paths_agree(controller: str, mode: str) -> None:
    sc = scenarios.build("paper-4.1")
    model = sc.nominal_model()
    settings = SimSettings(duration=3.0, slider=SliderDrive(mode=mode))
    runs = []
    for fast in (True, False):
        ctrl = make_controller(controller, model, 0.0)
        runs.append(run_closed_loop(model, model, ctrl, sc.moves, (Pulse(1.0, 0.05, 0.5, 1),), settings, fast=fast))
    assert runs[0].meta["compiled"] and not runs[1].meta["compiled"]
    for name in ("x", "u", "u_cmd", "ref"):
        np.testing.assert_allclose(getattr(runs[0], name), getattr(runs[1], name), rtol=1e-9, atol=1e-11)


def test_paper_41_controllers_settle_faster_than_open_loop(paper41) -> None:
    # Up to the first disturbance pulse (4 s): the step response itself.
    metrics = {name: compute_metrics(run, until=3.9) for name, run in paper41.items()}
    open_settle = _p_mz_settling(metrics["open-loop"])
    for name in ("mpc-i", "mpc-pi"):
        assert _p_mz_settling(metrics[name]) < open_settle, (name, _p_mz_settling(metrics[name]), open_settle)
        assert abs(paper41[name].x[-1, 10] + 0.15) < 1e-3, (name, paper41[name].x[-1, 10])


def _p_mz_settling(metrics: dict) -> float:
    """Settling time of p_mz after the step (None = not settled within the run -> infinity)."""
    value = metrics["moves"][-1]["settling_time"]["p_mz"]
    return float("inf") if value is None else float(value)


def test_paper_41_open_loop_vibrates_visibly(paper41) -> None:
    # The paper: the p_mz oscillation is clearly visible in open loop and damped by the controllers.
    def late_rms(run, t0=1.5, t1=4.0):
        on = (run.t >= t0) & (run.t < t1)
        return float(np.sqrt(np.mean((run.x[on, 0] - run.x[-1, 0]) ** 2)))

    assert late_rms(paper41["open-loop"]) > 3 * late_rms(paper41["mpc-i"])
    assert late_rms(paper41["open-loop"]) > 3 * late_rms(paper41["mpc-pi"])


@pytest.mark.parametrize("name", [n for n in scenarios.names() if n.startswith("paper-4.3")])
@pytest.mark.parametrize("controller", ["mpc-i", "mpc-pi"])
def test_robustness_scenarios_stay_stable(name: str, controller: str) -> None:
    run = _run(name, controller)
    tail = run.t > run.t[-1] - 1.0
    assert abs(run.x[-1, 10] + 0.15) < 2e-3
    assert np.max(np.abs(run.x[tail, 0] - run.x[-1, 0])) < 2e-4  # p_mz vibration has died out
    assert np.max(np.abs(run.x[tail, 1])) < 5e-3  # and the platform is at rest


def test_rk4_step_is_converged() -> None:
    coarse = _run("paper-4.1", "mpc-i", duration=3.0)
    fine = _run("paper-4.1", "mpc-i", duration=3.0, dt=0.0005)
    np.testing.assert_allclose(coarse.x, fine.x, atol=1e-7)


def test_run_csv_has_the_columns_and_resimulates() -> None:
    run = _run("paper-4.1", "mpc-pi", duration=3.0)
    cols = read_csv_columns(run.to_csv())
    assert tuple(cols)[: len(CSV_COLUMNS)] == CSV_COLUMNS
    assert len(cols["t"]) == 300 and np.allclose(np.diff(cols["t"]), 0.01)
    # Anyone can re-simulate the run from its CSV: integrate the recorded inputs open loop.
    model = scenarios.build("paper-4.1").plant_model()
    x = np.array([cols[n][0] for n in CSV_COLUMNS[1:13]])
    for i in range(len(cols["t"]) - 1):
        u = np.array([cols["tau_p1"][i], cols["tau_p2"][i], cols["f_s"][i]])
        K.rk4(x, u, np.zeros(6), model.K_ext, K.SLIDER_FORCE, 0.0, 1.0, 1.0, model.p, model.k, 0.001, 10)
    recorded = np.array([cols[n][-1] for n in CSV_COLUMNS[1:13]])
    np.testing.assert_allclose(x, recorded, atol=1e-6)


def test_stepper_slider_respects_speed_limit_and_arrives() -> None:
    run = _run("paper-4.1", "mpc-i", slider=SliderDrive(mode="stepper", v_max=0.3))
    assert np.nanmax(np.abs(run.v_s_cmd)) <= 0.3 + 1e-12
    assert np.max(np.abs(run.x[:, 11])) <= 0.3 + 1e-3
    assert abs(run.x[-1, 10] + 0.15) < 1e-3


def test_noise_is_seeded() -> None:
    a = _run("paper-4.1", "mpc-i", duration=1.0, noise_scale=1.0, seed=3)
    b = _run("paper-4.1", "mpc-i", duration=1.0, noise_scale=1.0, seed=3)
    c = _run("paper-4.1", "mpc-i", duration=1.0, noise_scale=1.0, seed=4)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)


def test_effects_run_on_the_reference_path() -> None:
    sc = scenarios.build("paper-4.1")
    nominal = sc.nominal_model()
    plant = Model(sc.plant, (ActiveEffect("pendulum_coulomb_friction", {"torque": 0.05}),))
    assert not plant.compiled
    run = run_closed_loop(
        plant, nominal, make_controller("mpc-i", nominal, 0.0), sc.moves, sc.pulses, SimSettings(duration=2.0)
    )
    assert not run.meta["compiled"]
    with pytest.raises(ValueError, match="fast=True"):
        run_closed_loop(
            plant, nominal, make_controller("mpc-i", nominal, 0.0), sc.moves, (), SimSettings(duration=0.1), fast=True
        )
    # input and sensor effects act per sample: the compiled loop does not take them
    for effect in (ActiveEffect("actuator_lag", {"tau": 0.01}), ActiveEffect("sensor_bias", {"p_s": 1e-4})):
        per_sample = Model(sc.plant, (effect,))
        assert per_sample.compiled  # its dynamics are
        run = run_closed_loop(
            per_sample, nominal, make_controller("mpc-i", nominal, 0.0), sc.moves, (), SimSettings(duration=0.1)
        )
        assert not run.meta["compiled"]
        with pytest.raises(ValueError, match="fast=True"):
            run_closed_loop(
                per_sample, nominal, make_controller("mpc-i", nominal, 0.0), sc.moves, (), SimSettings(0.1), fast=True
            )


def test_disturbance_pulses_are_held_per_sample() -> None:
    d = disturbance_table((Pulse(0.5, 0.05, 0.4, 2),), 100, 0.01)
    assert np.count_nonzero(d[:, 1]) == 5 and np.all(d[:, 0] == 0) and d[50, 1] == 0.4


def test_unstable_forced_gains_report_divergence() -> None:
    from umm_engine.control.law import UnstableGainError

    sc = scenarios.build("paper-4.1")
    model = sc.nominal_model()
    literal = Reading(integrator="sum", terminal="Q")  # Table 2 read literally: unstable (docs/CONTROLLERS.md)
    with pytest.raises(UnstableGainError, match="spectral radius"):
        make_controller("mpc-i", model, 0.0, preset="paper-sim", reading=literal)
    ctrl = make_controller("mpc-i", model, 0.0, preset="paper-sim", reading=literal, force=True)
    assert not ctrl.stable
    with pytest.raises(SimulationDiverged, match="travel"):
        run_closed_loop(model, model, ctrl, sc.moves, (), SimSettings(duration=60.0))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"dt": 0.002}, "dt"),
        ({"Ts": 0.0105}, "Ts"),
        ({"duration": -1.0}, "duration"),
        ({"noise_scale": -1.0}, "noise_scale"),
    ],
)
def test_bad_settings_are_refused(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SimSettings(**kwargs)


def test_bad_slider_mode_and_scenario_are_refused() -> None:
    with pytest.raises(ValueError, match="slider mode"):
        SliderDrive(mode="hydraulic")
    with pytest.raises(ValueError, match="allowed"):
        scenarios.build("paper-9.9")
    with pytest.raises(ValueError, match="pendulum"):
        Pulse(0.0, 0.1, 1.0, 3)


def test_the_stepper_command_is_the_velocity_the_force_driven_slider_reaches_in_one_sample() -> None:
    """stepper_velocity against an independent integration of m_s dv/dt = f_s - c v over Ts (eq 11 note)."""
    from scipy.integrate import solve_ivp

    from umm_engine.model.params import table1
    from umm_engine.sim.settings import stepper_velocity

    model = Model(table1())
    m, c, Ts = model.params.m_s, model.params.slider_drag, 0.01
    for f_s, v0 in ((2.0, 0.0), (-3.5, 0.12), (0.4, -0.05)):
        sol = solve_ivp(lambda t, v, f=f_s: [(f - c * v[0]) / m], (0.0, Ts), [v0], rtol=1e-12, atol=1e-14)
        assert stepper_velocity(f_s, v0, model, Ts, 10.0) == pytest.approx(sol.y[0, -1], abs=1e-10)
    assert stepper_velocity(1e6, 0.0, model, Ts, 0.3) == 0.3 and stepper_velocity(-1e6, 0.0, model, Ts, 0.3) == -0.3


def test_mpc_c_solves_its_qp_on_the_papers_step_and_holds_a_binding_pendulum_bound() -> None:
    """The step scenarios run mpc-c's QP each sample (the Python path): a 10 deg pendulum bound that binds (with
    the preset's 60 deg the pendulums swing far past it) holds within its soft tolerance."""
    import math

    from umm_engine.control.presets import get_preset
    from umm_engine.control.tuning import apply_tuning
    from umm_engine.sim import scenarios

    sc = scenarios.build("paper-4.1")
    model = sc.nominal_model()
    tight = apply_tuning(get_preset("mpc-c", "ours"), {"theta_max_deg": 10.0})
    settings = SimSettings(duration=4.0)
    ctrl = make_controller("mpc-c", model, 0.0, preset=tight)
    assert ctrl.constrained
    with pytest.raises(ValueError, match="QP"):
        run_closed_loop(model, model, ctrl, sc.moves, (), settings, fast=True)
    run = run_closed_loop(model, model, ctrl, sc.moves, (), settings)
    assert run.meta["compiled"] is False
    theta = np.degrees(np.abs(run.x[:, [6, 8]])).max()
    assert theta <= 10.0 * 1.05, theta
    assert np.all(run.u <= run.u_max + 1e-9) and np.all(run.u >= run.u_min - 1e-9)
    # with the preset's 60 deg bound the pendulums swing further: the 10 deg bound was binding
    loose = make_controller("mpc-c", model, 0.0, preset=get_preset("mpc-c", "ours"))
    theta_loose = np.degrees(np.abs(run_closed_loop(model, model, loose, sc.moves, (), settings).x[:, [6, 8]])).max()
    assert theta_loose > 1.5 * theta, (theta_loose, theta)
    assert math.isfinite(theta_loose)
