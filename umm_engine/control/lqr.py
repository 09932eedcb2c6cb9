"""Our baseline: discrete LQR with integral action on the augmented model of eq 14 (not in the paper).

At Ts the deviation dynamics dx(k+1) = A dx + B du and the integrators z(k+1) = z(k) + (r - C x(k)) =
z(k) - C dx(k) form the augmented system

    [dx; z](k+1) = [[A, 0], [-C, I]] [dx; z](k) + [B; 0] du(k)          (eq 14, r = C x_r)

`control.dlqr` returns K for du = -K [dx; z]; the law is u = u_r - K_x dx - K_z z, i.e. an `AffineLaw`
with Kx = -K[:, :12], Kz = -K[:, 12:], Ke = 0. The integrators are the same per-sample sums as eq 14,
so the integrator weights Qz are per-sample quantities (z in rad sample or m sample).
"""

from __future__ import annotations

import control
import numpy as np

from umm_engine.control.law import AffineLaw
from umm_engine.model.equilibrium import Equilibrium
from umm_engine.model.linearize import LinearModel


def augmented(lin_Ts: LinearModel) -> tuple[np.ndarray, np.ndarray]:
    """(A_aug, B_aug) of eq 14 on the Ts-discrete model."""
    if not lin_Ts.dt:
        raise ValueError("augmented: pass the Ts-discrete model")
    n, m = lin_Ts.B.shape
    p = lin_Ts.C.shape[0]
    A = np.block([[lin_Ts.A, np.zeros((n, p))], [-lin_Ts.C, np.eye(p)]])
    B = np.vstack([lin_Ts.B, np.zeros((p, m))])
    return A, B


def lqr_i_law(
    lin: LinearModel,
    eq: Equilibrium,
    Q: np.ndarray,
    Qz: np.ndarray,
    R: np.ndarray,
    u_max: np.ndarray,
    *,
    Ts: float = 0.01,
) -> AffineLaw:
    """LQR-I at the operating point `eq`; `lin` is the continuous linearisation there.

    Q (12x12) weights the state deviation, Qz (3x3) the integrators, R (3x3) the input deviation.
    """
    A, B = augmented(lin.discretize(Ts))
    Qa = np.zeros((15, 15))
    Qa[:12, :12] = Q
    Qa[12:, 12:] = Qz
    K, _, _ = control.dlqr(A, B, Qa, np.asarray(R, dtype=float))
    K = np.asarray(K, dtype=float)
    u_max = np.asarray(u_max, dtype=float)
    return AffineLaw(
        x_r=eq.x_r.copy(),
        u_r=eq.u_r.copy(),
        r=eq.r,
        Kx=-K[:, :12],
        Kz=-K[:, 12:],
        Ke=np.zeros((3, 3)),
        u_min=-u_max,
        u_max=u_max.copy(),
        Ts=Ts,
    )
