"""Compiled (numba) kernels of the plant: eq 10 right-hand side, its Jacobians and RK4 stepping.

Every kernel is a plain Python function wrapped by `numba.njit`; `kernel.py_func` is the slow
reference path used by the tests. State order is the paper's x (eq 12): q_i = x[2i], dq_i = x[2i+1].
`p` is `Params.vector()` (the symbolic model's parameters), `k` is `linear_coefficients(params)`:
[K_z, K_a, K_b, K_za, B_z, B_a, B_b, B_p, B_s + mu_fs m_s g].
"""

from __future__ import annotations

import numba
import numpy as np

from umm_engine import _generated as _gen

_jit = numba.njit(cache=True, nogil=True)

mass_matrix = _jit(_gen.mass_matrix)
coriolis = _jit(_gen.coriolis)
gravity = _jit(_gen.gravity)
end_effector = _jit(_gen.end_effector)
kinetic_energy = _jit(_gen.kinetic_energy)
potential_energy = _jit(_gen.potential_energy)
d_mass_a = _jit(_gen.d_mass_a)
d_coriolis_dq = _jit(_gen.d_coriolis_dq)
d_coriolis_ddq = _jit(_gen.d_coriolis_ddq)
d_gravity_dq = _jit(_gen.d_gravity_dq)
dynamics = _jit(_gen.dynamics)

SLIDER_FORCE = 0  # slider driven by the force f_s (eq 10)
SLIDER_KINEMATIC = 1  # slider acceleration imposed (stepper / measured position); f_s is the reaction


@_jit
def linear_forces(q, dq, k, out):
    """F_K + F_B + F_fri of eq 10 (the paper's F_B puts the pendulum damping's reaction in the alpha row)."""
    out[0] = k[0] * q[0] + k[4] * dq[0]
    out[1] = k[1] * q[1] + k[3] * q[0] + k[5] * dq[1] + k[7] * (dq[3] + dq[4])
    out[2] = k[2] * q[2] + k[6] * dq[2]
    out[3] = k[7] * dq[3]
    out[4] = k[7] * dq[4]
    out[5] = k[8] * dq[5]
    return out


