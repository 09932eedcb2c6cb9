"""The platform IMU as the rig has it: an accelerometer (ADXL335) and a gyroscope (ENC-03R) at a mounting point.

Kinematics (MODEL.md eqs 1-2, gamma_m = 0): R = Rx(alpha_m) Ry(beta_m); the body rates are
w_b = [dalpha cos(beta), dbeta, dalpha sin(beta)] (eq 2). The accelerometer at r (platform axes, from the
platform's reference point p_m) senses the specific force in platform axes,

    f_b = R' ([0, 0, ddp_mz] - g_w) + dw_b x r + w_b x (w_b x r),   g_w = [0, -g, 0] (Y up),

so a level platform at rest reads [0, +g, 0]. (p_mx, p_my are held by the cable controller: constant.)
Sensor models (noise, constant bias, quantisation, full scale) are frozen dataclasses; corrupting a true value
takes the caller's numpy Generator. Pure: no threads, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G = 9.81  #: m/s^2 (Table 1)


def body_rates(x: np.ndarray) -> np.ndarray:
    """w_b (3,) rad/s from the state x of eq 12 (eq 2)."""
    cb, sb = math.cos(x[4]), math.sin(x[4])
    return np.array([x[3] * cb, x[5], x[3] * sb])


def body_rate_derivative(x: np.ndarray, ddq: np.ndarray) -> np.ndarray:
    """dw_b/dt (3,) rad/s^2 from x and the accelerations ddq (6,) of eq 10."""
    cb, sb = math.cos(x[4]), math.sin(x[4])
    da, db = x[3], x[5]
    return np.array([ddq[1] * cb - da * db * sb, ddq[2], ddq[1] * sb + da * db * cb])


def rotation(alpha: float, beta: float) -> np.ndarray:
    """R = Rx(alpha) Ry(beta) (eq 1, gamma = 0)."""
    ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    Ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    return Rx @ Ry


def specific_force(x: np.ndarray, ddq: np.ndarray, r: np.ndarray, g: float = G) -> np.ndarray:
    """f_b (3,) m/s^2: what an ideal accelerometer at r (platform axes, m) reads (module docstring)."""
    R = rotation(x[2], x[4])
    w = body_rates(x)
    dw = body_rate_derivative(x, ddq)
    r = np.asarray(r, dtype=float)
    return R.T @ np.array([0.0, g, ddq[0]]) + np.cross(dw, r) + np.cross(w, np.cross(w, r))


@dataclass(frozen=True)
class SensorModel:
    """One three-axis sensor: white noise, constant bias, quantisation step and full scale (per axis, SI)."""

    noise_std: tuple[float, float, float]
    bias: tuple[float, float, float]
    resolution: float  #: quantisation step (0: none)
    full_scale: float  #: |reading| saturates here

    def corrupt(self, true: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """true + bias + noise, quantised and clipped (rng None: no noise)."""
        y = np.asarray(true, dtype=float) + np.asarray(self.bias)
        if rng is not None:
            y = y + rng.standard_normal(3) * np.asarray(self.noise_std)
        if self.resolution > 0:
            y = np.round(y / self.resolution) * self.resolution
        return np.clip(y, -self.full_scale, self.full_scale)


#: ADXL335 (+-3 g, 300 ug/sqrt(Hz) on x/y, 350 on z), 50 Hz bandwidth, through a 12-bit ADC: 1.7 mg steps.
ADXL335 = SensorModel(noise_std=(0.02, 0.02, 0.024), bias=(0.03, -0.05, 0.04), resolution=0.0167, full_scale=3.6 * G)
#: ENC-03R (+-300 deg/s, 0.67 mV/(deg/s)) through the same ADC: ~0.03 deg/s steps, 0.05 deg/s rms noise.
ENC03R = SensorModel(
    noise_std=(8.7e-4, 8.7e-4, 8.7e-4), bias=(2e-3, -1.5e-3, 1e-3), resolution=5e-4, full_scale=math.radians(300.0)
)


@dataclass(frozen=True)
class ImuModel:
    """The platform IMU: mounting point r (platform axes, m), accelerometer and gyroscope models."""

    r: tuple[float, float, float] = (0.10, 0.03, 0.05)  #: m, from p_m in platform axes
    accel: SensorModel = ADXL335
    gyro: SensorModel = ENC03R
    g: float = G

    def true(self, x: np.ndarray, ddq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal (specific force m/s^2, body rates rad/s)."""
        return specific_force(x, ddq, np.asarray(self.r), self.g), body_rates(x)

    def measure(self, x: np.ndarray, ddq: np.ndarray, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """(accelerometer, gyro) as read: bias, noise, quantisation, full scale."""
        f, w = self.true(x, ddq)
        return self.accel.corrupt(f, rng), self.gyro.corrupt(w, rng)

    def ideal(self) -> ImuModel:
        """The same mounting without bias, noise or quantisation (for tests and design)."""
        z = (0.0, 0.0, 0.0)
        return ImuModel(
            self.r, SensorModel(z, z, 0.0, self.accel.full_scale), SensorModel(z, z, 0.0, self.gyro.full_scale), self.g
        )


@dataclass(frozen=True)
class EncoderModel:
    """Encoder quantisation of the pendulum angles and the slider (as `synth.py`: 2 pi / 2^17 rad, 10 um)."""

    pendulum_step: float = 2 * math.pi / 2**17  #: rad
    slider_step: float = 1e-5  #: m

    def measure(self, theta_p1: float, theta_p2: float, p_s: float) -> tuple[float, float, float]:
        q = self.pendulum_step
        s = self.slider_step
        return (
            round(theta_p1 / q) * q if q else theta_p1,
            round(theta_p2 / q) * q if q else theta_p2,
            round(p_s / s) * s if s else p_s,
        )
