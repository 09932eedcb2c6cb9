"""Remote tuning: which preset fields an operator may change, their checks, and applying a change.

A change is a mapping of field name to value; `apply_tuning` returns a new frozen preset (the old one is
untouched) or raises FieldError (a ValueError whose `.field` names the field; the message says the value and
what is allowed). Whether the result is *stable* is judged by building its `GainSchedule` over the travel
(schedule.py), not here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace

from umm_engine.control.presets import LQRIPreset, MPCCPreset, MPCIPreset, MPCPIPreset, OpenLoopPreset, Preset
from umm_engine.errors import FieldError

#: Field -> what it is, per preset kind (the lengths follow from the kind).
FIELDS: dict[str, str] = {
    "Q": "state-weight diagonal (>= 0; 12 values, 10 for mpc-pi)",
    "R": "input-weight diagonal (> 0; 3 values, 2 for mpc-pi)",
    "P": "terminal-weight diagonal (>= 0; as Q), or null for the preset's rule",
    "Np": "prediction horizon, steps of Delta_T (1..50)",
    "Nc": "control horizon, steps (1..Np)",
    "K_fbi": "integral-compensator gains on [theta_p1, theta_p2, p_s] errors (3 values >= 0)",
    "K_pi": "slider PI [K_i, K_p] (N/(m s), N/m; >= 0)",
    "u_max": "input bounds [tau_p1, tau_p2, f_s] (N m, N m, N; > 0, at most 3 N m, 3 N m, 20 N)",
    "Qz": "integrator-weight diagonal of lqr-i (3 values >= 0)",
    "theta_max_deg": "mpc-c: pendulum angle bound |theta_p1|, |theta_p2| over the horizon, deg (0 < value <= 90)",
    "v_max": "mpc-c: slider speed bound |dp_s| over the horizon, m/s (0 < value <= 0.3, the rig's top speed)",
}
_ACCEPTS = {
    MPCIPreset: ("Q", "R", "P", "Np", "Nc", "K_fbi", "u_max"),
    MPCPIPreset: ("Q", "R", "P", "Np", "Nc", "K_fbi", "K_pi", "u_max"),
    OpenLoopPreset: ("K_pi", "u_max"),
    LQRIPreset: ("Q", "R", "Qz", "u_max"),
    MPCCPreset: ("Q", "R", "P", "Np", "Nc", "K_fbi", "u_max", "theta_max_deg", "v_max"),
}
#: Hardware bounds the rig's servos and slider drive allow (MODEL.md: 3 N m pendulum servos).
U_MAX_LIMIT = (3.0, 3.0, 20.0)
MAX_HORIZON = 50
#: mpc-c solves its QP inside the 10 ms tick: 3 Np variables and 8 Np rows; Np = 20 solves in 0.4 ms (p99,
#: benchmarks/bench_qp.py), so 30 keeps the solve well inside the 4 ms budget.
MAX_QP_HORIZON = 30
#: Upper ends of mpc-c's constraint fields (deg, m/s).
THETA_MAX_LIMIT = 90.0
V_MAX_LIMIT = 0.3


def accepted_fields(preset: Preset) -> tuple[str, ...]:
    """The fields this preset's controller kind can tune."""
    return _ACCEPTS[type(preset)]


def tuning_of(preset: Preset) -> dict[str, object]:
    """The current values of every tunable field (JSON-ready)."""
    out: dict[str, object] = {}
    for f in accepted_fields(preset):
        if f == "u_max" and isinstance(preset, OpenLoopPreset):
            out[f] = [0.0, 0.0, preset.f_max]
        else:
            v = getattr(preset, f)
            out[f] = list(v) if isinstance(v, tuple) else v
    return out


def _vector(name: str, value: object, n: int, *, positive: bool = False) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise FieldError(name, f"{name} = {value!r}: must be a list of {n} numbers ({FIELDS[name]})")
    vals = list(value)  # type: ignore[arg-type]
    if len(vals) != n:
        raise FieldError(name, f"{name} = {vals!r}: got {len(vals)} values, need {n} ({FIELDS[name]})")
    out = []
    for i, v in enumerate(vals):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise FieldError(name, f"{name}[{i}] = {v!r}: must be a finite number ({FIELDS[name]})")
        if v < 0 or (positive and v == 0):
            raise FieldError(name, f"{name}[{i}] = {v!r}: must be {'> 0' if positive else '>= 0'} ({FIELDS[name]})")
        out.append(float(v))
    return tuple(out)


def _horizon(name: str, value: object, limit: int = MAX_HORIZON) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= limit:
        extra = " (mpc-c solves a QP of that horizon every tick)" if limit != MAX_HORIZON else ""
        raise FieldError(name, f"{name} = {value!r}: must be an integer in 1..{limit}{extra}")
    return value


def _bounded(name: str, value: object, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and 0 < value <= hi):
        raise FieldError(name, f"{name} = {value!r}: must be a number in (0, {hi:g}] ({FIELDS[name]})")
    return float(value)


def apply_tuning(preset: Preset, changes: Mapping[str, object]) -> Preset:
    """A copy of `preset` with `changes` applied and checked (name "<preset>+tuned")."""
    allowed = accepted_fields(preset)
    for f in changes:
        if f not in allowed:
            raise FieldError(f, f"{f}: not tunable on this controller; allowed {list(allowed)}")
    n_state = len(preset.Q) if hasattr(preset, "Q") else 0
    n_in = len(preset.R) if hasattr(preset, "R") else 0
    new: dict[str, object] = {}
    for f, v in changes.items():
        if f == "Q":
            new[f] = _vector(f, v, n_state)
        elif f == "R":
            new[f] = _vector(f, v, n_in, positive=True)
        elif f == "P":
            new[f] = None if v is None else _vector(f, v, n_state)
        elif f in ("Np", "Nc"):
            new[f] = _horizon(f, v, MAX_QP_HORIZON if isinstance(preset, MPCCPreset) else MAX_HORIZON)
        elif f == "theta_max_deg":
            new[f] = _bounded(f, v, THETA_MAX_LIMIT)
        elif f == "v_max":
            new[f] = _bounded(f, v, V_MAX_LIMIT)
        elif f == "K_fbi":
            new[f] = _vector(f, v, 3)
        elif f == "K_pi":
            new[f] = _vector(f, v, 2)
        elif f == "Qz":
            new[f] = _vector(f, v, 3)
        elif f == "u_max":
            um = _vector(f, v, 3, positive=not isinstance(preset, OpenLoopPreset))
            for i, (a, lim) in enumerate(zip(um, U_MAX_LIMIT, strict=True)):
                if a > lim:
                    raise FieldError("u_max", f"u_max[{i}] = {a!r}: at most {lim} (the rig's limit)")
            if isinstance(preset, OpenLoopPreset):
                if um[0] or um[1]:
                    raise FieldError(
                        "u_max",
                        f"u_max = {list(um)!r}: the open loop applies no pendulum torque, so "
                        "u_max[0] and u_max[1] must be 0",
                    )
                if um[2] <= 0:
                    raise FieldError("u_max", f"u_max[2] = {um[2]!r}: must be > 0 (the slider force bound, N)")
                new["f_max"] = um[2]
            else:
                new[f] = um
    if "Np" in new or "Nc" in new:
        Np = new.get("Np", getattr(preset, "Np", None))
        Nc = new.get("Nc", getattr(preset, "Nc", None))
        if Nc > Np:
            raise FieldError("Nc", f"Nc = {Nc!r}: must be <= Np = {Np!r}")
    name = preset.name if preset.name.endswith("+tuned") else f"{preset.name}+tuned"
    return replace(preset, name=name, **new)
