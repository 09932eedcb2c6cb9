"""UMM physical parameters (Table 1) as a frozen, validated dataclass loaded from TOML."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np

Vec3 = tuple[float, float, float]


class ParameterError(ValueError):
    """A parameter value is invalid; the message names the field, the value and what is allowed."""


@dataclass(frozen=True)
class Params:
    """Physical parameters of the UMM in SI units (names follow Table 1 of the paper)."""

    l_fl: float  #: frame length along X, m
    l_fh: float  #: frame height along Y, m
    l_bl: float  #: platform length along X, m
    l_bw: float  #: platform width along Z, m
    l_bh: float  #: platform height along Y, m
    p_mx: float  #: in-plane platform position X, m
    p_my: float  #: in-plane platform position Y, m
    m_m: float  #: platform mass, kg
    I_m: Vec3  #: platform principal inertia (X, Y, Z), kg m^2
    m_p: tuple[float, float]  #: pendulum masses, kg
    I_p: tuple[float, float]  #: pendulum inertias about their X axis, kg m^2
    r_p01: Vec3  #: pendulum 1 joint in the platform frame, m
    r_p02: Vec3  #: pendulum 2 joint in the platform frame, m
    r_pc0: Vec3  #: pendulum COM from its joint, m
    slider_mass: float  #: slider carriage mass, kg
    load_mass: float  #: load mass, kg
    I_s: Vec3  #: slider+load inertia (X, Y, Z), kg m^2
    r_s0: Vec3  #: slider COM at p_s = 0 in the platform frame, m
    travel: float  #: slider travel limit |p_s|, m
    K_z: float  #: N/m
    K_a: float  #: N m/rad
    K_b: float  #: N m/rad
    K_za: float  #: N (multiplies p_mz in the alpha row)
    B_z: float  #: N s/m
    B_a: float  #: N m s/rad
    B_b: float  #: N m s/rad
    B_p: float  #: N m s/rad
    B_s: float  #: N s/m
    mu_fs: float  #: slider friction coefficient, 1
    g: float  #: gravity, m/s^2

    def __post_init__(self) -> None:
        for name, n in _TUPLE_LENGTHS.items():
            value = getattr(self, name)
            if not isinstance(value, tuple) or len(value) != n:
                raise ParameterError(f"parameter {name!r} = {value!r}: must be a list of {n} numbers")
        for f in fields(self):
            value = getattr(self, f.name)
            for v in value if isinstance(value, tuple) else (value,):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ParameterError(f"parameter {f.name!r} = {value!r}: must be a finite number")
        positive = (
            "l_fl",
            "l_fh",
            "l_bl",
            "l_bw",
            "l_bh",
            "m_m",
            "m_p",
            "I_m",
            "I_p",
            "I_s",
            "slider_mass",
            "travel",
            "g",
        )
        for name in positive:
            value = getattr(self, name)
            if any(v <= 0 for v in (value if isinstance(value, tuple) else (value,))):
                raise ParameterError(f"parameter {name!r} = {value!r}: must be > 0")
        non_negative = ("load_mass", "K_z", "K_a", "K_b", "B_z", "B_a", "B_b", "B_p", "B_s", "mu_fs")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ParameterError(f"parameter {name!r} = {getattr(self, name)!r}: must be >= 0")

    @property
    def m_s(self) -> float:
        """Slider plus load mass, kg (2.121 kg nominal)."""
        return self.slider_mass + self.load_mass

    @property
    def slider_drag(self) -> float:
        """Total viscous coefficient on the slider, B_s + mu_fs m_s g, N s/m (eq 10, 11)."""
        return self.B_s + self.mu_fs * self.m_s * self.g

    def with_load(self, load_mass: float) -> Params:
        """The same rig carrying another load (Sec. 4.3); I_s scales with m_s (same load shape)."""
        scale = (self.slider_mass + load_mass) / self.m_s
        return replace(self, load_mass=float(load_mass), I_s=tuple(v * scale for v in self.I_s))

    def replace(self, **changes: object) -> Params:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def undamped(self) -> Params:
        """Every damping and friction term off (for energy checks)."""
        return replace(self, B_z=0.0, B_a=0.0, B_b=0.0, B_p=0.0, B_s=0.0, mu_fs=0.0)

    def vector(self) -> np.ndarray:
        """Flat float vector in the order of `umm_engine.model._generated.PARAM_NAMES`."""
        from umm_engine.model._generated import PARAM_NAMES

        flat = self.flat()
        return np.array([flat[n] for n in PARAM_NAMES], dtype=float)

    def flat(self) -> dict[str, float]:
        """Scalar view with the symbol names used by the symbolic model."""
        out: dict[str, float] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                suffixes = ("x", "y", "z") if len(value) == 3 else ("1", "2")
                for s, v in zip(suffixes, value, strict=True):
                    out[f"{f.name}_{s}"] = float(v)
            else:
                out[f.name] = float(value)
        out["m_s"] = self.m_s
        return out


_TUPLE_LENGTHS = {"I_m": 3, "I_s": 3, "r_p01": 3, "r_p02": 3, "r_pc0": 3, "r_s0": 3, "m_p": 2, "I_p": 2}


def _coerce(name: str, value: object) -> object:
    if isinstance(value, list):
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise ParameterError(f"parameter {name!r} = {value!r}: must be a list of numbers")
        return tuple(float(v) for v in value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"parameter {name!r} = {value!r}: must be a number")
    return float(value)


def load_params(path: str | Path | None = None) -> Params:
    """Load parameters from a TOML file (default: the Table 1 file shipped with the package)."""
    if path is None:
        text = resources.files("umm_engine.model").joinpath("params.toml").read_text()
    else:
        text = Path(path).read_text()
    data = tomllib.loads(text)
    flat: dict[str, object] = {}
    for section in data.values():
        if not isinstance(section, dict):
            raise ParameterError("parameter file: every value must sit in a [section]")
        for key, value in section.items():
            if key in flat:
                raise ParameterError(f"parameter {key!r} is given twice in the parameter file")
            flat[key] = _coerce(key, value)
    names = {f.name for f in fields(Params)}
    unknown = sorted(set(flat) - names)
    missing = sorted(names - set(flat))
    if unknown:
        raise ParameterError(f"unknown parameter(s) {unknown}; allowed: {sorted(names)}")
    if missing:
        raise ParameterError(f"missing parameter(s) {missing}")
    return Params(**flat)  # type: ignore[arg-type]


def table1() -> Params:
    """The paper's Table 1 parameters."""
    return load_params()
