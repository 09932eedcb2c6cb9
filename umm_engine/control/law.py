"""The common shape of every controller: an affine state feedback with integral action and saturation.

All of the paper's controllers (open-loop slider PI, MPC-I eq 24, MPC+PI eq 27) and our LQR-I baseline
reduce, once designed at an operating point, to

    e(k)   = r - C x(k)                       (tracking error of [theta_p1, theta_p2, p_s])
    u(k)   = sat(u_r + Kx (x(k) - x_r) + Kz z(k) + Ke e(k))
    z(k+1) = z(k) + e(k)                      (eq 14, summed per sample)

so one `AffineLaw` describes them, one closed-loop matrix (eqs 28-30) judges their stability, and the
simulator's compiled fast path runs any of them. `LinearController.step()` is the uniform interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umm_engine.model.dynamics import C_OUT


class UnstableGainError(ValueError):
    """A gain set whose augmented closed loop is not stable was refused."""


@dataclass(frozen=True)
class AffineLaw:
    """u = sat(u_r + Kx (x - x_r) + Kz z + Ke (r - C x)), z(k+1) = z(k) + (r - C x(k))."""

    x_r: np.ndarray  #: operating state (12,)
    u_r: np.ndarray  #: holding input (3,): tau_p1, tau_p2 in N m, f_s in N
    r: np.ndarray  #: output reference (3,): theta_p1, theta_p2 in rad, p_s in m
    Kx: np.ndarray  #: state feedback (3, 12)
    Kz: np.ndarray  #: integral gain on z (3, 3)
    Ke: np.ndarray  #: proportional gain on the tracking error (3, 3)
    u_min: np.ndarray  #: lower input bounds (3,)
    u_max: np.ndarray  #: upper input bounds (3,)
    Ts: float = 0.01  #: sampling period, s

    @property
    def active_integrators(self) -> np.ndarray:
        """Indices of the integrators that feed back (a zero column of Kz is an unused integrator)."""
        return np.flatnonzero(np.any(self.Kz != 0.0, axis=0))

    def closed_loop(self, Ad: np.ndarray, Bd: np.ndarray) -> np.ndarray:
        """Augmented closed-loop matrix of [x - x_r; z] on the Ts-discrete model (eqs 28-30), unsaturated.

        Integrators that feed nothing back (the open loop's pendulum channels) are left out: they would
        only add eigenvalues at exactly 1 that no input can move.
        """
        C = C_OUT
        act = self.active_integrators
        top = np.hstack([Ad + Bd @ (self.Kx - self.Ke @ C), Bd @ self.Kz[:, act]])
        bottom = np.hstack([-C[act], np.eye(len(act))])
        return np.vstack([top, bottom])

    def spectral_radius(self, Ad: np.ndarray, Bd: np.ndarray) -> float:
        """Largest |eigenvalue| of the augmented closed loop; < 1 means y -> r (Theorems 1-2)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.closed_loop(Ad, Bd)))))


@dataclass
class LinearController:
    """Runs an `AffineLaw` sample by sample: `step(x) -> u`, with conditional-integration anti-windup."""

    law: AffineLaw
    name: str = "affine"
    anti_windup: bool = True
    z: np.ndarray = field(default_factory=lambda: np.zeros(3))
    last_raw: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def reset(self) -> None:
        self.z = np.zeros(3)

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Input [tau_p1, tau_p2, f_s] for the measured state (12,), held over the next Ts."""
        law = self.law
        x = np.asarray(measurement, dtype=float)
        e = law.r - C_OUT @ x
        raw = law.u_r + law.Kx @ (x - law.x_r) + law.Kz @ self.z + law.Ke @ e
        u = np.clip(raw, law.u_min, law.u_max)
        self.last_raw = raw
        if self.anti_windup:
            # Freeze an integrator whose error would drive its saturated input further out.
            push = law.Kz.T @ np.sign(raw - u)
            self.z = self.z + np.where(push * e > 0, 0.0, e)
        else:
            self.z = self.z + e
        return u
