"""Robustness variants of the scorecard: what the true plant (or its sensors) does that the controller's model
does not know. Each variant changes the plant only; the controller is always designed on the nominal model.

nominal; stiffness +-20 % (the catalog's `stiffness_scale` on K_z, K_a, K_b); 0.7 kg of extra load on the slider
(Sec. 4.3's load, `Params.with_load`); a 20 ms input delay (the catalog's `input_delay`: the plant then runs on
the simulator's Python reference path); sensor noise (SimSettings.noise_scale = 1, for scenarios without noise
of their own); 1 N of dry friction on the slider rail (the lab catalog's `slider_coulomb_friction`, only where
the slider is force-driven: an imposed stepper motion hides it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType

from umm_engine.model.dynamics import Model
from umm_engine.model.effects.active import ActiveEffect
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.params import Params
from umm_engine.sim.scenarios import LOAD2_KG
from umm_engine.sim.settings import SimSettings

STIFFNESS_DELTA = 0.2  #: +-20 % cable stiffness
INPUT_DELAY_S = 0.02  #: s
SLIDER_FRICTION_N = 1.0  #: N, the catalog's typical value
NOISE_SCALE = 1.0  #: times DEFAULT_NOISE_STD


@dataclass(frozen=True)
class Variant:
    """A change of the true plant: catalog effects, extra load, sensor noise."""

    name: str
    description: str
    effects: tuple[ActiveEffect, ...] = ()
    extra_load_kg: float = 0.0
    noise_scale: float | None = None  #: None: the scenario's own noise
    force_slider_only: bool = False  #: the effect acts only on a force-driven slider

    def applies_to(self, slider: str, scenario_noise: float) -> bool:
        """False where the variant would not change the run (noise on a noisy scenario, rail friction under a
        stepper)."""
        if self.force_slider_only and slider != "force":
            return False
        return not (self.noise_scale is not None and scenario_noise >= self.noise_scale)

    def plant_model(self, params: Params, stiffness: tuple[tuple[float, ...], ...] = ()) -> Model:
        """The true plant: `params` (and the extra constant stiffness, e.g. the off-centre couplings) changed by
        this variant."""
        effects = PlantEffects(self.effects, stiffness)
        p = effects.params(params)
        if self.extra_load_kg:
            p = p.with_load(p.load_mass + self.extra_load_kg)
        return Model(p, effects.without_params())

    def settings(self, base: SimSettings) -> SimSettings:
        """The run's settings with this variant's sensor noise."""
        return base if self.noise_scale is None else dataclasses.replace(base, noise_scale=self.noise_scale)


def stiffness_effect(scale: float) -> ActiveEffect:
    """The catalog's `stiffness_scale` with one scale on K_z, K_a and K_b."""
    return ActiveEffect("stiffness_scale", {"scale_z": scale, "scale_alpha": scale, "scale_beta": scale})


#: The variants by name (read-only), in the order the scorecard lists them.
VARIANTS: MappingProxyType[str, Variant] = MappingProxyType(
    {
        v.name: v
        for v in (
            Variant("nominal", "the plant is the scenario's"),
            Variant(
                "stiffness+20",
                "cable stiffnesses K_z, K_a, K_b +20 %",
                (stiffness_effect(1 + STIFFNESS_DELTA),),
            ),
            Variant(
                "stiffness-20",
                "cable stiffnesses K_z, K_a, K_b -20 %",
                (stiffness_effect(1 - STIFFNESS_DELTA),),
            ),
            Variant(
                "load+0.7kg",
                f"{LOAD2_KG} kg more load on the slider, unknown to the controller",
                extra_load_kg=LOAD2_KG,
            ),
            Variant(
                "delay-20ms",
                f"the inputs act {1e3 * INPUT_DELAY_S:.0f} ms late (catalog input_delay)",
                (ActiveEffect("input_delay", {"delay": INPUT_DELAY_S}),),
            ),
            Variant(
                "noise", f"sensor noise {NOISE_SCALE:g} x the default standard deviations", noise_scale=NOISE_SCALE
            ),
            Variant(
                "slider-friction",
                f"{SLIDER_FRICTION_N:g} N dry friction on the slider rail (catalog slider_coulomb_friction)",
                (ActiveEffect("slider_coulomb_friction", {"force": SLIDER_FRICTION_N}),),
                force_slider_only=True,
            ),
        )
    }
)


def variant(name: str) -> Variant:
    """The variant called `name`; ValueError naming it and the allowed names."""
    if name not in VARIANTS:
        raise ValueError(f"variant = {name!r}: allowed {list(VARIANTS)}")
    return VARIANTS[name]
