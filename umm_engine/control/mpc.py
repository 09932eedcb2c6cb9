"""Unconstrained finite-horizon MPC (eqs 21-23) and the paper's two MPC laws (eqs 24 and 25-27).

The prediction model is the linearisation at the operating point, discretised with a zero-order hold at
Delta_T = 0.02 s (`LinearModel.discretize`): one prediction step spans Delta_T / Ts = 2 controller samples.
With Np prediction steps and Nc <= Np free inputs (inputs beyond Nc are zero, the truncated Phi the paper
prints), the stacked prediction is X = F x_k + Phi U (eq 22) with

    F   = [A; A^2; ...; A^Np]                       (Np n x n)
    Phi = [A^(i-j) B] for j <= i, block lower-triangular (Np n x Nc m)
    Qbar = diag(Q, ..., Q, P),  Rbar = diag(R, ..., R)

and the unconstrained optimum of eq 23 is u* = -[I, 0] (Phi' Qbar Phi + Rbar)^-1 Phi' Qbar F x_k =: K_mpc x_k.
Only the first input is applied (receding horizon); constraints act as saturation on the total input.

The state fed to the MPC is the deviation x - x_r from the operating point (the linearisation's coordinates,
eq 13); `AffineLaw` applies K_mpc to x - x_r and adds the holding input u_r (eqs 24, 27).
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg

from umm_engine.control.law import AffineLaw
from umm_engine.control.slider_pi import integral_scale, pi_gains
from umm_engine.model.equilibrium import Equilibrium
from umm_engine.model.linearize import LinearModel

#: Terminal-weight choices (see `terminal_weight`).
TERMINALS = ("Q", "lyapunov", "lyapunov-T", "riccati")
#: The 10 platform/pendulum states and the two pendulum torques of the MPC+PI's MPC (eq 25b).
REDUCED_STATES = list(range(10))
REDUCED_INPUTS = [0, 1]


class MPCDesignError(ValueError):
    """The MPC problem is ill-posed (bad weights, a terminal equation without a solution, a singular QP)."""


def prediction_matrices(A: np.ndarray, B: np.ndarray, Np: int, Nc: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """F (Np n x n) and Phi (Np n x Nc m) of eq 22 for x(i+1) = A x(i) + B u(i), inputs beyond Nc zero."""
    Nc = Np if Nc is None else Nc
    if not (isinstance(Np, int) and isinstance(Nc, int) and 1 <= Nc <= Np):
        raise MPCDesignError(f"horizons Np = {Np!r}, Nc = {Nc!r}: need integers with 1 <= Nc <= Np")
    n, m = B.shape
    powers = [np.eye(n)]
    for _ in range(Np):
        powers.append(A @ powers[-1])
    F = np.vstack(powers[1:])
    Phi = np.zeros((Np * n, Nc * m))
    for i in range(Np):
        for j in range(min(i + 1, Nc)):
            Phi[i * n : (i + 1) * n, j * m : (j + 1) * m] = powers[i - j] @ B
    return F, Phi


def terminal_weight(
    kind: str | np.ndarray, A: np.ndarray, Q: np.ndarray, B: np.ndarray | None = None, R: np.ndarray | None = None
) -> np.ndarray:
    """Terminal weight P of eq 21a on the Delta_T prediction model.

    - an array: that P (n x n, symmetric PSD as eq 21b asks; e.g. a tuned diagonal).
    - "Q": P = Q (Tables 2-3 print this as an option for MPC-I and as the choice for the experiments).
    - "lyapunov": A P A' - P = -Q, the equation exactly as Table 2 prints it (`control.dlyap(A, Q)` solves
      A X A' - X + Q = 0). Its solution is P = sum_k A^k Q A'^k: positive semidefinite only when A is stable.
    - "lyapunov-T": A' P A - P = -Q (`control.dlyap(A.T, Q)`), the textbook terminal cost: P = sum_k A'^k Q A^k
      is the cost-to-go x' P x of the uncontrolled plant. Also PSD only when A is stable.
    - "riccati": the stabilising solution of the discrete algebraic Riccati equation (needs B and R): with it the
      unconstrained finite-horizon MPC equals the infinite-horizon LQR on the Delta_T model. Not in the paper.

    The 12-state model has the free slider mode (one real eigenvalue of A slightly above 1), so both Lyapunov
    solutions exist (no eigenvalue pair multiplies to 1) but are indefinite; eq 21b asks P = P' >= 0.
    """
    if isinstance(kind, np.ndarray):
        P = np.asarray(kind, dtype=float)
        if P.shape != np.shape(Q) or not np.all(np.isfinite(P)) or not np.allclose(P, P.T):
            raise MPCDesignError(f"terminal weight P: must be a finite symmetric {np.shape(Q)} matrix")
        if np.min(np.linalg.eigvalsh(P)) < 0:
            raise MPCDesignError("terminal weight P must be positive semidefinite (eq 21b)")
        return P.copy()
    if kind == "Q":
        return np.array(Q, dtype=float)
    if kind in ("lyapunov", "lyapunov-T"):
        try:
            P = control.dlyap(A if kind == "lyapunov" else A.T, Q)
        except Exception as exc:  # slycot/scipy raise different types for a singular Lyapunov operator
            raise MPCDesignError(f"terminal = {kind!r}: the Lyapunov equation has no unique solution ({exc})") from None
        P = np.asarray(P, dtype=float)
        return 0.5 * (P + P.T)
    if kind == "riccati":
        if B is None or R is None:
            raise MPCDesignError("terminal = 'riccati': needs B and R")
        try:
            P = scipy.linalg.solve_discrete_are(A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise MPCDesignError(f"terminal = 'riccati': no stabilising solution ({exc})") from None
        return 0.5 * (P + P.T)
    raise MPCDesignError(f"terminal = {kind!r}: allowed {list(TERMINALS)}")


@dataclass(frozen=True)
class MPCDesign:
    """The unconstrained MPC of eq 23 on one prediction model."""

    K: np.ndarray  #: K_mpc (m x n): u* = K (x - x_r)
    P: np.ndarray  #: terminal weight used (n x n)
    terminal: str  #: how P was obtained (see `terminal_weight`; "explicit": given by the caller)
    P_min_eig: float  #: smallest eigenvalue of P (< 0: indefinite, violates eq 21b)
    H_min_eig: float  #: smallest eigenvalue of the QP Hessian Phi' Qbar Phi + Rbar (> 0: u* is a minimum)

    @property
    def terminal_psd(self) -> bool:
        """P = P' >= 0 as eq 21b requires (to a relative tolerance)."""
        return self.P_min_eig >= -1e-9 * max(1.0, float(np.max(np.abs(np.diag(self.P)))))


