"""The slider's PI controller (eq 27) and the paper's open-loop baseline built on it (Sec. 4.1).

Open loop means: the slider runs the same PI as the MPC+PI (K_pi = [K_i, K_p] on p_s_ref - p_s) and the
pendulums get no input at all (tau = 0: they hang passively). With zero pendulum torque the only consistent
operating point is the "plumb" equilibrium (pendulums vertical, the cables carry the slider's moment).
"""

from __future__ import annotations

import numpy as np

from umm_engine.control.law import AffineLaw
from umm_engine.model.equilibrium import Equilibrium, Policy

#: How a printed integral gain acts per controller sample (see `integral_scale`).
INTEGRATORS = ("sum", "time")


def integral_scale(mode: str, Ts: float) -> float:
    """Per-sample factor on a printed integral gain.

    "sum": the gain multiplies z(k+1) = z(k) + e(k) as eq 14 writes it (units of the gain: per sample);
    "time": the gain multiplies the time integral, approximated by Ts sum e (units: per second).
    """
    if mode == "sum":
        return 1.0
    if mode == "time":
        return float(Ts)
    raise ValueError(f"integrator = {mode!r}: allowed {list(INTEGRATORS)}")


def pi_gains(K_pi: tuple[float, float], pi_integral: str, Ts: float) -> tuple[float, float]:
    """(per-sample gain on the slider integrator z_3, proportional gain on p_s_ref - p_s) for K_pi = [K_i, K_p].

    Eq 27 writes the PI as K_pi [sum_0^k (p_s_ref - p_s); p_s_ref - p_s], so K_pi[0] = K_i multiplies the sum and
    K_pi[1] = K_p the error; units N/m (K_p) and N/(m sample) or N/(m s) (K_i, per `pi_integral`).
    """
    K_i, K_p = (float(v) for v in K_pi)
    return K_i * integral_scale(pi_integral, Ts), K_p


def open_loop_law(
    eq: Equilibrium, K_pi: tuple[float, float], f_max: float, *, pi_integral: str, Ts: float = 0.01
) -> AffineLaw:
    """The open-loop baseline: slider PI only, pendulum torques fixed at zero (bounds [0, 0]).

    `eq` must be the plumb equilibrium (zero holding torque), else the pendulums could not stay at x_r.
    """
    if eq.policy is not Policy.PLUMB:
        raise ValueError(
            f"policy = {eq.policy.value!r}: the open loop leaves the pendulums passive, "
            f"so its operating point must use policy 'plumb'"
        )
    kz, ke = pi_gains(K_pi, pi_integral, Ts)
    Kz = np.zeros((3, 3))
    Ke = np.zeros((3, 3))
    Kz[2, 2] = kz
    Ke[2, 2] = ke
    u_r = eq.u_r.copy()
    u_r[:2] = 0.0
    f_max = float(f_max)
    return AffineLaw(
        x_r=eq.x_r.copy(),
        u_r=u_r,
        r=eq.r,
        Kx=np.zeros((3, 12)),
        Kz=Kz,
        Ke=Ke,
        u_min=np.array([0.0, 0.0, -f_max]),
        u_max=np.array([0.0, 0.0, f_max]),
        Ts=Ts,
    )
