"""The model lab's catalog of built-in physical effects (`CATALOG`) and the compiled force-type kernel.

Every effect is a candidate explanation for what the nominal model (eq 10, Table 1) misses; each entry is
an `EffectSpec` (umm_engine.model.effects.spec). How an active set of them reaches the model:
`umm_engine.model.effects.plant`.

Sign convention: the one of the package (umm_engine.model.effects): ``F_eff`` on the LEFT-hand side of
eq 10, so a positive friction opposes the motion. Smooth sign: ``sgn(v) ~ tanh(v / eps)`` with
``eps = 0.01 rad/s`` for the joints and ``0.001 m/s`` for the slider. The pendulum friction acts on the theta
rows only (a joint torque in a relative coordinate does virtual work on theta_pk alone; the paper's viscous
F_B also puts B_p in the alpha row, the catalog entry follows the issue's table and does not).

The force-type effects (coulomb frictions, cubic and cross stiffness, quadratic damping) compile into a
fixed-layout parameter vector (layout `FORCE_LAYOUT`, built by `PlantEffects.force_vector()`) read by the
numba kernel `effect_forces(x, fp, out)`, which the replay kernel calls inside every RK4 stage.
"""

from __future__ import annotations

import numba
import numpy as np

from umm_engine.model.effects.spec import SLIDER_MODES, EffectSpec, ParamSpec

#: Smooth-sign rates: tanh(v / eps).
EPS_JOINT = 0.01  #: rad/s
EPS_SLIDER = 0.001  #: m/s

_BOTH = SLIDER_MODES

