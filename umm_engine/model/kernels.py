"""Compiled (numba) kernels of the plant: eq 10 right-hand side, its Jacobians and RK4 stepping.

Every kernel is a plain Python function wrapped by `numba.njit`; `kernel.py_func` is the slow
reference path used by the tests. State order is the paper's x (eq 12): q_i = x[2i], dq_i = x[2i+1].
`p` is `Params.vector()` (the symbolic model's parameters), `k` is `linear_coefficients(params)`:
[K_z, K_a, K_b, K_za, B_z, B_a, B_b, B_p, B_s + mu_fs m_s g].
"""

from __future__ import annotations

import numba
import numpy as np

from umm_engine.model import _generated as _gen

_jit = numba.njit(cache=True, nogil=True)
#: The right-hand side's pieces are inlined into their callers (numba-IR inlining): a call between compiled
#: functions passes each array as 7-9 scalars, and at ~100 ns per evaluation the calls cost as much as the
#: arithmetic. Each stays an ordinary compiled function when called from Python (and has its `.py_func`).
#: The one fast-math flag used is "contract" (fused multiply-add, one rounding instead of two, ~15% faster):
#: no "nnan"/"ninf", so NaN and inf propagate as in IEEE arithmetic and divergence checks still see them;
#: no reassociation. Inlined code takes the flags of the function it is inlined into (`_rk4_steps` has them).
_FASTMATH = {"contract"}
_jit_inline = numba.njit(cache=True, nogil=True, inline="always", fastmath=_FASTMATH)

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
dynamics_state = _jit_inline(_gen.dynamics_state)


@_jit
def end_effector_path(X, p, out):
    """End-effector positions p_e (eq 3c) along a trajectory: X (n, 12) states into out (n, 3)."""
    q = np.empty(6)
    e = np.empty(3)
    for s in range(X.shape[0]):
        for i in range(6):
            q[i] = X[s, 2 * i]
        end_effector(q, p, e)
        for i in range(3):
            out[s, i] = e[i]
    return out


SLIDER_FORCE = 0  # slider driven by the force f_s (eq 10)
SLIDER_KINEMATIC = 1  # slider acceleration imposed (stepper / measured position); f_s is the reaction


@_jit_inline
def _linear_force_terms(q0, q1, q2, dq0, dq1, dq2, dq3, dq4, dq5, k):
    """F_K + F_B + F_fri of eq 10 as a 6-tuple, from the entries of q and dq (see `linear_forces`)."""
    return (
        k[0] * q0 + k[4] * dq0,
        k[1] * q1 + k[3] * q0 + k[5] * dq1 + k[7] * (dq3 + dq4),
        k[2] * q2 + k[6] * dq2,
        k[7] * dq3,
        k[7] * dq4,
        k[8] * dq5,
    )


@_jit
def linear_forces(q, dq, k, out):
    """F_K + F_B + F_fri of eq 10 (the paper's F_B puts the pendulum damping's reaction in the alpha row)."""
    f = _linear_force_terms(q[0], q[1], q[2], dq[0], dq[1], dq[2], dq[3], dq[4], dq[5], k)
    for i in range(6):
        out[i] = f[i]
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


@_jit_inline
def _spd_solve_arrow(a, b, n, out):
    """Solve a[:n,:n] y = b[:n] into out for SPD a whose block a[3:n,3:n] is diagonal (n = 4..6).

    a is not changed; out may be b itself. Returns nothing (a returned array costs a reference count).

    That is the structure of M (eq 10): the pendulums and the slider couple with the platform but
    not with one another, so M[3:, 3:] = diag(M33, M44, M55) exactly (`dynamics` writes exact zeros).
    Block elimination of those joints leaves the 3x3 platform Schur complement
    S = A - B D^-1 B', solved by an unrolled LDL' (no square roots). It is a symmetric elimination
    order of an SPD matrix, as stable as the Cholesky factorisation of `_cholesky_solve`.
    """
    s00 = a[0, 0]
    s10 = a[1, 0]
    s11 = a[1, 1]
    s20 = a[2, 0]
    s21 = a[2, 1]
    s22 = a[2, 2]
    r0 = b[0]
    r1 = b[1]
    r2 = b[2]
    for k in range(3, n):
        inv = 1.0 / a[k, k]
        c0 = a[k, 0] * inv
        c1 = a[k, 1] * inv
        c2 = a[k, 2] * inv
        s00 -= c0 * a[k, 0]
        s10 -= c1 * a[k, 0]
        s11 -= c1 * a[k, 1]
        s20 -= c2 * a[k, 0]
        s21 -= c2 * a[k, 1]
        s22 -= c2 * a[k, 2]
        rk = b[k] * inv
        r0 -= a[k, 0] * rk
        r1 -= a[k, 1] * rk
        r2 -= a[k, 2] * rk
    # S = L diag(d0, d1, d2) L'
    i0 = 1.0 / s00
    l10 = s10 * i0
    l20 = s20 * i0
    d1 = s11 - l10 * s10
    i1 = 1.0 / d1
    l21 = (s21 - l20 * s10) * i1
    d2 = s22 - l20 * s20 - l21 * (s21 - l20 * s10)
    z1 = r1 - l10 * r0
    z2 = r2 - l20 * r0 - l21 * z1
    y2 = z2 / d2
    y1 = z1 * i1 - l21 * y2
    y0 = r0 * i0 - l10 * y1 - l20 * y2
    out[0] = y0
    out[1] = y1
    out[2] = y2
    for k in range(3, n):
        out[k] = (b[k] - a[k, 0] * y0 - a[k, 1] * y1 - a[k, 2] * y2) / a[k, k]


