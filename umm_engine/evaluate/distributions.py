"""Parameter distributions of a sweep spec: uniform, (truncated) normal, choice or fixed, bounds-checked.

A distribution is read from a TOML/JSON table (`{dist = "uniform", low = 0.8, high = 1.2}`; a bare number means
"fixed") against the quantity's allowed range, and samples with a caller's numpy Generator, so a sweep's draws
follow from its seed alone. Every refusal is a `FieldError` naming the field, the value and what is allowed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from umm_engine.errors import FieldError

KINDS = ("uniform", "normal", "choice", "fixed")
#: The keys each kind takes (dist itself aside); normal's low/high truncate it (default: the quantity's bounds).
KEYS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std", "low", "high"),
    "choice": ("values",),
    "fixed": ("value",),
}
MAX_CHOICES = 10_000
_NORMAL_ROUNDS = 200  #: rejection rounds of the truncated normal before it gives up


@dataclass(frozen=True)
class Bounds:
    """What a quantity allows: [lower, upper] in `unit`; `integer` for whole numbers (a noise seed)."""

    lower: float
    upper: float
    unit: str = ""
    integer: bool = False

    def text(self) -> str:
        kind = "an integer" if self.integer else "a number"
        return f"{kind} in [{self.lower:g}, {self.upper:g}]{' ' + self.unit if self.unit else ''}"


@dataclass(frozen=True)
class Distribution:
    """One quantity's distribution; `sample(rng, n)` draws n values (floats, or whole numbers when integer)."""

    dist: str
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple[float, ...] = ()
    integer: bool = False

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n draws from this distribution (uniform integers are inclusive of both ends)."""
        if self.dist == "fixed":
            return np.full(n, self.values[0], dtype=float)
        if self.dist == "choice":
            return np.asarray(self.values, dtype=float)[rng.integers(0, len(self.values), size=n)]
        if self.dist == "uniform":
            if self.integer:
                return rng.integers(int(self.low), int(self.high), size=n, endpoint=True).astype(float)
            return rng.uniform(self.low, self.high, size=n)
        out = np.empty(0)
        for _ in range(_NORMAL_ROUNDS):  # truncated normal by rejection: every draw inside [low, high]
            x = rng.normal(self.mean, self.std, size=max(n, 16))
            out = np.concatenate([out, x[(x >= self.low) & (x <= self.high)]])
            if len(out) >= n:
                return out[:n]
        raise FieldError("dist", f"normal(mean {self.mean}, std {self.std}) rarely falls in [{self.low}, {self.high}]")

    def describe(self) -> str:
        """One line: `uniform [0.8, 1.2]`, `normal(0, 0.02) in [-0.1, 0.1]`, `choice of 3`, `fixed 1`."""
        if self.dist == "fixed":
            return f"fixed {self.values[0]:g}"
        if self.dist == "choice":
            return f"choice of {list(self.values)}"
        if self.dist == "uniform":
            return f"uniform [{self.low:g}, {self.high:g}]"
        return f"normal({self.mean:g}, {self.std:g}) in [{self.low:g}, {self.high:g}]"


def _number(field: str, value: object, bounds: Bounds) -> float:
    """A value inside the bounds, as a float; FieldError naming the field otherwise."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
    v = float(value) if ok else math.nan
    if not (ok and math.isfinite(v) and bounds.lower <= v <= bounds.upper) or (bounds.integer and v != int(v)):
        raise FieldError(field, f"{field} = {value!r}: allowed {bounds.text()}")
    return v


def parse_distribution(field: str, raw: object, bounds: Bounds) -> Distribution:
    """The distribution of `raw` (a table with `dist`, or a bare number: fixed), every value inside `bounds`."""
    if not isinstance(raw, Mapping):
        return Distribution("fixed", values=(_number(field, raw, bounds),), integer=bounds.integer)
    kind = raw.get("dist")
    if kind not in KINDS:
        raise FieldError(f"{field}.dist", f"{field}.dist = {kind!r}: allowed {list(KINDS)}")
    unknown = sorted(set(raw) - {"dist", *KEYS[kind]})
    if unknown:
        raise FieldError(f"{field}.{unknown[0]}", f"{field}.{unknown[0]}: not a key of {kind!r}; allowed {KEYS[kind]}")
    need = {"uniform": ("low", "high"), "normal": ("mean", "std"), "choice": ("values",), "fixed": ("value",)}[kind]
    for key in need:
        if key not in raw:
            raise FieldError(f"{field}.{key}", f"{field}.{key}: missing; a {kind!r} distribution needs {list(need)}")
    if kind == "fixed":
        return Distribution("fixed", values=(_number(f"{field}.value", raw["value"], bounds),), integer=bounds.integer)
    if kind == "choice":
        vals = raw["values"]
        if not isinstance(vals, (list, tuple)) or not 1 <= len(vals) <= MAX_CHOICES:
            raise FieldError(f"{field}.values", f"{field}.values = {vals!r}: allowed a list of 1..{MAX_CHOICES} values")
        return Distribution(
            "choice",
            values=tuple(_number(f"{field}.values[{i}]", v, bounds) for i, v in enumerate(vals)),
            integer=bounds.integer,
        )
    if kind == "uniform":
        low, high = _number(f"{field}.low", raw["low"], bounds), _number(f"{field}.high", raw["high"], bounds)
        if not low <= high:
            raise FieldError(f"{field}.high", f"{field}.high = {high:g}: must be >= low = {low:g}")
        return Distribution("uniform", low=low, high=high, integer=bounds.integer)
    if bounds.integer:
        raise FieldError(f"{field}.dist", f"{field}.dist = 'normal': an integer quantity takes uniform, choice, fixed")
    low = _number(f"{field}.low", raw.get("low", bounds.lower), bounds)
    high = _number(f"{field}.high", raw.get("high", bounds.upper), bounds)
    if not low < high:
        raise FieldError(f"{field}.high", f"{field}.high = {high:g}: must be > low = {low:g}")
    mean = _number(f"{field}.mean", raw["mean"], Bounds(low, high, bounds.unit))
    std = raw["std"]
    if isinstance(std, bool) or not isinstance(std, (int, float)) or not (math.isfinite(std) and std > 0):
        raise FieldError(f"{field}.std", f"{field}.std = {std!r}: allowed a number > 0 {bounds.unit}".rstrip())
    return Distribution("normal", low=low, high=high, mean=mean, std=float(std))


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator of quantity `name` under the sweep seed: its own stream, so adding a quantity to a spec never
    changes another's draws."""
    tag = int.from_bytes(name.encode()[:32].ljust(32, b"\0"), "little")
    return np.random.default_rng([seed, tag])
