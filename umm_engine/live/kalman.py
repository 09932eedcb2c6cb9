"""State estimation for the rig: a Kalman filter from the IMU, the encoders and the commanded inputs.

The controller needs the 12 states of eq 12; the rig measures theta_p1, theta_p2, p_s (encoders) and the
platform IMU (`imu.py`: specific force and body rates at its mounting point), and commands the pendulum
torques and the stepper *velocity*. The filter:

- predicts with the exact nonlinear model (the compiled RK4 of eq 10) with the slider as a velocity-mode
  stepper (imposed motion, `SliderDrive`), under the torques and the velocity command that acted;
- corrects with a steady-state Kalman gain designed from the linearised model (eq 13) re-written for the
  stepper (inputs tau_p1, tau_p2, v_s_cmd), ZOH-discretised at Ts and augmented with constant accelerometer and
  gyro biases (6 random-walk states), using python-control's `dlqe` at a grid of slider positions (the
  equilibria of the controller's policy, eqs 15-20); the gain is interpolated in the estimated p_s;
- the IMU reading at sample k depends on the input acting at k (the acceleration): y_k = h(x_k, u_{k-1}).

`sim.simulate.stepper_velocity` is the force-to-velocity conversion of the note on eq 11 (MODEL.md): the
velocity that the model's slider would reach over one sample under f_s, V(s)/F(s) = 1/(m_s s + B_s + mu_fs m_s g).
Pure computation: no threads, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import control
import numpy as np
from scipy.linalg import expm

from umm_engine.model import kernels as _k
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import Policy, solve
from umm_engine.model.imu import ImuModel
from umm_engine.sim.settings import SliderDrive

#: Measurement vector of the filter: encoders, then accelerometer xyz, gyro xyz.
MEAS_NAMES = ("theta_p1", "theta_p2", "p_s", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")
N_X, N_B, N_Y = 12, 6, 9


@dataclass(frozen=True)
class EstimatorSettings:
    """Noise model and design grid (SI units; stds per sample unless stated)."""

    Ts: float = 0.01  #: s
    dt: float = 0.001  #: RK4 step of the prediction, s
    slider: SliderDrive = field(default_factory=lambda: SliderDrive(mode="stepper"))
    tau_max: float = 3.0  #: the rig's torque limit, N m (the prediction uses the limited torque)
    imu: ImuModel = field(default_factory=ImuModel)  #: mounting point (its noise figures set R below)
    encoder_std: tuple[float, float, float] = (1.4e-5, 1.4e-5, 2.9e-6)  #: rad, rad, m (quantisation / sqrt 12)
    accel_std: float = 0.021  #: m/s^2
    gyro_std: float = 8.8e-4  #: rad/s
    #: process noise: unmodelled accelerations of p_mz (m/s^2), alpha_m, beta_m (rad/s^2), the pendulums
    #: (rad/s^2) and the slider (m/s^2, the stepper's tracking error)
    accel_noise: tuple[float, ...] = (0.05, 0.05, 0.05, 0.5, 0.5, 0.05)
    accel_bias_walk: float = 2e-4  #: m/s^2 per sample
    gyro_bias_walk: float = 2e-6  #: rad/s per sample
    grid_points: int = 7  #: design points over the travel
    policy: str = "least-tilt"  #: the equilibria the gains are designed at (the controller's policy)


def kinematic_slider_model(
    model: Model, x_r: np.ndarray, u_r: np.ndarray, slider: SliderDrive
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of eq 13 with the slider as a velocity-mode stepper: inputs [tau_p1, tau_p2, v_s_cmd].

    From the force-driven linearisation: the slider row fixes df_s = (a_s - A_11 dx - B_11,tau dtau) / B_11,f
    with a_s = (v_s_cmd - dp_s) / tau_v; substituting it into the other acceleration rows gives the stepper form.
    """
    A, B = model.jacobians(x_r, u_r)
    tv = slider.tau_v
    Ak, Bk = A.copy(), np.zeros((12, 3))
    Bk[:, :2] = B[:, :2]
    row_s = A[11].copy()
    row_s[11] += 1.0 / tv
    for i in range(1, 12, 2):
        if i == 11:
            continue
        w = B[i, 2] / B[11, 2]
        Ak[i] = A[i] - w * row_s
        Bk[i, :2] = B[i, :2] - w * B[11, :2]
        Bk[i, 2] = w / tv
    Ak[11] = 0.0
    Ak[11, 11] = -1.0 / tv
    Bk[11] = (0.0, 0.0, 1.0 / tv)
    return Ak, Bk


