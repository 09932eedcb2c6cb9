"""User effects compiled for the replay kernels: one numba `cfunc` of a fixed signature per set of user effects.

A user effect (`CustomEffect`, umm_engine.model.effects.active) is ``func(t, x, u, p) -> F_eff (6,)`` with ``p``
a dict of its parameter values (``p["k"]``). numba compiles ``func`` unchanged (``error_model="numpy"``: a
division by zero gives inf, as numpy does on the Python path): ``p`` becomes a numpy record whose fields are
the effect's parameters, so ``p["k"]`` is a field load, resolved at compile time. A wrapper adds the forces
of all the model's user effects into ``out`` and is compiled as a `cfunc` of the one signature `USER_SIGNATURE`
``(t, x, u, p, out) -> None`` (``p``: the effects' parameter values one after another, `user_layout`). The
replay kernels take that cfunc as a first-class function argument, so they are compiled (and cached) once for
every user effect; a model without user effects passes `NO_USER_FORCE`.

Before it is used, the compiled effect is checked against the Python function at a few probe states (shape
(6,), values equal to 1e-12 relative); an effect numba cannot compile, or that disagrees, is not compiled and
`CompiledForce.why` says why (the replay then runs its Python path). The compiled forms are kept on the
`CustomEffect` (`compiled_effect`, `compiled_forces`): built once per effect and per set, never globally.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
from numba import types

if TYPE_CHECKING:
    from umm_engine.model.effects.active import CustomEffect

_ARRAY = types.float64[::1]
#: The one signature of a compiled set of user effects: (t, x (12,), u (3,), p (n,), out (6,)) -> None, out += F_eff.
USER_SIGNATURE = types.void(types.float64, _ARRAY, _ARRAY, _ARRAY, _ARRAY)
#: Relative agreement demanded between the compiled and the Python effect at the probe states.
PROBE_RTOL = 1e-12
_PROBES = 4


@numba.cfunc(USER_SIGNATURE, cache=True)
def NO_USER_FORCE(t, x, u, p, out):
    """No user effect: adds nothing (what the replay kernels get for a model without user effects)."""
    return


@dataclass(frozen=True, eq=False)
class CompiledEffect:
    """One user effect compiled by numba (`jit`, taking a record of `dtype` as p), or why it is not (`why`)."""

    jit: object | None
    dtype: np.dtype | None
    why: str = ""


@dataclass(frozen=True, eq=False)
class CompiledForce:
    """A set of user effects as one cfunc of `USER_SIGNATURE` (`func`), or None and the reason (`why`)."""

    func: object | None
    why: str = ""

    @property
    def ok(self) -> bool:
        return self.func is not None


NONE_COMPILED = CompiledForce(NO_USER_FORCE)


def user_slots(effect: CustomEffect) -> int:
    """Slots of `effect` in the parameter vector: one per parameter (one unused slot when it has none)."""
    return max(len(effect.params), 1)


def user_layout(effects: Sequence[CustomEffect], values: Sequence[dict[str, float]]) -> np.ndarray:
    """The parameter vector p of USER_SIGNATURE: each effect's values in its parameter order, one after another."""
    out: list[float] = []
    for e, v in zip(effects, values, strict=True):
        out.extend(float(v[s.name]) for s in e.params)
        if not e.params:
            out.append(0.0)
    return np.array(out, dtype=float)


def _record_dtype(effect: CustomEffect) -> np.dtype:
    names = [p.name for p in effect.params] or ["_unused"]
    return np.dtype([(n, np.float64) for n in names])


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def _probe_inputs(effect: CustomEffect) -> list[tuple[float, np.ndarray, np.ndarray, dict[str, float]]]:
    """A few small, plausible states and inputs (deterministic), half with f_s NaN as in kinematic mode."""
    rng = np.random.default_rng(12)
    values = effect.spec.typical_values()
    probes = []
    for i in range(_PROBES):
        x = np.empty(12)
        x[0::2] = rng.normal(0.0, 0.05, 6)
        x[1::2] = rng.normal(0.0, 0.3, 6)
        u = rng.normal(0.0, 0.5, 3)
        if i % 2:
            u[2] = np.nan
        probes.append((0.25 + i, x, u, values))
    return probes


def compile_effect(effect: CustomEffect) -> CompiledEffect:
    """numba's compilation of one user effect, checked against its Python function at the probe states."""
    py = getattr(effect.func, "py_func", effect.func)  # an already-jitted function: its Python source
    dtype = _record_dtype(effect)
    try:
        jit = numba.njit(error_model="numpy", nogil=True)(py)
    except Exception as err:
        return CompiledEffect(None, None, f"user effect {effect.name!r}: numba cannot take it ({_first_line(err)})")
    for t, x, u, values in _probe_inputs(effect):
        rec = np.array([tuple(values[p.name] for p in effect.params) or (0.0,)], dtype=dtype)[0]
        try:
            got = jit(t, x.copy(), u.copy(), rec)
        except Exception as err:
            return CompiledEffect(
                None, None, f"user effect {effect.name!r}: numba cannot compile it ({_first_line(err)})"
            )
        try:
            want = effect(t, x.copy(), u.copy(), values)
        except Exception as err:
            return CompiledEffect(
                None, None, f"user effect {effect.name!r}: raised at a probe state ({_first_line(err)})"
            )
        got = np.asarray(got, dtype=float)
        if got.shape != (6,):
            return CompiledEffect(None, None, f"user effect {effect.name!r}: compiled form returned shape {got.shape}")
        scale = max(float(np.nanmax(np.abs(want), initial=0.0)), 1e-300)
        if not np.allclose(got, want, rtol=0.0, atol=PROBE_RTOL * scale, equal_nan=True):
            return CompiledEffect(
                None, None, f"user effect {effect.name!r}: compiled form differs from Python at a probe state"
            )
    return CompiledEffect(jit, dtype)


_WRAPPER_LINE = """    r{i} = f{i}(t, x, u, p[{a}:{b}].view(R{i})[0])
    for j in range(6):
        out[j] += r{i}[j]
"""


def compile_forces(effects: Sequence[CustomEffect]) -> CompiledForce:
    """The user effects `effects` (in order) as one cfunc adding their F_eff into out; or why not."""
    if not effects:
        return NONE_COMPILED
    names: dict[str, object] = {}
    body, a = [], 0
    for i, e in enumerate(effects):
        c = e.compiled_effect
        if c.jit is None:
            return CompiledForce(None, c.why)
        b = a + user_slots(e)
        names[f"f{i}"], names[f"R{i}"] = c.jit, c.dtype
        body.append(_WRAPPER_LINE.format(i=i, a=a, b=b))
        a = b
    src = "def user_force(t, x, u, p, out):\n" + "".join(body)
    scope = dict(names)
    exec(compile(src, "<umm user effects>", "exec"), scope)
    try:
        func = numba.cfunc(USER_SIGNATURE, error_model="numpy", nogil=True)(scope["user_force"])
    except Exception as err:
        names_ = [e.name for e in effects]
        return CompiledForce(None, f"user effects {names_}: the wrapper does not compile ({_first_line(err)})")
    return CompiledForce(func)
