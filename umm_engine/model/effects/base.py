"""Physical effects that extend the core model of eq 10 without editing it.

An effect may add generalised forces to the right-hand side, transform the commanded input into the
input that acts (actuator effects) and transform the true state into what a sensor reports. The model
lab builds its catalog on this interface; `Model(params, effects=(...))` composes them in order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.model.params import Params


@dataclass(frozen=True)
class Effect:
    """Base effect: contributes nothing. Subclasses override what they change."""

    #: Short identifier used in reports, CSV metadata and the model lab's catalog.
    name = "none"

    #: True for effects that only contribute `stiffness()`; the compiled fast path covers those.
    stiffness_only = False

    def generalized_force(self, t: float, x: np.ndarray, u: np.ndarray, params: Params) -> np.ndarray | None:
        """Extra generalised force (6,) added to the right-hand side of eq 10, or None."""
        return None

    def stiffness(self, params: Params) -> np.ndarray | None:
        """A constant linear stiffness K (6x6) adding -K q to the right-hand side (compiled), or None."""
        return None

    def transform_input(self, t: float, u: np.ndarray) -> np.ndarray:
        """Input that acts on the plant, given the commanded input u = [tau_p1, tau_p2, f_s]."""
        return u

    def transform_output(self, t: float, x: np.ndarray) -> np.ndarray:
        """State as a sensor reports it, given the true state x."""
        return x


@dataclass(frozen=True)
class ExtraStiffness(Effect):
    """A constant extra stiffness on the generalised coordinates, e.g. off-centre cable couplings."""

    matrix: tuple[tuple[float, ...], ...] = ((0.0,) * 6,) * 6  #: 6x6, SI units of F_K
    name = "extra_stiffness"
    stiffness_only = True

    def stiffness(self, params: Params) -> np.ndarray:
        K = np.asarray(self.matrix, dtype=float)
        if K.shape != (6, 6):
            raise ValueError(f"matrix: shape {K.shape}, must be 6x6")
        return K


@dataclass(frozen=True)
class PendulumCoulombFriction(Effect):
    """Dry friction in both pendulum joints, smooth sign: -torque tanh(dtheta / omega_s)."""

    torque: float = 0.01  #: friction torque, N m
    omega_s: float = 0.01  #: smoothing rate, rad/s
    name = "pendulum_coulomb_friction"

    def generalized_force(self, t: float, x: np.ndarray, u: np.ndarray, params: Params) -> np.ndarray:
        f = np.zeros(6)
        f[3] = -self.torque * math.tanh(x[7] / self.omega_s)
        f[4] = -self.torque * math.tanh(x[9] / self.omega_s)
        return f


@dataclass(frozen=True)
class PendulumTorqueScale(Effect):
    """Servo torque constant off by a factor: the pendulum torque that acts is gain x commanded."""

    gain: float = 1.0  #: acting / commanded torque, 1
    name = "pendulum_torque_scale"

    def transform_input(self, t: float, u: np.ndarray) -> np.ndarray:
        v = np.array(u, dtype=float)
        v[:2] *= self.gain
        return v