class KalmanEstimator:
    """The rig's state estimator (module docstring): `reset`, then per sample `update(y)` and `predict(u)`."""

    def __init__(self, model: Model, settings: EstimatorSettings | None = None) -> None:
        self.model = model
        self.s = settings or EstimatorSettings()
        s = self.s
        self._r = np.asarray(s.imu.r, dtype=float)
        self._n_sub = round(s.Ts / s.dt)
        self._q_ext = np.zeros(6)
        self._u = np.zeros(3)  #: torques that acted over the last period ([2] unused: the stepper imposes p_s)
        self._v = 0.0  #: the stepper command that acted, m/s
        self.x = np.zeros(N_X)
        self.b = np.zeros(N_B)  #: accelerometer xyz, gyro xyz bias estimates
        self.innovation = np.zeros(N_Y)
        travel = model.params.travel
        self.grid = np.linspace(-travel, travel, s.grid_points)
        self.gains = np.stack([self._design(p)[0] for p in self.grid])
        self.poles = [self._design(p)[1] for p in self.grid[[0, len(self.grid) // 2, -1]]]

    # ------------------------------------------------------------------------------------ design
    def measurement(self, x: np.ndarray, u: np.ndarray, v: float) -> np.ndarray:
        """h(x, u): the noise- and bias-free measurement (9,) at x under torques u[:2] and stepper command v."""
        acc = _k.stepper_acceleration(x[11], v, self.s.slider.tau_v, self.s.slider.a_max)
        dx, _ = self.model.rhs_kinematic(0.0, x, np.array([u[0], u[1], 0.0]), acc)
        f, w = self.s.imu.true(x, dx[1::2])
        return np.concatenate(([x[6], x[8], x[10]], f, w))

    def _design(self, p_s_ref: float) -> tuple[np.ndarray, np.ndarray]:
        """Filtered-form gain M (18x9) at the equilibrium for p_s_ref, and the filter's poles."""
        s = self.s
        eq = solve(self.model, float(p_s_ref), Policy(s.policy))
        x_r, u_r = eq.x_r, eq.u_r
        Ac, Bc = kinematic_slider_model(self.model, x_r, u_r, s.slider)
        n = N_X + 3
        big = np.zeros((n, n))
        big[:N_X, :N_X] = Ac * s.Ts
        big[:N_X, N_X:] = Bc * s.Ts
        Ad = expm(big)[:N_X, :N_X]
        C = np.zeros((N_Y, N_X))
        u = np.array([u_r[0], u_r[1], 0.0])
        for j in range(N_X):
            h = 1e-6
            xp, xm = x_r.copy(), x_r.copy()
            xp[j] += h
            xm[j] -= h
            C[:, j] = (self.measurement(xp, u, 0.0) - self.measurement(xm, u, 0.0)) / (2 * h)
        N = N_X + N_B
        A = np.eye(N)
        A[:N_X, :N_X] = Ad
        Ca = np.zeros((N_Y, N))
        Ca[:, :N_X] = C
        Ca[3:, N_X:] = np.eye(N_B)
        G = np.zeros((N, 6 + N_B))
        for i in range(6):  # an acceleration disturbance on q_i over one sample
            G[2 * i, i] = 0.5 * s.Ts**2
            G[2 * i + 1, i] = s.Ts
        G[N_X:, 6:] = np.eye(N_B)
        QN = np.diag([*(a**2 for a in s.accel_noise), *([s.accel_bias_walk**2] * 3), *([s.gyro_bias_walk**2] * 3)])
        RN = np.diag([*(e**2 for e in s.encoder_std), *([s.accel_std**2] * 3), *([s.gyro_std**2] * 3)])
        _, P, E = control.dlqe(A, G, Ca, QN, RN)
        P = np.asarray(P)
        M = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + RN)
        return M, np.asarray(E)

    # ------------------------------------------------------------------------------------ running
    def reset(self, theta_p1: float, theta_p2: float, p_s: float) -> None:
        """Start at rest at the measured encoders with the platform at its equilibrium; biases zero."""
        p = float(np.clip(p_s, -self.model.params.travel, self.model.params.travel))
        eq = solve(self.model, p, Policy(self.s.policy))
        self.x = eq.x_r.copy()
        self.x[6], self.x[8], self.x[10] = theta_p1, theta_p2, p_s
        self.x[1::2] = 0.0
        self.b[:] = 0.0
        self._u[:] = 0.0
        self._v = 0.0

    def gain(self, p_s: float) -> np.ndarray:
        """The filtered-form gain interpolated at p_s."""
        g = self.grid
        if p_s <= g[0]:
            return self.gains[0]
        if p_s >= g[-1]:
            return self.gains[-1]
        i = min(int(np.searchsorted(g, p_s)) - 1, len(g) - 2)
        w = (p_s - g[i]) / (g[i + 1] - g[i])
        return (1 - w) * self.gains[i] + w * self.gains[i + 1]

    def update(self, y: np.ndarray) -> np.ndarray:
        """Correct with measurement y (9,) [theta_p1, theta_p2, p_s, acc xyz, gyro xyz]; returns the estimate."""
        y_hat = self.measurement(self.x, self._u, self._v)
        y_hat[3:] += self.b
        e = np.asarray(y, dtype=float) - y_hat
        self.innovation = e
        dz = self.gain(self.x[10]) @ e
        self.x += dz[:N_X]
        self.b += dz[N_X:]
        return self.x

    def predict(self, tau_p1: float, tau_p2: float, v_s_cmd: float) -> np.ndarray:
        """Advance the estimate one Ts under the commands (limited as the rig limits them)."""
        lim = self.s.tau_max
        self._u[0] = min(max(tau_p1, -lim), lim)
        self._u[1] = min(max(tau_p2, -lim), lim)
        self._v = min(max(v_s_cmd, -self.s.slider.v_max), self.s.slider.v_max)
        d = self.s.slider
        _k.rk4(
            self.x,
            self._u,
            self._q_ext,
            self.model.K_ext,
            _k.SLIDER_KINEMATIC,
            self._v,
            d.tau_v,
            d.a_max,
            self.model.p,
            self.model.k,
            self.s.dt,
            self._n_sub,
        )
        return self.x