@_jit
def _cholesky_solve(a, b, n, out):
    """Solve a[:n,:n] y = b[:n] for SPD a (in place on a copy-free work matrix `a`)."""
    for j in range(n):
        s = a[j, j]
        for m in range(j):
            s -= a[j, m] * a[j, m]
        d = np.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for m in range(j):
                s -= a[i, m] * a[j, m]
            a[i, j] = s / d
    for i in range(n):
        s = b[i]
        for m in range(i):
            s -= a[i, m] * out[m]
        out[i] = s / a[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for m in range(i + 1, n):
            s -= a[m, i] * out[m]
        out[i] = s / a[i, i]
    return out


@_jit
def accelerations(x, u, q_ext, K_ext, mode, slider_acc, p, k, work_m, work_v, ddq):
    """Generalised accelerations ddq (eq 10); returns the slider force f_s acting.

    mode SLIDER_FORCE: f_s = u[2]. mode SLIDER_KINEMATIC: ddp_s = slider_acc is imposed and the
    returned f_s is the force the drive must exert. q_ext are extra generalised forces (effects,
    disturbances) added to the right-hand side; K_ext (6x6) an extra linear stiffness, -K_ext q.
    work_m (6x6) and work_v (5x6) are scratch space, so the hot path allocates nothing.
    """
    q = work_v[0]
    dq = work_v[1]
    h = work_v[2]
    rhs = work_v[3]
    m6 = work_v[4]
    for i in range(6):
        q[i] = x[2 * i]
        dq[i] = x[2 * i + 1]
    dynamics(q, dq, p, work_m, h)
    linear_forces(q, dq, k, rhs)
    for i in range(6):
        acc = q_ext[i] - h[i] - rhs[i]
        for j in range(6):
            acc -= K_ext[i, j] * q[j]
        rhs[i] = acc
    rhs[3] += u[0]
    rhs[4] += u[1]
    if mode == SLIDER_FORCE:
        rhs[5] += u[2]
        _cholesky_solve(work_m, rhs, 6, ddq)
        return u[2]
    # Kinematic slider: move the known acceleration to the right, solve the 5 others, then row 6.
    for i in range(6):
        m6[i] = work_m[5, i]
    for i in range(5):
        rhs[i] -= work_m[i, 5] * slider_acc
    _cholesky_solve(work_m, rhs, 5, ddq)
    ddq[5] = slider_acc
    f = -rhs[5]
    for i in range(6):
        f += m6[i] * ddq[i]
    return f


@_jit
def derivative(x, u, q_ext, K_ext, mode, slider_acc, p, k, work_m, work_v, ddq, dx):
    """dx/dt = f(x, u) of eq 12; returns the slider force acting."""
    f = accelerations(x, u, q_ext, K_ext, mode, slider_acc, p, k, work_m, work_v, ddq)
    for i in range(6):
        dx[2 * i] = x[2 * i + 1]
        dx[2 * i + 1] = ddq[i]
    return f


@_jit
def stepper_acceleration(dp_s, v_cmd, tau_v, a_max):
    """Velocity-mode stepper: first-order velocity tracking with bounded acceleration."""
    a = (v_cmd - dp_s) / tau_v
    if a > a_max:
        return a_max
    if a < -a_max:
        return -a_max
    return a


@_jit
def rk4(x, u, q_ext, K_ext, mode, v_cmd, tau_v, a_max, p, k, dt, n_steps):
    """Advance x in place by n_steps classical RK4 steps of dt with u held (ZOH).

    In SLIDER_KINEMATIC mode the stepper tracks v_cmd; returns the mean slider force over the interval.
    """
    work_m = np.empty((6, 6))
    work_v = np.empty((5, 6))
    ddq = np.empty(6)
    k1 = np.empty(12)
    k2 = np.empty(12)
    k3 = np.empty(12)
    k4 = np.empty(12)
    xs = np.empty(12)
    f_sum = 0.0
    for _ in range(n_steps):
        a = stepper_acceleration(x[11], v_cmd, tau_v, a_max)
        f1 = derivative(x, u, q_ext, K_ext, mode, a, p, k, work_m, work_v, ddq, k1)
        for i in range(12):
            xs[i] = x[i] + 0.5 * dt * k1[i]
        a = stepper_acceleration(xs[11], v_cmd, tau_v, a_max)
        f2 = derivative(xs, u, q_ext, K_ext, mode, a, p, k, work_m, work_v, ddq, k2)
        for i in range(12):
            xs[i] = x[i] + 0.5 * dt * k2[i]
        a = stepper_acceleration(xs[11], v_cmd, tau_v, a_max)
        f3 = derivative(xs, u, q_ext, K_ext, mode, a, p, k, work_m, work_v, ddq, k3)
        for i in range(12):
            xs[i] = x[i] + dt * k3[i]
        a = stepper_acceleration(xs[11], v_cmd, tau_v, a_max)
        f4 = derivative(xs, u, q_ext, K_ext, mode, a, p, k, work_m, work_v, ddq, k4)
        for i in range(12):
            x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        f_sum += (f1 + 2.0 * f2 + 2.0 * f3 + f4) / 6.0
    return f_sum / n_steps


@_jit
def jacobians(x, u, q_ext, K_ext, p, k, A, B):
    """Analytic A = df/dx and B = df/du of eq 12 (force-driven slider), written into A (12x12), B (12x3)."""
    work_m = np.empty((6, 6))
    work_v = np.empty((5, 6))
    ddq = np.empty(6)
    accelerations(x, u, q_ext, K_ext, SLIDER_FORCE, 0.0, p, k, work_m, work_v, ddq)
    q = np.empty(6)
    dq = np.empty(6)
    for i in range(6):
        q[i] = x[2 * i]
        dq[i] = x[2 * i + 1]
    M = mass_matrix(q, p, np.empty((6, 6)))
    # d(rhs)/dq and d(rhs)/ddq where M ddq = rhs(q, dq): d ddq = M^-1 (d rhs - dM/dq ddq).
    Jq = d_mass_a(q, ddq, p, np.empty((6, 6)))
    Jq += d_coriolis_dq(q, dq, p, np.empty((6, 6)))
    Jq += d_gravity_dq(q, p, np.empty((6, 6)))
    Jq += K_ext
    Jd = d_coriolis_ddq(q, dq, p, np.empty((6, 6)))
    Jq[0, 0] += k[0]
    Jq[1, 1] += k[1]
    Jq[1, 0] += k[3]
    Jq[2, 2] += k[2]
    Jd[0, 0] += k[4]
    Jd[1, 1] += k[5]
    Jd[1, 3] += k[7]
    Jd[1, 4] += k[7]
    Jd[2, 2] += k[6]
    Jd[3, 3] += k[7]
    Jd[4, 4] += k[7]
    Jd[5, 5] += k[8]
    Minv = np.linalg.inv(M)
    dq_dq = -Minv @ Jq
    dq_ddq = -Minv @ Jd
    A[:, :] = 0.0
    B[:, :] = 0.0
    for i in range(6):
        A[2 * i, 2 * i + 1] = 1.0
        for j in range(6):
            A[2 * i + 1, 2 * j] = dq_dq[i, j]
            A[2 * i + 1, 2 * j + 1] = dq_ddq[i, j]
        for j in range(3):
            B[2 * i + 1, j] = Minv[i, 3 + j]
