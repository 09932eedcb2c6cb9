"""The one compiled affine law over a gain schedule, and its anti-windup integrator.

Every closed loop runs these two kernels: the live `Supervisor` each tick, the simulator's compiled loop each
sample, and `LinearController.step` (a single design is a schedule of one point). The law is

    u = sat(u_r + Kx (x - x_r) + Kz z + Ke (r - C x) + b)        (eqs 24, 27 as an `AffineLaw`)
    z(k+1) = z(k) + (r - C x(k))                                 (eq 14, conditional integration)

with every array interpolated linearly in the slider reference p_s_ref between the schedule's grid points, and
the operating point following the reference: x_r[10] = p_s_ref, x_r[11] = dp_s_ref, r[2] = p_s_ref.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def locate(grid, p):
    """(i, j, w): p = (1 - w) grid[i] + w grid[j] with j = i + 1 (j = i on a one-point grid), clamped at the ends."""
    n = grid.shape[0]
    if n == 1:
        return 0, 0, 0.0
    if p <= grid[0]:
        return 0, 1, 0.0
    if p >= grid[n - 1]:
        return n - 2, n - 1, 1.0
    i = np.searchsorted(grid, p, side="right") - 1
    i = min(max(i, 0), n - 2)
    return i, i + 1, (p - grid[i]) / (grid[i + 1] - grid[i])


@numba.njit(cache=True, nogil=True)
def affine_law(
    meas, p_s_ref, dp_s_ref, ff, b, z, grid, X_r, U_r, R, KX, KZ, KE, UMIN, UMAX, out_raw, out_u, out_xr, out_r, out_kz
):
    """u = sat(u_r + Kx (x - x_r) + Kz z + Ke (r - C x) + b), the schedule interpolated at p_s_ref.

    ff is added to the slider force (its feed-forward). Fills out_raw (unsaturated), out_u (saturated), out_xr (12),
    out_r (3) and out_kz (3x3, the interpolated Kz, which `integrate` needs).
    """
    i, k, w = locate(grid, p_s_ref)
    a = 1.0 - w
    for m in range(12):
        out_xr[m] = a * X_r[i, m] + w * X_r[k, m]
    out_xr[10] = p_s_ref
    out_xr[11] = dp_s_ref
    for m in range(3):
        out_r[m] = a * R[i, m] + w * R[k, m]
    out_r[2] = p_s_ref
    e0 = out_r[0] - meas[6]
    e1 = out_r[1] - meas[8]
    e2 = out_r[2] - meas[10]
    for j in range(3):
        acc = a * U_r[i, j] + w * U_r[k, j] + b[j]
        if j == 2:
            acc += ff
        for m in range(12):
            acc += (a * KX[i, j, m] + w * KX[k, j, m]) * (meas[m] - out_xr[m])
        for m in range(3):
            kz = a * KZ[i, j, m] + w * KZ[k, j, m]
            out_kz[j, m] = kz
            acc += kz * z[m]
        acc += (a * KE[i, j, 0] + w * KE[k, j, 0]) * e0
        acc += (a * KE[i, j, 1] + w * KE[k, j, 1]) * e1
        acc += (a * KE[i, j, 2] + w * KE[k, j, 2]) * e2
        out_raw[j] = acc
        lo = a * UMIN[i, j] + w * UMIN[k, j]
        hi = a * UMAX[i, j] + w * UMAX[k, j]
        out_u[j] = min(max(acc, lo), hi)


@numba.njit(cache=True, nogil=True)
def integrate(z, meas, r, raw, u, kz, anti_windup):
    """z(k+1) = z(k) + e(k) (eq 14), freezing an integrator that would push a saturated input further out."""
    for m in range(3):
        e = r[m] - meas[6 + 2 * m]
        if anti_windup:
            push = 0.0
            for j in range(3):
                d = raw[j] - u[j]
                push += kz[j, m] * (1.0 if d > 0 else (-1.0 if d < 0 else 0.0))
            if push * e > 0:
                continue
        z[m] += e


#: The law's arrays in the kernels' argument order (`GainSchedule` and `AffineLaw` field names).
LAW_FIELDS = ("x_r", "u_r", "r", "Kx", "Kz", "Ke", "u_min", "u_max")


def stack_laws(laws) -> tuple[np.ndarray, ...]:
    """The kernels' schedule arrays (X_r, U_r, R, KX, KZ, KE, UMIN, UMAX) of a sequence of `AffineLaw`s."""
    return tuple(np.ascontiguousarray(np.stack([getattr(w, f) for w in laws]), dtype=float) for f in LAW_FIELDS)


class LawWorkspace:
    """The kernels' output buffers, allocated once (the live tick and `LinearController.step` allocate nothing)."""

    __slots__ = ("kz", "r", "raw", "u", "x_r")

    def __init__(self) -> None:
        self.raw = np.zeros(3)
        self.u = np.zeros(3)
        self.x_r = np.zeros(12)
        self.r = np.zeros(3)
        self.kz = np.zeros((3, 3))
