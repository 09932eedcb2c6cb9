"""`LabModel`, the model the lab replays: base parameters, active effects (`ActiveEffect`), the cable coupling.

The effects are the engine's one effect model (`PlantEffects`, umm_engine.model.effects.plant, which says
how each kind reaches the model and the sign convention): `LabModel.effects_model` holds them with the
coupling as their constant stiffness, and the physics methods here (`params`, `force_vector`,
`generalized_force`, `transform_inputs`, `bias`, `transform_outputs`, `K_ext`) are its. What `LabModel`
adds is the lab's side: the nominal model of a measurement (`for_measurement`), editing the active set
(`with_effect`, `without`), the fitting vector (`free_parameters`, `vector`, `with_vector`), and the
physical `Model` of the same plant (`model()`: what the simulator and the rig emulator run).

The replay applies the input effects to the measured input series (`transform_inputs`, the series form
of `InputTransform`: gain, lag, delay, each held over the sample as the rig holds its commands). An offset
on p_s in kinematic mode, where p_s is imposed, means the true slider position is measured - offset: the
replay imposes that. An active user effect carries its `CustomEffect` (`ActiveEffect.custom`,
umm_engine.model.effects.active), so a `LabModel` needs nothing more.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from umm_engine.model.dynamics import Model
from umm_engine.model.effects.active import ActiveEffect, CustomEffect
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.effects.spec import EffectError, ParamSpec
from umm_engine.model.params import Params


@dataclass(frozen=True, eq=False)
class LabModel:
    """The model the lab replays: base parameters, an optional extra cable coupling, active effects."""

    base: Params
    effects: tuple[ActiveEffect, ...] = ()
    #: Extra constant stiffness (3x3) on [p_mz, alpha_m, beta_m], e.g. the off-centre cable coupling.
    coupling: tuple[tuple[float, ...], ...] = ()
    effects_model: PlantEffects = field(init=False, repr=False)  #: the effects, coupling as their stiffness

    def __post_init__(self) -> None:
        coupling: tuple = ()
        if self.coupling:
            C = np.asarray(self.coupling, dtype=float)
            if C.shape != (3, 3) or not np.all(np.isfinite(C)):
                raise EffectError(f"coupling: shape {C.shape}, must be a finite 3x3 matrix")
            coupling = tuple(tuple(float(v) for v in row) for row in C)
            object.__setattr__(self, "coupling", coupling)
        plant = PlantEffects(tuple(self.effects), coupling)  # checks each effect and that none repeats
        object.__setattr__(self, "effects", plant.active)
        object.__setattr__(self, "effects_model", plant)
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
        return self.effects_model.effect(name)

    def value(self, name: str, param: str) -> float:
        """A parameter's value (its off value when the effect is not active)."""
        return self.effects_model.value(name, param)

    def model(self) -> Model:
        """The physical model of this plant (parameters changed, forces, coupling, input and sensor effects)."""
        return Model(self.params(), self.effects_model.without_params())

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

    # -- the physics: the effects model's
    def params(self) -> Params:
        """Base parameters with payload_mass_error and stiffness_scale applied."""
        return self.effects_model.params(self.base)

    def K_ext(self) -> np.ndarray:
        """The extra constant stiffness (6x6) on q (the coupling), for the kernels (a new array)."""
        return self.effects_model.K.copy()

    def force_vector(self) -> np.ndarray:
        """The compiled parameter vector of the force-type effects (layout FORCE_LAYOUT, then the eps)."""
        return self.effects_model.force_vector()

    @property
    def custom_effects(self) -> tuple[ActiveEffect, ...]:
        return self.effects_model.custom

    @property
    def compiled(self) -> bool:
        """True when the compiled replay covers every effect (every user effect compiles: model.effects.compiled)."""
        return self.effects_model.compiled_user.ok

    def generalized_force(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Total F_eff (6,) of the force-type and user effects at (t, x, u), left-hand side of eq 10."""
        return self.effects_model.generalized_force(t, x, u)

    def transform_inputs(self, t: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Acting per-sample inputs (N, 3) [tau_p1, tau_p2, f_s] from the measured (commanded) ones."""
        return self.effects_model.transform_inputs(t, inputs)

    def bias(self) -> dict[str, float]:
        return self.effects_model.bias()

    def transform_outputs(self, outputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Model outputs as the sensors report them (sensor_bias added to the channels it names)."""
        return self.effects_model.transform_outputs(outputs)

    def describe(self) -> dict[str, object]:
        return {"effects": self.effects_dict(), "coupling": [list(r) for r in self.coupling] or None}
