"""`PlantEffects`: the effects acting on one plant, and how each kind reaches the model.

The one effect model of the engine: the physical `Model` (umm_engine.model.dynamics), the simulator and
`SimPlant`, the lab's `LabModel` (replay, fitting, diagnosis), the synthesiser and the rig emulator all
take their effects from a `PlantEffects`, in the sign convention of the package docstring
(umm_engine.model.effects: F_eff on the left-hand side of eq 10). It holds active effects (`ActiveEffect`:
catalog or user) and an extra constant stiffness K (6x6 on q, e.g. the off-centre cable coupling):

(a) force-type effects (coulomb frictions, cubic and cross stiffness, quadratic damping) compile into a
    fixed-layout vector `force_vector()` (layout `FORCE_LAYOUT`) read by the numba kernel
    `effect_forces(x, fp, out)`, evaluated at every RK4 stage state; user effects add their F_eff in Python
    (`generalized_force`) or, where numba compiles them, as one cfunc the replay kernels call
    (`compiled_user`, its parameters `user_vector()`: umm_engine.model.effects.compiled). The constant
    stiffness K adds K q on the left, compiled into the kernels (K_ext);
(b) `payload_mass_error` and `stiffness_scale` change the parameters (`params(base)`:
    `Params.with_load(load + delta_mass)`, which scales I_s with m_s; K_z, K_a, K_b times the scales);
(c) `torque_gain_error`, `actuator_lag`, `input_delay` transform the sampled commands into the per-sample
    value that acts, held over the sample as the rig holds its commands (`inputs`: an `InputTransform`,
    umm_engine.model.effects.transforms, as a series for a record or a stream sample by sample);
(d) `sensor_bias` adds its offsets to what the sensors report (`transform_outputs`, `measure`):
    measured = true + offset.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from umm_engine.model.effects.active import ActiveEffect, as_active, lookup
from umm_engine.model.effects.builtin import FORCE_LAYOUT, N_FORCE, effect_forces, zero_force_vector
from umm_engine.model.effects.spec import CHANNEL_STATE_INDEX, EffectError
from umm_engine.model.effects.transforms import InputStream, InputTransform
from umm_engine.model.params import Params

if TYPE_CHECKING:
    from umm_engine.model.effects.compiled import CompiledForce


def stiffness_matrix(K: object, what: str = "stiffness") -> tuple[tuple[float, ...], ...]:
    """K as a 6x6 tuple (a 3x3 K acts on [p_mz, alpha_m, beta_m]); () when K is empty or all zero."""
    if K is None or (isinstance(K, (tuple, list)) and len(K) == 0):
        return ()
    A = np.asarray(K, dtype=float)
    if A.shape == (3, 3):
        A = np.pad(A, ((0, 3), (0, 3)))
    if A.shape != (6, 6) or not np.all(np.isfinite(A)):
        raise EffectError(f"{what}: shape {A.shape}, must be a finite 6x6 (or 3x3 on p_mz, alpha_m, beta_m) matrix")
    if not np.any(A):
        return ()
    return tuple(tuple(float(v) for v in row) for row in A)


@dataclass(frozen=True)
class PlantEffects:
    """Active effects plus an extra constant stiffness K (6x6, left-hand side +K q); see the module docstring."""

    active: tuple[ActiveEffect, ...] = ()
    stiffness: tuple[tuple[float, ...], ...] = ()  #: K, 6x6 (a 3x3 is placed on p_mz, alpha_m, beta_m)
    _fp: np.ndarray = field(init=False, repr=False, compare=False)
    _K: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        active = tuple(as_active(e) for e in self.active)
        names = [e.name for e in active]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise EffectError(f"effect(s) {dup} given more than once; give each effect once with all its values")
        object.__setattr__(self, "active", active)
        object.__setattr__(self, "stiffness", stiffness_matrix(self.stiffness))
        fp = zero_force_vector()
        for (name, param), i in FORCE_LAYOUT.items():
            e = self.effect(name)
            if e is not None:
                fp[i] = e.values[param]
        object.__setattr__(self, "_fp", fp)
        K = np.asarray(self.stiffness, dtype=float) if self.stiffness else np.zeros((6, 6))
        object.__setattr__(self, "_K", K)

    @classmethod
    def of(cls, effects: PlantEffects | Iterable | None = None) -> PlantEffects:
        """`effects` as PlantEffects: itself, or an iterable of active effects (ActiveEffect, name, (name, values))."""
        if effects is None:
            return cls()
        return effects if isinstance(effects, PlantEffects) else cls(tuple(effects))

    def effect(self, name: str) -> ActiveEffect | None:
        for e in self.active:
            if e.name == name:
                return e
        return None

    def value(self, name: str, param: str) -> float:
        """A parameter's value (its off value when the effect is not active)."""
        e = self.effect(name)
        return e.values[param] if e is not None else float(lookup(name).param(param).off)

    def without_params(self) -> PlantEffects:
        """These effects less the parameter changes (b), which a `Model` takes as its parameters."""
        return PlantEffects(tuple(e for e in self.active if e.kind != "params"), self.stiffness)

    # -- (a) forces and the constant stiffness
    @property
    def K(self) -> np.ndarray:
        """The extra constant stiffness (6x6; shared, do not modify), for the kernels' K_ext."""
        return self._K

    def force_vector(self) -> np.ndarray:
        """The compiled force-type parameters (a new vector, layout FORCE_LAYOUT, then the smoothing eps)."""
        return self._fp.copy()

    @property
    def custom(self) -> tuple[ActiveEffect, ...]:
        """The active user effects (evaluated in Python)."""
        return tuple(e for e in self.active if e.custom is not None)

    @cached_property
    def compiled_user(self) -> CompiledForce:
        """The active user effects as one compiled force for the replay kernels (`ok` False: `why`)."""
        from umm_engine.model.effects.compiled import NONE_COMPILED  # numba's cfunc machinery: only when asked

        customs = tuple(e.custom for e in self.custom)
        return customs[0].compiled_forces(customs) if customs else NONE_COMPILED

    def user_vector(self) -> np.ndarray:
        """The active user effects' parameter values in the layout `compiled_user` reads (a new vector)."""
        from umm_engine.model.effects.compiled import user_layout

        active = self.custom
        return user_layout([e.custom for e in active], [e.values for e in active])

    @property
    def has_forces(self) -> bool:
        """True when some force-type or user effect acts (the compiled kernels alone do not cover the plant)."""
        return bool(np.any(self._fp[: N_FORCE - 2] != 0.0)) or bool(self.custom)

    def generalized_force(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """F_eff (6,) of the force-type and user effects at (t, x, u), left-hand side of eq 10 (K q not included)."""
        x = np.ascontiguousarray(x, dtype=float)
        f = effect_forces(x, self._fp, np.empty(6))
        for e in self.custom:
            f = f + e.custom(t, x, u, e.values)
        return f

    # -- (b) parameter changes
    def params(self, base: Params) -> Params:
        """`base` with payload_mass_error and stiffness_scale applied."""
        p = base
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

    @property
    def has_params(self) -> bool:
        """True when a parameter-changing effect is active with a value other than off."""
        return any(e.kind == "params" and e.values != e.spec.off_values() for e in self.active)

    # -- (c) inputs
    @cached_property  # the effects are frozen: built once (the simulator asks before every run)
    def inputs(self) -> InputTransform:
        """The input effects as one transform (gain, lag, delay)."""
        return InputTransform(
            self.value("torque_gain_error", "gain"),
            self.value("actuator_lag", "tau"),
            self.value("input_delay", "delay"),
        )

    def transform_inputs(self, t: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Acting per-sample inputs (N, 3) [tau_p1, tau_p2, f_s] from the commanded ones (a new array)."""
        u = np.asarray(inputs, dtype=float)
        if u.ndim != 2 or u.shape[1] != 3:
            raise EffectError(f"transform_inputs: inputs of shape {u.shape}, must be (N, 3) [tau_p1, tau_p2, f_s]")
        return self.inputs.series(t, u)

    def input_stream(self, Ts: float, initial: np.ndarray | None = None) -> InputStream:
        """The input effects sample by sample at period Ts (before the first sample the command was `initial`)."""
        return self.inputs.stream(Ts, initial)

    # -- (d) outputs
    def bias(self) -> dict[str, float]:
        """The sensor offsets that are not zero, per channel."""
        e = self.effect("sensor_bias")
        return {} if e is None else {k: v for k, v in e.values.items() if v != 0.0}

    def transform_outputs(self, outputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Outputs as the sensors report them (sensor_bias added to the channels it names)."""
        b = self.bias()
        return {k: (np.asarray(v) + b[k] if k in b else np.asarray(v)) for k, v in outputs.items()}

    def measure(self, x: np.ndarray) -> np.ndarray:
        """The state x (12,) as the sensors report it (sensor_bias on its channels' positions)."""
        b = self.bias()
        if not b:
            return x
        y = np.array(x, dtype=float)
        for name, v in b.items():
            y[CHANNEL_STATE_INDEX[name]] += v
        return y

    @cached_property
    def per_sample(self) -> bool:
        """True when input or sensor effects act (applied per sample, outside the compiled closed loop)."""
        return not self.inputs.identity or bool(self.bias())
