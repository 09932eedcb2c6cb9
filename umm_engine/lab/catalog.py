"""The model lab's effects, one import away: re-exports of the modules that hold them.

- `umm_engine.model.effects` (the package docstring): the one sign convention;
- `umm_engine.model.effects.spec`: how an effect is described (`EffectSpec`, `ParamSpec`, `EffectError`) and the
  lab's shared names (slider modes, effect kinds, output channels);
- `umm_engine.model.effects.builtin`: the catalog of built-in effects (`CATALOG`) and the compiled force-type
  kernel (`effect_forces`, `FORCE_LAYOUT`);
- `umm_engine.model.effects.active`: user-defined effects (`CustomEffect`, `custom_effect`, `EffectSet`, `lookup`);
- `umm_engine.model.effects.plant`: `PlantEffects`, the effects acting on one plant (the engine's one effect
  model), and how each kind of effect reaches the model;
- `umm_engine.lab.lab_model`: `LabModel` (base parameters plus `ActiveEffect`s, the lab's side of them);
- `umm_engine.model.effects.transforms`: the input effects as a series and as a stream (`InputTransform`,
  `InputStream`, `delay_series`, `lag_series`).

``from umm_engine.lab.catalog import X`` keeps working for every name in `__all__`.
"""

from __future__ import annotations

from umm_engine.lab.lab_model import ActiveEffect, LabModel
from umm_engine.model.effects.active import CustomEffect, EffectSet, custom_effect, lookup
from umm_engine.model.effects.builtin import (
    CATALOG,
    EPS_JOINT,
    EPS_SLIDER,
    FORCE_LAYOUT,
    FP_EPS_JOINT,
    FP_EPS_SLIDER,
    N_FORCE,
    effect_forces,
    zero_force_vector,
)
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.effects.spec import (
    CHANNEL_STATE_INDEX,
    CHANNEL_UNITS,
    KINDS,
    SLIDER_MODES,
    EffectError,
    EffectSpec,
    ParamSpec,
)
from umm_engine.model.effects.transforms import InputStream, InputTransform, delay_series, lag_series

__all__ = [
    "CATALOG",
    "CHANNEL_STATE_INDEX",
    "CHANNEL_UNITS",
    "EPS_JOINT",
    "EPS_SLIDER",
    "FORCE_LAYOUT",
    "FP_EPS_JOINT",
    "FP_EPS_SLIDER",
    "KINDS",
    "N_FORCE",
    "SLIDER_MODES",
    "ActiveEffect",
    "CustomEffect",
    "EffectError",
    "EffectSet",
    "EffectSpec",
    "InputStream",
    "InputTransform",
    "LabModel",
    "ParamSpec",
    "PlantEffects",
    "custom_effect",
    "delay_series",
    "effect_forces",
    "lag_series",
    "lookup",
    "zero_force_vector",
]