@_jit_inline
def accelerations(x, u, q_ext, K_ext, mode, slider_acc, p, k, work_m, work_v, ddq):
    """Generalised accelerations ddq (eq 10); returns the slider force f_s acting.

    mode SLIDER_FORCE: f_s = u[2]. mode SLIDER_KINEMATIC: ddp_s = slider_acc is imposed and the
    returned f_s is the force the drive must exert. q_ext are extra generalised forces (effects,
    disturbances) added to the right-hand side; K_ext (6x6) an extra linear stiffness, -K_ext q.
    work_m (6x6) is scratch space (it holds M(q) on return), so the hot path allocates nothing;
    work_v (5x6) is no longer used (kept for callers). The right-hand side is formed in ddq and
    solved in place.
    """
    h = dynamics_state(x, p, work_m)
    lin = _linear_force_terms(x[0], x[2], x[4], x[1], x[3], x[5], x[7], x[9], x[11], k)
    for i in range(6):
        acc = q_ext[i] - h[i] - lin[i]
        for j in range(6):
            acc -= K_ext[i, j] * x[2 * j]
        ddq[i] = acc
    ddq[3] += u[0]
    ddq[4] += u[1]
    if mode == SLIDER_FORCE:
        ddq[5] += u[2]
        _spd_solve_arrow(work_m, ddq, 6, ddq)
        return u[2]
    # Kinematic slider: move the known acceleration to the right, solve the 5 others, then row 6.
    r5 = ddq[5]
    for i in range(5):
        ddq[i] -= work_m[i, 5] * slider_acc
    _spd_solve_arrow(work_m, ddq, 5, ddq)
    ddq[5] = slider_acc
    f = -r5
    for i in range(6):
        f += work_m[5, i] * ddq[i]
    return f


@_jit_inline
def derivative(x, u, q_ext, K_ext, mode, slider_acc, p, k, work_m, work_v, ddq, dx):
    """dx/dt = f(x, u) of eq 12; returns the slider force acting."""
    f = accelerations(x, u, q_ext, K_ext, mode, slider_acc, p, k, work_m, work_v, ddq)
    for i in range(6):
        dx[2 * i] = x[2 * i + 1]
        dx[2 * i + 1] = ddq[i]
    return f


@_jit_inline
def stepper_acceleration(dp_s, v_s_cmd, tau_v, a_max):
    """Velocity-mode stepper: first-order velocity tracking with bounded acceleration."""
    a = (v_s_cmd - dp_s) / tau_v
    if a > a_max:
        return a_max
    if a < -a_max:
        return -a_max
    return a


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _rk4_steps(x, u, q_ext, K_ext, mode, v_s_cmd, tau_v, a_max, p, k, dt, n_steps):
    """`rk4` for one slider mode; called with mode a compile-time constant (see `rk4`)."""
    work_m = np.empty((6, 6))
    work_v = np.empty((5, 6))
    ddq = np.empty(6)
    k_stage = np.empty(12)  # the current stage's derivative
    k_sum = np.empty(12)  # k1 + 2 k2 + 2 k3 so far
    xs = np.empty(12)
    f_sum = 0.0
    for _ in range(n_steps):
        # Stages 1-4 through one call site, so the inlined right-hand side appears once in the compiled
        # loop; the sums are formed in the order of x + dt/6 (k1 + 2 k2 + 2 k3 + k4).
        for i in range(12):
            xs[i] = x[i]
        f_step = 0.0
        for stage in range(4):
            a = stepper_acceleration(xs[11], v_s_cmd, tau_v, a_max)
            f = derivative(xs, u, q_ext, K_ext, mode, a, p, k, work_m, work_v, ddq, k_stage)
            if stage == 0:
                for i in range(12):
                    k_sum[i] = k_stage[i]
                    xs[i] = x[i] + 0.5 * dt * k_stage[i]
                f_step = f
            elif stage < 3:
                for i in range(12):
                    k_sum[i] += 2.0 * k_stage[i]
                    xs[i] = x[i] + (0.5 * dt if stage == 1 else dt) * k_stage[i]
                f_step += 2.0 * f
            else:
                for i in range(12):
                    x[i] += dt / 6.0 * (k_sum[i] + k_stage[i])
                f_step += f
        f_sum += f_step / 6.0
    return f_sum / n_steps


@_jit
def rk4(x, u, q_ext, K_ext, mode, v_s_cmd, tau_v, a_max, p, k, dt, n_steps):
    """Advance x in place by n_steps classical RK4 steps of dt with u held (ZOH).

    In SLIDER_KINEMATIC mode the stepper tracks v_s_cmd; returns the mean slider force over the interval.
    Each mode is compiled separately (the constant argument specialises `_rk4_steps`): with both
    slider branches in one loop the compiler keeps reference counting that costs ~40% more per step.
    """
    if mode == SLIDER_FORCE:
        return _rk4_steps(x, u, q_ext, K_ext, SLIDER_FORCE, v_s_cmd, tau_v, a_max, p, k, dt, n_steps)
    return _rk4_steps(x, u, q_ext, K_ext, SLIDER_KINEMATIC, v_s_cmd, tau_v, a_max, p, k, dt, n_steps)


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