def mpc_gain(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray, Np: int = 5, Nc: int | None = None
) -> tuple[np.ndarray, float]:
    """K_mpc = -[I, 0] (Phi' Qbar Phi + Rbar)^-1 Phi' Qbar F (eq 23) and the Hessian's smallest eigenvalue."""
    Nc = Np if Nc is None else Nc
    m = B.shape[1]
    F, Phi = prediction_matrices(A, B, Np, Nc)
    Qbar = scipy.linalg.block_diag(*([Q] * (Np - 1) + [P]))
    Rbar = scipy.linalg.block_diag(*([R] * Nc))
    H = Phi.T @ Qbar @ Phi + Rbar
    H = 0.5 * (H + H.T)
    h_min = float(np.min(np.linalg.eigvalsh(H)))
    try:
        gain = -np.linalg.solve(H, Phi.T @ Qbar @ F)
    except np.linalg.LinAlgError:
        raise MPCDesignError("the QP Hessian Phi' Qbar Phi + Rbar is singular") from None
    return gain[:m], h_min


def design_mpc(
    lin_dT: LinearModel, Q: np.ndarray, R: np.ndarray, terminal: str | np.ndarray, Np: int = 5, Nc: int | None = None
) -> MPCDesign:
    """MPC gain on the Delta_T-discrete prediction model `lin_dT` (eq 21b or 25b)."""
    if not lin_dT.dt:
        raise MPCDesignError("design_mpc: pass the Delta_T-discrete prediction model")
    n, m = lin_dT.B.shape
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    if Q.shape != (n, n) or R.shape != (m, m):
        raise MPCDesignError(f"weights: Q must be {n}x{n} and R {m}x{m}, got {Q.shape} and {R.shape}")
    if np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) < 0:
        raise MPCDesignError("Q must be positive semidefinite (eq 21b)")
    if np.min(np.linalg.eigvalsh(0.5 * (R + R.T))) <= 0:
        raise MPCDesignError("R must be positive definite (eq 21b)")
    P = terminal_weight(terminal, lin_dT.A, Q, lin_dT.B, R)
    K, h_min = mpc_gain(lin_dT.A, lin_dT.B, Q, R, P, Np, Nc)
    label = "explicit" if isinstance(terminal, np.ndarray) else terminal
    return MPCDesign(K=K, P=P, terminal=label, P_min_eig=float(np.min(np.linalg.eigvalsh(P))), H_min_eig=h_min)


