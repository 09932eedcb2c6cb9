"""`LabModel`, the model the lab replays: base parameters plus active effects (`ActiveEffect`).

How a set of active effects reaches the model (`LabModel`):

(a) force-type effects (coulomb frictions, cubic and cross stiffness, quadratic damping) compile into a
    fixed-layout vector `LabModel.force_vector()` (layout `FORCE_LAYOUT`) read by the numba kernel
    `effect_forces(x, fp, out)`, which the replay kernel calls inside every RK4 stage;
(b) `payload_mass_error` and `stiffness_scale` change the parameters (`LabModel.params()`:
    `Params.with_load(load + delta_mass)`, which scales I_s with m_s; K_z, K_a, K_b times the scales);
(c) `input_delay`, `actuator_lag`, `torque_gain_error` transform the measured input series
    (`LabModel.transform_inputs`), sample by sample, into the per-sample value that acts (held over the
    sample, as the rig holds its commands):
    - delay d: linear interpolation of the samples at ``t_k - d`` (before the first sample: the first
      value). For a zero-order-hold input this is exactly the mean of the delayed signal over
      ``[t_k, t_k + Ts)``, so the impulse each sample delivers is exact for any d, fractional or not;
    - lag tau: 1/(tau s + 1) discretised exactly for a ZOH input, ``y[k+1] = a y[k] + (1 - a) u[k]``,
      ``a = exp(-Ts / tau)``, starting settled at ``y[0] = u[0]``; the value held over the sample is the
      exact mean of the continuous lagged torque over it, ``u[k] + (y[k] - u[k]) (tau / Ts) (1 - a)``;
    - gain: the pendulum torques times gain (f_s untouched).
    Order: gain, lag, delay (all linear and time-invariant; they commute up to the start-up sample).
    Delay applies to the torques and to f_s (f_s only matters in force mode); lag and gain to the torques.
(d) `sensor_bias` adds its offsets to the model's outputs (`LabModel.transform_outputs`): measured =
    true + offset. An offset on p_s in kinematic mode, where p_s is imposed, means the true slider
    position is measured - offset: the replay imposes that.

An active user effect carries its `CustomEffect` (`ActiveEffect.custom`, umm_engine.model.effects.active), so a
`LabModel` needs nothing more.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.model.effects.active import ActiveEffect, CustomEffect, as_active, lookup
from umm_engine.model.effects.builtin import FORCE_LAYOUT, effect_forces, zero_force_vector
from umm_engine.model.effects.spec import EffectError, ParamSpec
from umm_engine.model.effects.transforms import delay_series, lag_series
from umm_engine.model.params import Params


@dataclass(frozen=True, eq=False)
class LabModel:
    """The model the lab replays: base parameters, an optional extra cable coupling, active effects."""

    base: Params
    effects: tuple[ActiveEffect, ...] = ()
    #: Extra constant stiffness (3x3) on [p_mz, alpha_m, beta_m], e.g. the off-centre cable coupling.
    coupling: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        effects = tuple(as_active(e) for e in self.effects)
        object.__setattr__(self, "effects", effects)
        names = [e.name for e in effects]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise EffectError(f"effect(s) {dup} given more than once; give each effect once with all its values")
        if self.coupling:
            C = np.asarray(self.coupling, dtype=float)
            if C.shape != (3, 3) or not np.all(np.isfinite(C)):
                raise EffectError(f"coupling: shape {C.shape}, must be a finite 3x3 matrix")
            object.__setattr__(self, "coupling", tuple(tuple(float(v) for v in row) for row in C))
        self.params()  # validates the parameter changes against the base (e.g. load + delta_mass >= 0)

    # -- construction
    @classmethod
    def for_measurement(cls, meas, base: Params | None = None, effects: Sequence = ()) -> LabModel:
        """The nominal model of a measurement: `base` (Table 1) with its stated load and in-plane position.

        The in-plane position changes K_z, K_a, K_b and adds the cable coupling (umm_engine.model.stiffness).
        """
        from umm_engine.model.params import table1
        from umm_engine.model.stiffness import params_at, stiffness_at

        base = base or table1()
        if meas.load_mass_kg is not None:
            base = base.with_load(meas.load_mass_kg)
        coupling: tuple = ()
        if meas.p_mx is not None or meas.p_my is not None:
            px = base.p_mx if meas.p_mx is None else meas.p_mx
            py = base.p_my if meas.p_my is None else meas.p_my
            if (px, py) != (0.0, 0.0):
                C = stiffness_at(base, px, py).coupling
                coupling = tuple(tuple(float(v) for v in row) for row in C)
            base = params_at(base, px, py)
        return cls(base, tuple(effects), coupling)

    def with_effect(self, name: str | ActiveEffect | CustomEffect, **values: float) -> LabModel:
        """A copy with effect `name` set to `values` (replacing it if already active).

        `name` is a catalog effect, a user effect already active in this model, a `CustomEffect` or an
        `ActiveEffect` (then `values` are ignored).
        """
        if isinstance(name, ActiveEffect):
            new = name
        elif isinstance(name, CustomEffect):
            new = name.activate(**values)
        else:
            active = self.effect(name)
            new = ActiveEffect(name, values, custom=active.custom if active is not None else None)
        rest = tuple(e for e in self.effects if e.name != new.name)
        return LabModel(self.base, (*rest, new), self.coupling)

    def without(self, name: str) -> LabModel:
        return LabModel(self.base, tuple(e for e in self.effects if e.name != name), self.coupling)

    def effect(self, name: str) -> ActiveEffect | None:
        for e in self.effects:
            if e.name == name:
                return e
        return None

    def value(self, name: str, param: str) -> float:
        """A parameter's value (its off value when the effect is not active)."""
        e = self.effect(name)
        return e.values[param] if e is not None else float(lookup(name).param(param).off)

    # -- fitting helpers
    def free_parameters(self) -> list[tuple[str, ParamSpec]]:
        """(effect name, ParamSpec) of every parameter of the active effects, in order."""
        return [(e.name, p) for e in self.effects for p in e.spec.params]

    def vector(self) -> np.ndarray:
        return np.array([self.value(n, p.name) for n, p in self.free_parameters()])

    def with_vector(self, theta: Sequence[float]) -> LabModel:
        """A copy with the active effects' parameters set from `theta` (order of `free_parameters`)."""
        theta = list(theta)
        if len(theta) != len(self.free_parameters()):
            raise EffectError(f"with_vector: {len(theta)} values for {len(self.free_parameters())} parameters")
        out, i = [], 0
        for e in self.effects:
            n = len(e.spec.params)
            out.append(
                ActiveEffect(e.name, dict(zip(e.spec.param_names, theta[i : i + n], strict=True)), custom=e.custom)
            )
            i += n
        return LabModel(self.base, tuple(out), self.coupling)

    def effects_dict(self) -> dict[str, dict[str, float]]:
        return {e.name: dict(e.values) for e in self.effects}

    # -- (b) parameter changes
    def params(self) -> Params:
        """Base parameters with payload_mass_error and stiffness_scale applied."""
        p = self.base
        e = self.effect("payload_mass_error")
        if e is not None and e.values["delta_mass"] != 0.0:
            load = p.load_mass + e.values["delta_mass"]
            if load < 0:
                raise EffectError(
                    f"effect 'payload_mass_error': parameter 'delta_mass' = {e.values['delta_mass']!r} kg would make "
                    f"the load {load:.4g} kg; allowed [{-p.load_mass:g}, 3] kg for a load of {p.load_mass:g} kg"
                )
            p = p.with_load(load)
        e = self.effect("stiffness_scale")
        if e is not None:
            v = e.values
            p = p.replace(K_z=p.K_z * v["scale_z"], K_a=p.K_a * v["scale_alpha"], K_b=p.K_b * v["scale_beta"])
        return p

    def K_ext(self) -> np.ndarray:
        """The extra constant stiffness (6x6) on q (the coupling), for the kernels."""
        K = np.zeros((6, 6))
        if self.coupling:
            K[:3, :3] = np.asarray(self.coupling)
        return K

    # -- (a) compiled force-type effects
    def force_vector(self) -> np.ndarray:
        """The compiled parameter vector of the force-type effects (layout FORCE_LAYOUT, then the eps)."""
        fp = zero_force_vector()
        for (name, param), i in FORCE_LAYOUT.items():
            e = self.effect(name)
            if e is not None:
                fp[i] = e.values[param]
        return fp

    @property
    def custom_effects(self) -> tuple[ActiveEffect, ...]:
        return tuple(e for e in self.effects if e.custom is not None)

    @property
    def compiled(self) -> bool:
        """True when the compiled replay covers every effect (no user effect)."""
        return not self.custom_effects

    def generalized_force(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Total F_eff (6,) of the force-type and user effects at (t, x, u), left-hand side of eq 10."""
        x = np.ascontiguousarray(x, dtype=float)
        f = effect_forces(x, self.force_vector(), np.empty(6))
        for e in self.custom_effects:
            f = f + e.custom(t, x, u, e.values)
        return f

    # -- (c) inputs
    def transform_inputs(self, t: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Acting per-sample inputs (N, 3) [tau_p1, tau_p2, f_s] from the measured (commanded) ones."""
        u = np.array(inputs, dtype=float)
        if u.ndim != 2 or u.shape[1] != 3:
            raise EffectError(f"transform_inputs: inputs of shape {u.shape}, must be (N, 3) [tau_p1, tau_p2, f_s]")
        t = np.asarray(t, dtype=float)
        gain = self.value("torque_gain_error", "gain")
        if gain != 1.0:
            u[:, :2] *= gain
        tau = self.value("actuator_lag", "tau")
        if tau > 0:
            for j in (0, 1):
                u[:, j] = lag_series(t, u[:, j], tau)
        delay = self.value("input_delay", "delay")
        if delay > 0:
            for j in (0, 1, 2):
                u[:, j] = delay_series(t, u[:, j], delay)
        return u

    # -- (d) outputs
    def bias(self) -> dict[str, float]:
        e = self.effect("sensor_bias")
        return {} if e is None else {k: v for k, v in e.values.items() if v != 0.0}

    def transform_outputs(self, outputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Model outputs as the sensors report them (sensor_bias added to the channels it names)."""
        b = self.bias()
        return {k: (np.asarray(v) + b[k] if k in b else np.asarray(v)) for k, v in outputs.items()}

    def describe(self) -> dict[str, object]:
        return {"effects": self.effects_dict(), "coupling": [list(r) for r in self.coupling] or None}
