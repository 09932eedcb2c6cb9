"""The IMU model: specific force at the mounting point (gravity's projection included) and body rates (eq 2)."""

from __future__ import annotations

import math

import numpy as np

from umm_engine.model.imu import ADXL335, G, ImuModel, body_rates, rotation, specific_force


def _mount_world(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    return np.array([0.0, 0.0, q[0]]) + rotation(q[1], q[2]) @ r


def test_a_level_platform_at_rest_reads_plus_g_up_and_a_tilt_projects_gravity():
    x = np.zeros(12)
    r = np.array([0.1, 0.03, 0.05])
    assert np.allclose(specific_force(x, np.zeros(6), r), [0.0, G, 0.0])
    x[2] = 0.02  # alpha_m about X
    f = specific_force(x, np.zeros(6), r)
    assert np.allclose(f, [0.0, G * math.cos(0.02), -G * math.sin(0.02)])


def test_specific_force_equals_the_mount_points_acceleration_minus_gravity_in_platform_axes():
    rng = np.random.default_rng(1)
    r = np.array([0.1, 0.03, 0.05])
    for _ in range(5):
        q0 = rng.normal(0, [0.003, 0.05, 0.05, 0.5, 0.5, 0.1])
        dq0 = rng.normal(0, [0.02, 0.5, 0.5, 1.0, 1.0, 0.2])
        ddq = rng.normal(0, [0.5, 5.0, 5.0, 5.0, 5.0, 1.0])
        h = 1e-4

        def q(t, q0=q0, dq0=dq0, ddq=ddq):
            return q0 + dq0 * t + 0.5 * ddq * t * t

        a_world = (_mount_world(q(h), r) - 2 * _mount_world(q(0), r) + _mount_world(q(-h), r)) / h**2
        x = np.empty(12)
        x[0::2], x[1::2] = q0, dq0
        expect = rotation(q0[1], q0[2]).T @ (a_world - np.array([0.0, -G, 0.0]))
        assert np.allclose(specific_force(x, ddq, r), expect, atol=1e-5)


def test_body_rates_are_eq_2():
    x = np.zeros(12)
    x[3], x[4], x[5] = 0.3, 0.1, -0.2
    assert np.allclose(body_rates(x), [0.3 * math.cos(0.1), -0.2, 0.3 * math.sin(0.1)])


def test_sensor_models_add_bias_noise_quantise_and_saturate():
    rng = np.random.default_rng(0)
    f = np.array([0.0, G, 0.0])
    reads = np.array([ADXL335.corrupt(f, rng) for _ in range(4000)])
    assert np.allclose(reads.mean(0), f + np.array(ADXL335.bias), atol=3e-3)
    assert np.allclose(reads.std(0), ADXL335.noise_std, rtol=0.15)
    steps = reads / ADXL335.resolution
    assert np.allclose(steps, np.round(steps))
    assert np.all(ADXL335.corrupt(np.array([100.0, 0, 0]), None)[0] == ADXL335.full_scale)
    ideal = ImuModel().ideal()
    a, w = ideal.measure(np.zeros(12), np.zeros(6), rng)
    assert np.allclose(a, f) and np.allclose(w, 0.0)
