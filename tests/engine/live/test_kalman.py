"""The Kalman estimator (dlqe on the linearised stepper model, nonlinear prediction): estimated vs true states.

The rig is the bridge's emulator in-process (the IMU at its mounting point with bias, noise and quantisation,
encoders quantised, the stepper in velocity mode), under the live controller fed by the estimate. Bounds,
stated here and in the README: after 1 s of convergence, over a pick-and-place job,
RMS error p_mz <= 0.5 mm (max 1.5 mm), alpha_m <= 5e-4 rad (0.03 deg), beta_m <= 5e-5 rad,
dp_mz <= 2.5 mm/s, dalpha_m <= 2e-3 rad/s, dbeta_m <= 1.5e-3 rad/s; the IMU biases recovered to 0.015 m/s^2
and 5e-4 rad/s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware_bridge.emulator import RigEmulator
from umm_engine.control.presets import get_preset
from umm_engine.control.schedule import build_schedule
from umm_engine.live.jobs import Move
from umm_engine.live.kalman import KalmanEstimator, kinematic_slider_model
from umm_engine.live.supervisor import Supervisor
from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import solve
from umm_engine.model.params import table1
from umm_engine.sim.settings import SliderDrive, stepper_velocity

MODEL = Model(table1())


def test_the_stepper_form_of_the_linearisation_matches_the_kinematic_model():
    eq = solve(MODEL, 0.1, "least-tilt")
    slider = SliderDrive(mode="stepper")
    A, B = kinematic_slider_model(MODEL, eq.x_r, eq.u_r, slider)
    u = np.array([eq.u_r[0], eq.u_r[1], 0.0])

    def f(x, v):
        acc = _k.stepper_acceleration(x[11], v, slider.tau_v, 1e9)
        return MODEL.rhs_kinematic(0.0, x, np.array([u[0], u[1], 0.0]), acc)[0]

    h = 1e-6
    for j in (0, 2, 4, 6, 7, 11):
        xp, xm = eq.x_r.copy(), eq.x_r.copy()
        xp[j] += h
        xm[j] -= h
        assert np.allclose((f(xp, 0.0) - f(xm, 0.0)) / (2 * h), A[:, j], atol=1e-4 * (1 + np.abs(A[:, j]).max()))
    assert np.allclose((f(eq.x_r, h) - f(eq.x_r, -h)) / (2 * h), B[:, 2], atol=1e-3)


@pytest.fixture(scope="module")
def closed_loop():
    pre = get_preset("mpc-pi", "ours")
    sch = build_schedule("mpc-pi", MODEL, pre, pre.policy)
    est = KalmanEstimator(MODEL)
    emu = RigEmulator(np.zeros(12))
    sup = Supervisor(sch, MODEL, 0.0)
    f = emu.sample()
    est.reset(f.theta_p1, f.theta_p2, f.p_s)
    n = 1100
    X, XH = np.zeros((n, 12)), np.zeros((n, 12))
    for k in range(n):
        t = k * 0.01
        if k == 100:
            sup.start_job("j", (Move(0.2, 0.5), Move(-0.1, 0.5)), t)
        f = emu.sample(k)
        xh = est.update(np.array([f.theta_p1, f.theta_p2, f.p_s, *f.acc, *f.gyro])).copy()
        X[k], XH[k] = emu.x, xh
        u = sup.step(t, xh).copy()
        v = stepper_velocity(u[2], xh[11], MODEL, 0.01, 0.3)
        emu.advance(u[0], u[1], v)
        est.predict(u[0], u[1], v)
        sup.pop_events()
    return X, XH, est, emu


@pytest.mark.parametrize(
    "i,name,rms,peak",
    [
        (0, "p_mz", 5e-4, 1.5e-3),
        (1, "dp_mz", 2.5e-3, 8e-3),
        (2, "alpha_m", 5e-4, 1.5e-3),
        (3, "dalpha_m", 2e-3, 7e-3),
        (4, "beta_m", 5e-5, 2e-4),
        (5, "dbeta_m", 1.5e-3, 5e-3),
        (6, "theta_p1", 1e-4, 3e-4),
        (10, "p_s", 2e-5, 5e-5),
    ],
)
def test_estimated_states_are_within_the_stated_bounds_of_the_true_ones(closed_loop, i, name, rms, peak):
    X, XH, _, _ = closed_loop
    e = (XH - X)[100:, i]
    assert math.sqrt(np.mean(e**2)) <= rms, name
    assert np.max(np.abs(e)) <= peak, name
    assert np.std(X[100:, i]) > 3 * math.sqrt(np.mean(e**2)) or i in (4, 5)  # beta_m is barely excited here


def test_the_imu_biases_are_recovered(closed_loop):
    _, _, est, emu = closed_loop
    assert np.allclose(est.b[:3], emu.s.imu.accel.bias, atol=0.015)
    assert np.allclose(est.b[3:], emu.s.imu.gyro.bias, atol=5e-4)


def test_the_filter_is_stable_at_every_design_point():
    est = KalmanEstimator(MODEL)
    assert all(np.max(np.abs(E)) < 1.0 for E in est.poles)
