"""The common shape of every controller: an affine state feedback with integral action and saturation.

All of the paper's controllers (open-loop slider PI, MPC-I eq 24, MPC+PI eq 27) and our LQR-I baseline
reduce, once designed at an operating point, to

    e(k)   = r - C x(k)                       (tracking error of [theta_p1, theta_p2, p_s])
    u(k)   = sat(u_r + Kx (x(k) - x_r) + Kz z(k) + Ke e(k))
    z(k+1) = z(k) + e(k)                      (eq 14, summed per sample)

so one `AffineLaw` describes them, one closed-loop matrix (eqs 28-30) judges their stability, and the
simulator's compiled fast path runs any of them (`law_kernels`). `LinearController.step()` is the uniform interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.control.law_kernels import LawWorkspace, affine_law, integrate, stack_laws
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

    def __post_init__(self) -> None:
        # The kernels move the operating point with the slider reference: x_r[10] and r[2] are the same p_s_ref.
        if not abs(float(self.x_r[10]) - float(self.r[2])) <= 1e-9:
            raise ValueError(
                f"x_r[10] = {float(self.x_r[10])!r} m and r[2] = {float(self.r[2])!r} m: the operating point's slider "
                "position and the slider reference must be the same"
            )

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


class LinearController:
    """Runs an `AffineLaw` sample by sample: `step(x) -> u`, with conditional-integration anti-windup.

    The law runs as a schedule of one point through the one compiled kernel (`law_kernels.affine_law`), the same
    the supervisor and the simulator's compiled loop run.
    """

    def __init__(self, law: AffineLaw, name: str = "affine", anti_windup: bool = True) -> None:
        self.name = name
        self.anti_windup = anti_windup
        self.z = np.zeros(3)
        self._ws = LawWorkspace()
        self._b = np.zeros(3)
        self.law = law

    @property
    def law(self) -> AffineLaw:
        return self._law

    @law.setter
    def law(self, law: AffineLaw) -> None:
        self._law = law
        self._grid = np.array([float(law.r[2])])
        self._stack = stack_laws([law])

    @property
    def last_raw(self) -> np.ndarray:
        """The last unsaturated output."""
        return self._ws.raw

    def reset(self) -> None:
        self.z = np.zeros(3)

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Input [tau_p1, tau_p2, f_s] for the measured state (12,), held over the next Ts (a new array)."""
        x, ws = self._law_at(measurement)
        integrate(self.z, x, ws.r, ws.raw, ws.u, ws.kz, self.anti_windup)
        return ws.u.copy()

    def _law_at(self, measurement: np.ndarray) -> tuple[np.ndarray, LawWorkspace]:
        """The law's raw and saturated input for a measurement, in the workspace (the one kernel)."""
        x = np.ascontiguousarray(measurement, dtype=float)
        ws, law = self._ws, self._law
        affine_law(
            x, law.r[2], law.x_r[11], 0.0, self._b, self.z, self._grid, *self._stack,
            ws.raw, ws.u, ws.x_r, ws.r, ws.kz,
        )  # fmt: skip
        return x, ws

    def step_constrained(self, measurement: np.ndarray, qp) -> np.ndarray:
        """`step` with mpc-c's QP input (`ConstrainedMPC.apply`, the reference held over the horizon, never late)
        where it solves, the unconstrained law's where it fails; the integrators see the QP's bounds as
        saturation, as in the supervisor."""
        x, ws = self._law_at(measurement)
        n = len(qp.preview_offsets)
        preview = (np.full(n, float(self._law.r[2])), np.zeros(n), np.zeros(n))
        aw = np.empty(3)
        sat = aw if qp.apply(x, ws.kz @ self.z, preview, 0.0, math.inf, ws.u, aw) else ws.raw
        integrate(self.z, x, ws.r, sat, ws.u, ws.kz, self.anti_windup)
        return ws.u.copy()
