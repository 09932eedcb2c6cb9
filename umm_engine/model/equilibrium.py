"""Static equilibrium and balance (eqs 15-20), solved exactly on the nonlinear model.

At rest with the slider at p_s_ref, G(q) + F_K(q) = [0, 0, 0, tau_p1, tau_p2, f_s]. A pendulum-angle
policy chooses theta_p1 = theta_p2; rows 1-3 are then solved for (p_mz, alpha_m, beta_m) by Newton's
method and rows 4-6 give the holding input u_r.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from umm_engine.model.dynamics import Model


class Policy(StrEnum):
    """How the pendulum reference angle is chosen for a slider position."""

    #: The paper's printed result: theta = asin(-m_s p_s_ref / (2 m_p g y_pc0)) -> -30.45 deg at -0.15 m.
    #: Dimensionally inconsistent (kg m beside N m, eq 18-19); reproduced for comparison only.
    PAPER = "paper"
    #: Least platform tilt with |theta| <= theta_max: the pendulums take as much slider moment as
    #: they can, the cables the rest (consistent units; alpha = 0 where the pendulums suffice).
    LEAST_TILT = "least-tilt"
    #: Pendulums hang plumb (theta = -alpha): zero holding torque, the cables take all.
    PLUMB = "plumb"


POLICY_DOC = {
    Policy.PAPER: "paper's formula asin(-m_s p_s_ref/(2 m_p g y_pc0)); dimensionally inconsistent (see MODEL.md)",
    Policy.LEAST_TILT: "least platform tilt within |theta| <= theta_max (physically consistent)",
    Policy.PLUMB: "pendulums hang plumb, zero holding torque (physically consistent)",
}


class EquilibriumError(ValueError):
    """No equilibrium for the request (slider reference outside travel, unknown policy, no convergence)."""


@dataclass(frozen=True)
class Equilibrium:
    """An exact static operating point x_r, u_r (eq 15) and the reference r = [theta_1, theta_2, p_s_ref]."""

    p_s_ref: float  #: slider reference, m
    policy: Policy
    x_r: np.ndarray  #: equilibrium state (12,)
    u_r: np.ndarray  #: holding input [tau_p1, tau_p2, f_s] (N m, N m, N)
    residual: float  #: max |M ddq| residual of eq 10 at rest, N or N m

    @property
    def alpha_r(self) -> float:
        """Platform tilt about X at equilibrium, rad."""
        return float(self.x_r[2])

    @property
    def theta_r(self) -> float:
        """Pendulum reference angle (both pendulums), rad."""
        return float(self.x_r[6])

    @property
    def r(self) -> np.ndarray:
        """Output reference [theta_p1, theta_p2, p_s] (eq 15c)."""
        return self.x_r[[6, 8, 10]].copy()

    @property
    def dimensionally_consistent(self) -> bool:
        return self.policy is not Policy.PAPER

    def as_dict(self) -> dict[str, object]:
        return {
            "p_s_ref": self.p_s_ref,
            "policy": self.policy.value,
            "policy_note": POLICY_DOC[self.policy],
            "dimensionally_consistent": self.dimensionally_consistent,
            "x_r": self.x_r.tolist(),
            "u_r": self.u_r.tolist(),
            "alpha_r": self.alpha_r,
            "alpha_r_deg": math.degrees(self.alpha_r),
            "theta_r": self.theta_r,
            "theta_r_deg": math.degrees(self.theta_r),
            "beta_r": float(self.x_r[4]),
            "p_mz_r": float(self.x_r[0]),
            "residual": self.residual,
        }


def _pendulum_moment_arm(model: Model) -> float:
    """2 m_p y_pc0 summed over both pendulums, kg m (negative: COM below the joint)."""
    p = model.params
    return (p.m_p[0] + p.m_p[1]) * p.r_pc0[1]


def paper_theta(model: Model, p_s_ref: float) -> float:
    """The paper's pendulum reference, reproducing -30.45 deg at p_s_ref = -0.15 m (eq 19 as printed)."""
    p = model.params
    s = -p.m_s * p_s_ref / (_pendulum_moment_arm(model) * p.g)
    if abs(s) > 1.0:
        raise EquilibriumError(
            f"p_s_ref = {p_s_ref} m: the paper's formula has no solution (|sin theta| = {abs(s):.3f} > 1)"
        )
    return math.asin(s)


def _static_rows(model: Model, q: np.ndarray) -> np.ndarray:
    return model.static_force(q)


def solve(
    model: Model,
    p_s_ref: float,
    policy: Policy | str = Policy.LEAST_TILT,
    theta_max: float = math.radians(60.0),
    tol: float = 1e-12,
) -> Equilibrium:
    """Exact equilibrium for slider reference p_s_ref (m) under a pendulum-angle policy."""
    try:
        policy = Policy(policy)
    except ValueError:
        raise EquilibriumError(f"policy = {policy!r}: allowed {[p.value for p in Policy]}") from None
    travel = model.params.travel
    if not (isinstance(p_s_ref, (int, float)) and math.isfinite(p_s_ref)) or abs(p_s_ref) > travel:
        raise EquilibriumError(f"p_s_ref = {p_s_ref!r} m: must be within the slider travel [-{travel}, {travel}] m")
    if not 0.0 < theta_max < math.pi / 2:
        raise EquilibriumError(f"theta_max = {theta_max!r} rad: must be in (0, pi/2)")

    if policy is Policy.PAPER:
        fixed = paper_theta(model, p_s_ref)
    elif policy is Policy.LEAST_TILT:
        # With alpha = beta = 0 the alpha row reads -g (2 m_p y_pc0 sin theta + m_s p_s_ref) = 0 exactly.
        s = -model.params.m_s * p_s_ref / _pendulum_moment_arm(model)
        fixed = math.asin(max(-math.sin(theta_max), min(math.sin(theta_max), s)))
    else:
        fixed = None

    def q_of(z: np.ndarray) -> np.ndarray:
        theta = -z[1] if fixed is None else fixed
        return np.array([z[0], z[1], z[2], theta, theta, p_s_ref])

    # Newton on rows 1-3 (p_mz, alpha, beta); the Jacobian by central differences is ample for 3 unknowns.
    z = np.zeros(3)
    for _ in range(50):
        res = _static_rows(model, q_of(z))[:3]
        if np.max(np.abs(res)) < tol:
            break
        J = np.empty((3, 3))
        for j in range(3):
            h = np.zeros(3)
            h[j] = 1e-7
            J[:, j] = (_static_rows(model, q_of(z + h))[:3] - _static_rows(model, q_of(z - h))[:3]) / 2e-7
        z = z - np.linalg.solve(J, res)
    q = q_of(z)
    force = _static_rows(model, q)
    residual = float(np.max(np.abs(force[:3])))
    if residual > 1e-9:
        raise EquilibriumError(
            f"p_s_ref = {p_s_ref} m, policy {policy.value}: no convergence (residual {residual:.2e})"
        )
    x_r = np.zeros(12)
    x_r[0::2] = q
    return Equilibrium(p_s_ref=float(p_s_ref), policy=policy, x_r=x_r, u_r=force[3:].copy(), residual=residual)