CATALOG: dict[str, EffectSpec] = {
    s.name: s
    for s in (
        EffectSpec(
            "pendulum_coulomb_friction",
            "dry (Coulomb) friction in both pendulum joints: F_eff on theta_pk = torque * tanh(dtheta_pk / 0.01)",
            (ParamSpec("torque", "N m", 0.0, 0.5, 0.0, 0.01),),
            "pendulum swings die out linearly rather than exponentially and stop short, off the equilibrium; the "
            "theta residual correlates with sign(dtheta) and is largest after the impulses, at small amplitudes",
            _BOTH,
            "force",
        ),
        EffectSpec(
            "slider_coulomb_friction",
            "dry friction on the slider rail: F_eff on p_s = force * tanh(dp_s / 0.001)",
            (ParamSpec("force", "N", 0.0, 50.0, 0.0, 1.0),),
            "p_s lags the model during moves and stops early (a dead band); the residual on p_s follows "
            "sign(dp_s). Only with the slider force-driven: a kinematic (imposed) slider hides it",
            ("force",),
            "force",
        ),
        EffectSpec(
            "cubic_stiffness_z",
            "hardening/softening cable stiffness in p_mz: F_eff on p_mz = k3 p_mz^3",
            (ParamSpec("k3", "N/m^3", -1e9, 1e9, 0.0, 5e6),),
            "the p_mz frequency depends on amplitude (higher for hardening k3 > 0 at large swings); the residual "
            "grows with |p_mz|^3 and has power at three times the p_mz mode frequency",
            _BOTH,
            "force",
        ),
        EffectSpec(
            "cubic_stiffness_alpha",
            "amplitude-dependent tilt stiffness about X: F_eff on alpha_m = k3 alpha_m^3",
            (ParamSpec("k3", "N m/rad^3", -1e7, 1e7, 0.0, 2e4),),
            "the alpha_m frequency and static tilt depend on amplitude: the residual grows with |alpha_m|^3, "
            "largest at large slider offsets and swings",
            _BOTH,
            "force",
        ),
        EffectSpec(
            "cross_stiffness_z_beta",
            "a cable coupling between translation p_mz and tilt beta_m: F_eff on p_mz += k beta_m, on beta_m += k p_mz",
            (ParamSpec("k", "N/rad", -2000.0, 2000.0, 0.0, 20.0),),
            "beta_m responds at the p_mz mode frequency (and p_mz at the beta mode); the beta_m residual "
            "correlates with p_mz",
            _BOTH,
            "force",
        ),
        EffectSpec(
            "quadratic_damping_z",
            "velocity-squared (aerodynamic/material) damping in p_mz: F_eff on p_mz = c |dp_mz| dp_mz",
            (ParamSpec("c", "N s^2/m^2", 0.0, 1e5, 0.0, 100.0),),
            "large p_mz oscillations decay faster than the model's, small ones as the model; the residual is "
            "at the p_mz mode and scales with amplitude squared",
            _BOTH,
            "force",
        ),
        EffectSpec(
            "input_delay",
            "the commanded torques (and f_s in force mode) act `delay` later (bus and servo latency)",
            (ParamSpec("delay", "s", 0.0, 0.1, 0.0, 0.01),),
            "the model responds early: the residual looks like the derivative of the response, with phase "
            "lag growing linearly with frequency; largest just after the torque impulses",
            _BOTH,
            "input",
        ),
        EffectSpec(
            "actuator_lag",
            "the servo torque follows the command through a first-order lag 1/(tau s + 1)",
            (ParamSpec("tau", "s", 0.0, 0.2, 0.0, 0.01),),
            "the response to torque impulses is smaller and later than the model's, high frequencies most: "
            "a low-pass signature on the pendulum channels",
            _BOTH,
            "input",
        ),
        EffectSpec(
            "torque_gain_error",
            "the servo torque constant is off: applied pendulum torque = gain * commanded",
            (ParamSpec("gain", "-", 0.2, 3.0, 1.0, 0.9),),
            "the torque-driven response is scaled: the pendulum residual is proportional to the model's "
            "pendulum response to the torques, in phase, at every frequency",
            _BOTH,
            "input",
        ),
        EffectSpec(
            "payload_mass_error",
            "the load on the slider differs from the stated one: m_s -> m_s + delta_mass (I_s scales with it)",
            (ParamSpec("delta_mass", "kg", -1.3, 3.0, 0.0, 0.2),),
            "platform tilt (alpha_m) and p_mz during slider moves and at the parked offsets are off in "
            "proportion to the slider's acceleration and offset; the mode frequencies shift slightly",
            _BOTH,
            "params",
        ),
        EffectSpec(
            "stiffness_scale",
            "the cable stiffnesses differ from Table 1: K_z, K_a, K_b multiplied by scale_z, scale_alpha, scale_beta",
            (
                ParamSpec("scale_z", "-", 0.2, 5.0, 1.0, 0.9),
                ParamSpec("scale_alpha", "-", 0.2, 5.0, 1.0, 0.9),
                ParamSpec("scale_beta", "-", 0.2, 5.0, 1.0, 0.9),
            ),
            "a mode frequency is off: the residual grows over each free oscillation as model and data drift "
            "out of phase (a beat), and the static tilt under the slider's offset is off",
            _BOTH,
            "params",
        ),
        EffectSpec(
            "sensor_bias",
            "a constant offset on each measured channel (encoder zero, estimator bias): measured = true + offset",
            (
                ParamSpec("p_mz", "m", -0.01, 0.01, 0.0, 1e-4),
                ParamSpec("alpha_m", "rad", -0.1, 0.1, 0.0, 1e-3),
                ParamSpec("beta_m", "rad", -0.05, 0.05, 0.0, 1e-4),
                ParamSpec("theta_p1", "rad", -0.2, 0.2, 0.0, 1e-3),
                ParamSpec("theta_p2", "rad", -0.2, 0.2, 0.0, 1e-3),
                ParamSpec("p_s", "m", -0.02, 0.02, 0.0, 1e-4),
            ),
            "a constant residual on a channel (non-zero mean) that nothing dynamic explains; a p_s offset in "
            "kinematic mode shows as a static tilt error proportional to the slider's moment",
            _BOTH,
            "output",
        ),
    )
}

#: Where each force-type parameter sits in `PlantEffects.force_vector()`.
FORCE_LAYOUT = {
    ("pendulum_coulomb_friction", "torque"): 0,
    ("slider_coulomb_friction", "force"): 1,
    ("cubic_stiffness_z", "k3"): 2,
    ("cubic_stiffness_alpha", "k3"): 3,
    ("cross_stiffness_z_beta", "k"): 4,
    ("quadratic_damping_z", "c"): 5,
}
FP_EPS_JOINT = 6
FP_EPS_SLIDER = 7
N_FORCE = 8


@numba.njit(cache=True, nogil=True)
def effect_forces(x, fp, out):
    """F_eff (6,) of the compiled force-type effects at state x (LEFT-hand side of eq 10; subtract it)."""
    v_z = x[1]
    out[0] = fp[2] * x[0] ** 3 + fp[4] * x[4] + fp[5] * abs(v_z) * v_z
    out[1] = fp[3] * x[2] ** 3
    out[2] = fp[4] * x[0]
    out[3] = fp[0] * np.tanh(x[7] / fp[6])
    out[4] = fp[0] * np.tanh(x[9] / fp[6])
    out[5] = fp[1] * np.tanh(x[11] / fp[7])
    return out


def zero_force_vector() -> np.ndarray:
    fp = np.zeros(N_FORCE)
    fp[FP_EPS_JOINT] = EPS_JOINT
    fp[FP_EPS_SLIDER] = EPS_SLIDER
    return fp
