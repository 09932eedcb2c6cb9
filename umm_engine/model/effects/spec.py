"""How the model lab describes an effect: `EffectSpec` and its parameters (`ParamSpec`), `EffectError`.

Each entry of the catalog (`umm_engine.model.effects.builtin.CATALOG`) and each user effect
(`umm_engine.model.effects.active.CustomEffect.spec`) is an `EffectSpec`: a one-line physical meaning, its
parameters (`ParamSpec`: unit, bounds, the "off" value that makes it vanish, a typical value used as initial
guess and scale), the residual signature it leaves and the slider modes in which it is visible. Also the
names shared by the lab: slider modes, effect kinds, the output channels and their place in the state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

SLIDER_MODES = ("kinematic", "force")
#: Output channels and their units (what sensor_bias can offset).
CHANNEL_UNITS = {"p_mz": "m", "alpha_m": "rad", "beta_m": "rad", "theta_p1": "rad", "theta_p2": "rad", "p_s": "m"}
#: Index of each output channel in the state x of eq 12.
CHANNEL_STATE_INDEX = {"p_mz": 0, "alpha_m": 2, "beta_m": 4, "theta_p1": 6, "theta_p2": 8, "p_s": 10}
KINDS = ("force", "params", "input", "output", "custom")


class EffectError(ValueError):
    """An effect or one of its values is invalid; the message names the effect, parameter, value and range."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of an effect."""

    name: str
    unit: str
    lower: float  #: smallest allowed value
    upper: float  #: largest allowed value
    off: float  #: the value at which the effect vanishes
    typical: float  #: a value at which the effect matters on the rig: initial guess; |typical - off| is the scale

    def __post_init__(self) -> None:
        for key in ("lower", "upper", "off", "typical"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise EffectError(f"parameter {self.name!r}: {key} = {v!r} must be a number")
        if not self.lower <= self.off <= self.upper or not self.lower <= self.typical <= self.upper:
            raise EffectError(
                f"parameter {self.name!r}: need lower <= off, typical <= upper, got "
                f"[{self.lower}, {self.upper}], off {self.off}, typical {self.typical}"
            )

    @property
    def scale(self) -> float:
        """Magnitude for normalising this parameter in a fit."""
        return abs(self.typical - self.off) or 1.0

    def check(self, effect: str, value: object) -> float:
        """The value as a float, or EffectError naming effect, parameter, value and the allowed range."""
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise EffectError(
                f"effect {effect!r}: parameter {self.name!r} = {value!r}: must be a number "
                f"({self.unit}) in [{self.lower:g}, {self.upper:g}]"
            )
        v = float(value)
        if not (math.isfinite(v) and self.lower <= v <= self.upper):
            raise EffectError(
                f"effect {effect!r}: parameter {self.name!r} = {v!r} {self.unit} is outside the "
                f"allowed range [{self.lower:g}, {self.upper:g}] {self.unit}"
            )
        return v


@dataclass(frozen=True)
class EffectSpec:
    """A catalog entry (or the description of a user effect)."""

    name: str
    meaning: str  #: one line, physical
    params: tuple[ParamSpec, ...]
    signature: str  #: the residual signature it leaves
    visible_in: tuple[str, ...]  #: slider modes in which it shows in the measured channels
    kind: str  #: "force" | "params" | "input" | "output" | "custom"

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def param(self, name: str) -> ParamSpec:
        for p in self.params:
            if p.name == name:
                return p
        raise EffectError(f"effect {self.name!r}: no parameter {name!r}; allowed {list(self.param_names)}")

    def off_values(self) -> dict[str, float]:
        return {p.name: float(p.off) for p in self.params}

    def typical_values(self) -> dict[str, float]:
        return {p.name: float(p.typical) for p in self.params}

    def visible(self, slider_mode: str) -> bool:
        return slider_mode in self.visible_in

    def validate(self, values: Mapping[str, object]) -> dict[str, float]:
        """Every parameter's value (missing ones at their off value), each checked against its bounds."""
        unknown = sorted(set(values) - set(self.param_names))
        if unknown:
            raise EffectError(f"effect {self.name!r}: unknown parameter(s) {unknown}; allowed {list(self.param_names)}")
        return {p.name: p.check(self.name, values.get(p.name, p.off)) for p in self.params}

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "meaning": self.meaning,
            "kind": self.kind,
            "signature": self.signature,
            "visible_in": list(self.visible_in),
            "params": [
                {"name": p.name, "unit": p.unit, "lower": p.lower, "upper": p.upper, "off": p.off, "typical": p.typical}
                for p in self.params
            ],
        }