def _bounds(u_max: tuple[float, ...] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u_max = np.asarray(u_max, dtype=float)
    return -u_max, u_max.copy()


def fbi_gains(K_fbi: np.ndarray, fbi_on: str, integrator: str, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(Kz, Ke) contributions of the integral compensator K_fbi (one gain per tracking error).

    fbi_on = "z": on the integrator z as in Theorems 1-2 (eq 28: u = [K_mpc, K_fbi][x; z] + u_r), per-sample
    gain K_fbi x `integral_scale(integrator)`; fbi_on = "e": on the error r - y as eqs 24 and 27 print it.
    """
    K = np.diag(np.asarray(K_fbi, dtype=float))
    if fbi_on == "z":
        return K * integral_scale(integrator, Ts), np.zeros((3, 3))
    if fbi_on == "e":
        return np.zeros((3, 3)), K
    raise ValueError(f"fbi_on = {fbi_on!r}: allowed ['z', 'e']")


def mpc_i_law(
    lin: LinearModel,
    eq: Equilibrium,
    Q: np.ndarray,
    R: np.ndarray,
    K_fbi: np.ndarray,
    u_max: np.ndarray,
    *,
    terminal: str | np.ndarray,
    fbi_on: str,
    integrator: str,
    Np: int = 5,
    Nc: int | None = None,
    dT: float = 0.02,
    Ts: float = 0.01,
) -> tuple[AffineLaw, MPCDesign]:
    """MPC with integral action (eq 24): all three inputs from the MPC on the 12 states, plus K_fbi.

    `lin` is the continuous-time linearisation at `eq`. Returns the law and the MPC design it used.
    """
    design = design_mpc(lin.discretize(dT), np.asarray(Q, float), np.asarray(R, float), terminal, Np, Nc)
    Kz, Ke = fbi_gains(K_fbi, fbi_on, integrator, Ts)
    lo, hi = _bounds(u_max)
    law = AffineLaw(
        x_r=eq.x_r.copy(), u_r=eq.u_r.copy(), r=eq.r, Kx=design.K.copy(), Kz=Kz, Ke=Ke, u_min=lo, u_max=hi, Ts=Ts
    )
    return law, design


def mpc_pi_law(
    lin: LinearModel,
    eq: Equilibrium,
    Q: np.ndarray,
    R: np.ndarray,
    K_fbi: np.ndarray,
    K_pi: tuple[float, float],
    u_max: np.ndarray,
    *,
    terminal: str | np.ndarray,
    fbi_on: str,
    integrator: str,
    pi_integral: str,
    Np: int = 5,
    Nc: int | None = None,
    dT: float = 0.02,
    Ts: float = 0.01,
) -> tuple[AffineLaw, MPCDesign]:
    """MPC+PI with integral action (eqs 25-27).

    The MPC (eq 26) sees the 10 platform/pendulum states and the two pendulum torques: the continuous
    linearisation with the slider's rows, columns and input removed (`LinearModel.reduced`: the slider's state
    frozen at its operating point), then discretised at dT (eq 25b). The slider force is the PI of eq 27,
    f_s = f_sr + K_i sum(p_s_ref - p_s) + K_p (p_s_ref - p_s) with K_pi = [K_i, K_p]; K_fbi adds on all three errors.
    The PI's sum is the slider's integrator z_3, so K_i lands in Kz[2, 2] (scaled per `pi_integral`).
    """
    reduced = lin.reduced(REDUCED_STATES, REDUCED_INPUTS).discretize(dT)
    design = design_mpc(reduced, np.asarray(Q, float), np.asarray(R, float), terminal, Np, Nc)
    Kx = np.zeros((3, 12))
    Kx[:2, :10] = design.K
    Kz, Ke = fbi_gains(K_fbi, fbi_on, integrator, Ts)
    kz, ke = pi_gains(K_pi, pi_integral, Ts)
    Kz[2, 2] += kz
    Ke[2, 2] += ke
    lo, hi = _bounds(u_max)
    law = AffineLaw(x_r=eq.x_r.copy(), u_r=eq.u_r.copy(), r=eq.r, Kx=Kx, Kz=Kz, Ke=Ke, u_min=lo, u_max=hi, Ts=Ts)
    return law, design
