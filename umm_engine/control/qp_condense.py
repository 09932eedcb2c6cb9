"""The constrained MPC of eqs 21-22 condensed into one dense QP per grid point of a gain schedule.

Per slider grid point the dT-discrete linearisation x(k+1) - x_r = A (x(k) - x_r) + B (u(k) - u_r) gives the
stacked prediction X = F dx_0 + Phi U (eq 22). The decision variable is V = U - U_ref, the input's departure from
the reference's own (holding input along the previewed move plus its slider feed-forward), so with a reference at
rest the QP's unconstrained optimum is exactly the MPC-I gain of eq 23. A per-point QP needs only H = Phi' Qbar Phi
+ Rbar, G = Phi' Qbar (the gradient map) and the constrained rows S Phi; `assemble` builds the rest each tick.

State constraints are soft with one slack eps >= 0 shared by all of them, scaled by each bound:
|s_i x(k)| <= b_i (1 + eps), costed rho2 eps^2 + rho1 eps (an exact penalty). The input box is never empty (V
is measured from the holding input + integral action, wherever they are), so the QP is feasible by construction:
a large enough eps meets every state row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg

from umm_engine.control.law_kernels import locate
from umm_engine.control.mpc import prediction_matrices
from umm_engine.model.equilibrium import Equilibrium
from umm_engine.model.linearize import LinearModel

#: The constrained states (eq 12 order): theta_p1, theta_p2, p_s, dp_s.
CONSTRAINED_STATES = (6, 8, 10, 11)
#: Slack cost on eps (a fraction of the bound): quadratic and linear (exact-penalty) weights.
SLACK_QUADRATIC = 1e4
SLACK_LINEAR = 1e6
#: "Infinity" for one-sided rows (solvers take a finite big number better than inf).
BIG = 1e20


@dataclass(frozen=True)
class QPSchedule:
    """What the online QP needs per grid point (picklable numpy data); nv = 3 Nc decision inputs + 1 slack."""

    p: np.ndarray  #: (N,) grid, m, increasing
    x_r: np.ndarray  #: (N, 12) equilibrium states
    u_r: np.ndarray  #: (N, 3) holding inputs
    A: np.ndarray  #: (N, 12, 12) dT-discrete
    B: np.ndarray  #: (N, 12, 3)
    H: np.ndarray  #: (N, nv, nv) Hessian (slack last)
    G: np.ndarray  #: (N, 3 Nc, 12 Np) Phi' Qbar
    SPhi: np.ndarray  #: (N, 4 Np, 3 Nc) the constrained rows of Phi, step-major
    u_min: np.ndarray  #: (3,) bounds on the TOTAL input
    u_max: np.ndarray  #: (3,)
    bound: np.ndarray  #: (4,) |theta_p1|, |theta_p2| (rad), |p_s| (m), |dp_s| (m/s) bounds
    Np: int
    Nc: int
    dT: float
    Ts: float
    m_s: float  #: slider mass, kg (feed-forward along the preview)
    slider_drag: float  #: N s/m
    interpolate: bool = True  #: interpolate the QP between grid points (else the nearest point's)

    @property
    def nv(self) -> int:
        """Decision variables: 3 Nc inputs and the slack."""
        return 3 * self.Nc + 1

    @property
    def n_rows(self) -> int:
        """General constraint rows: two per constrained state and step."""
        return 8 * self.Np

    @property
    def preview_offsets(self) -> np.ndarray:
        """Times k dT (k = 0..Np) at which the QP wants the reference, s."""
        return np.arange(self.Np + 1) * self.dT


def condense(
    p: np.ndarray,
    equilibria: Sequence[Equilibrium],
    linear: Sequence[LinearModel],
    terminal: Sequence[np.ndarray],
    *,
    Q: np.ndarray,
    R: np.ndarray,
    u_max: np.ndarray,
    Np: int,
    Nc: int,
    dT: float,
    Ts: float,
    theta_max: float,
    v_max: float,
    travel: float,
    m_s: float,
    slider_drag: float,
    interpolate: bool = True,
) -> QPSchedule:
    """The QP data of eqs 21-22 at every grid point: continuous linearisations `linear`, terminal weights P."""
    for name, v in (("theta_max", theta_max), ("v_max", v_max), ("travel", travel), ("dT", dT), ("Ts", Ts)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} = {v!r}: must be a finite number > 0")
    n_pts = len(p)
    nu = 3 * Nc
    H = np.zeros((n_pts, nu + 1, nu + 1))
    G = np.zeros((n_pts, nu, 12 * Np))
    SPhi = np.zeros((n_pts, 4 * Np, nu))
    A = np.zeros((n_pts, 12, 12))
    B = np.zeros((n_pts, 12, 3))
    rows = np.array([12 * k + s for k in range(Np) for s in CONSTRAINED_STATES])
    Rbar = scipy.linalg.block_diag(*([R] * Nc))
    for i, (lin, P) in enumerate(zip(linear, terminal, strict=True)):
        d = lin.discretize(dT)
        A[i], B[i] = d.A, d.B
        _, Phi = prediction_matrices(d.A, d.B, Np, Nc)
        Qbar = scipy.linalg.block_diag(*([Q] * (Np - 1) + [P]))
        G[i] = Phi.T @ Qbar
        Hv = G[i] @ Phi + Rbar
        H[i, :nu, :nu] = 0.5 * (Hv + Hv.T)
        H[i, nu, nu] = SLACK_QUADRATIC
        SPhi[i] = Phi[rows]
    return QPSchedule(
        p=np.ascontiguousarray(p, dtype=float),
        x_r=np.stack([e.x_r for e in equilibria]).astype(float),
        u_r=np.stack([e.u_r for e in equilibria]).astype(float),
        A=A,
        B=B,
        H=H,
        G=G,
        SPhi=SPhi,
        u_min=-np.asarray(u_max, dtype=float),
        u_max=np.asarray(u_max, dtype=float).copy(),
        bound=np.array([theta_max, theta_max, travel, v_max]),
        Np=int(Np),
        Nc=int(Nc),
        dT=float(dT),
        Ts=float(Ts),
        m_s=float(m_s),
        slider_drag=float(slider_drag),
        interpolate=bool(interpolate),
    )


@numba.njit(cache=True, nogil=True)
def assemble(
    meas, z_term, p_ref, dp_ref, ddp_ref, ff, feedforward, grid, X_R, U_R, AA, BB, HH, GG, SS, interp,
    u_min, u_max, bound, m_s, c, Np, Nc, H, f, Acon, bu, bl, base0,
):  # fmt: skip
    """Fill the QP min 0.5 y'Hy + f'y, bl <= [y; Acon y] <= bu (simple bounds on y first) for this tick.

    Returns False when the data is not finite (a NaN or inf in the measurement, integral action or reference).
    base0 (3) gets the input the QP's first move is added to: u(0) = base0 + y[0:3].
    """
    nu = 3 * Nc
    i, j, w = locate(grid, p_ref[0])
    if not interp:  # the nearest grid point
        if w >= 0.5:
            i = j
        w = 0.0
        j = i
    a = 1.0 - w
    xbar = a * X_R[i] + w * X_R[j]
    ubar = a * U_R[i] + w * U_R[j]
    A = a * AA[i] + w * AA[j]
    B = a * BB[i] + w * BB[j]
    for r in range(nu + 1):
        for s in range(nu + 1):
            H[r, s] = a * HH[i, r, s] + w * HH[j, r, s]
    # the reference along the preview: equilibria at p_ref(k), the move's speed, holding input + feed-forward
    dx = meas - xbar
    err = np.zeros(12 * Np)
    uref = np.zeros((Np, 3))
    ok = True
    for k in range(Np):
        ik, jk, wk = locate(grid, p_ref[k])
        uref[k] = (1.0 - wk) * U_R[ik] + wk * U_R[jk]
        if k == 0:
            uref[k, 2] += ff
        elif feedforward:
            uref[k, 2] += m_s * ddp_ref[k] + c * dp_ref[k]
    cons = np.zeros(4 * Np)
    for k in range(Np):
        # free response under the reference's inputs: dx(k+1) = A dx(k) + B (u_ref(k) - ubar)
        du = uref[k] - ubar
        dx = A @ dx + B @ du
        ik, jk, wk = locate(grid, p_ref[k + 1])
        xr = (1.0 - wk) * X_R[ik] + wk * X_R[jk]
        xr[10] = p_ref[k + 1]
        xr[11] = dp_ref[k + 1]
        for m in range(12):
            err[12 * k + m] = xbar[m] + dx[m] - xr[m]
        cons[4 * k + 0] = xbar[6] + dx[6]
        cons[4 * k + 1] = xbar[8] + dx[8]
        cons[4 * k + 2] = xbar[10] + dx[10]
        cons[4 * k + 3] = xbar[11] + dx[11]
    for r in range(nu):
        acc = 0.0
        for s in range(12 * Np):
            acc += (a * GG[i, r, s] + w * GG[j, r, s]) * err[s]
        f[r] = acc
    f[nu] = SLACK_LINEAR
    for k in range(Nc):
        for m in range(3):
            base = uref[k, m] + z_term[m]
            lo = u_min[m] - base
            hi = u_max[m] - base
            bl[3 * k + m] = lo
            bu[3 * k + m] = hi
        if k == 0:
            for m in range(3):
                base0[m] = uref[0, m] + z_term[m]
    bl[nu] = 0.0
    bu[nu] = 1e20
    nb = nu + 1
    for q in range(4 * Np):
        b = bound[q % 4]
        for s in range(nu):
            v = a * SS[i, q, s] + w * SS[j, q, s]
            Acon[2 * q, s] = v
            Acon[2 * q + 1, s] = -v
        Acon[2 * q, nu] = -b
        Acon[2 * q + 1, nu] = -b
        bu[nb + 2 * q] = b - cons[q]
        bu[nb + 2 * q + 1] = b + cons[q]
        bl[nb + 2 * q] = -1e20
        bl[nb + 2 * q + 1] = -1e20
    for r in range(nu):
        if not (np.isfinite(f[r]) and np.isfinite(bl[r]) and np.isfinite(bu[r])):
            ok = False
    for r in range(nb, nb + 8 * Np):
        if not np.isfinite(bu[r]):
            ok = False
    return ok
