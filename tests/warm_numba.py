"""Fill numba's on-disk cache before the test workers start: `python tests/warm_numba.py sim|lab`.

On a fresh clone every compiled kernel is built on first use (the 2 s closed loop of `umm simulate` took 35 s
cold, 2 s warm). Run in parallel test workers and in the servers they start, each process compiled the same
kernels at once; tests/conftest.py runs the two halves here (simulation + live control, model lab) side by
side, once, before the workers start, and every later process loads them from the cache.
"""

from __future__ import annotations

import sys

import numpy as np


def warm_sim() -> None:
    """The closed loop (`simulate`), the live controller (`supervisor`) on the simulated rig, the estimator."""
    from umm_engine.control.design import make_controller
    from umm_engine.control.schedule import build_schedule, operating_points
    from umm_engine.live.jobs import Move
    from umm_engine.live.kalman import EstimatorSettings, KalmanEstimator
    from umm_engine.live.supervisor import Supervisor
    from umm_engine.model import equilibrium
    from umm_engine.model.dynamics import Model
    from umm_engine.model.params import table1
    from umm_engine.sim import scenarios
    from umm_engine.sim.plant import SimPlant
    from umm_engine.sim.settings import SimSettings, SliderDrive
    from umm_engine.sim.simulate import run_closed_loop

    model = Model(table1())
    x, u, q = np.zeros(12), np.zeros(3), np.zeros(6)
    model.rhs(0.0, x, u)
    model.rhs_kinematic(0.0, x, u, 0.0)
    model.mass_matrix(q), model.coriolis(q, q), model.gravity(q), model.energy(x), model.jacobians(x, u)
    sc = scenarios.build("paper-4.1")
    for name in ("open-loop", "mpc-pi"):
        for mode in ("force", "stepper"):
            run_closed_loop(
                sc.plant_model(),
                sc.nominal_model(),
                make_controller(name, sc.nominal_model(), 0.0),
                sc.moves,
                sc.pulses,
                SimSettings(duration=0.2, slider=SliderDrive(mode=mode)),
            )
    ops = operating_points(model, "least-tilt")
    sched = build_schedule("mpc-pi", model, "ours", ops=ops)
    eq = equilibrium.solve(model, 0.0, sched.policy)
    sup, plant = Supervisor(sched, model, 0.0), SimPlant(model, eq.x_r, SimSettings())
    sup.start_job("warm", (Move(0.01, 0.0),), 0.0)
    for k in range(5):
        plant.step(sup.step(k * 0.01, plant.measure().copy()))
    est = KalmanEstimator(model, EstimatorSettings())
    est.reset(0.0, 0.0, 0.0)
    est.update(np.zeros(9))
    est.predict(0.0, 0.0, 0.0)


def warm_lab() -> None:
    """The replay kernels (free run, K-step, observer), the catalog's force and input effects, synthesis."""
    from umm_engine.lab.catalog import ActiveEffect, LabModel
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.replay import Replayer
    from umm_engine.lab.synth import synthesize

    effects = [ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01}), ActiveEffect("actuator_lag", {"tau": 0.02})]
    for mode in ("kinematic", "force"):
        meas, _ = synthesize(effects, Excitation(duration=2.0), seed=1, slider_mode=mode)
        rp = Replayer(meas)
        model = LabModel.for_measurement(meas, effects=tuple(effects))
        rp.run(model)
        rp.run(model, horizon=5)
        rp.run(model, horizon=5, estimator="savgol")


if __name__ == "__main__":
    {"sim": warm_sim, "lab": warm_lab}[sys.argv[1]]()
