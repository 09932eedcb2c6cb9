"""Effects switched on (`ActiveEffect`) and user-defined effects (`CustomEffect`, `custom_effect`, `EffectSet`).

A user effect is a Python function ``f(t, x, u, params) -> F_eff`` (6,) in the package's sign convention
(umm_engine.model.effects: left-hand side of eq 10, as the catalog), with declared parameters. ``x`` is the
state of eq 12 (``x[2i]`` = q_i, ``x[2i + 1]`` = dq_i, order p_mz, alpha_m, beta_m, theta_p1, theta_p2,
p_s), ``u`` the acting input [tau_p1, tau_p2, f_s] (f_s is NaN in kinematic mode, where the drive force is
a result), ``params`` a dict of the effect's parameter values. Where numba can compile the function (numpy
calls, ``abs``, ``**``, ``p["k"]``: umm_engine.model.effects.compiled) it runs inside the replay's compiled
kernels; otherwise on the replay's Python path (about 25x slower: benchmarks/bench_replay.py; `Replay.why`
says why). It is fitted exactly like a catalog effect::

    import numpy as np
    from umm_engine.lab.catalog import ActiveEffect, LabModel, ParamSpec, custom_effect
    from umm_engine.lab.fitting import fit_effects

    @custom_effect(params=[ParamSpec("k", "N m s^3/rad^3", 0.0, 10.0, off=0.0, typical=0.1)],
                   meaning="cubic damping in both pendulum joints",
                   signature="pendulum decay faster at large swings than at small ones")
    def pendulum_cubic_damping(t, x, u, p):
        f = np.zeros(6)
        f[3] = p["k"] * x[7] ** 3   # theta_p1 row: opposes dtheta_p1
        f[4] = p["k"] * x[9] ** 3
        return f

    model = LabModel(base, (pendulum_cubic_damping.activate(k=0.2),))
    fit = fit_effects(meas, LabModel(base), [pendulum_cubic_damping])  # from its typical values

    # or by name: pass the user effects that the names may refer to
    users = (pendulum_cubic_damping,)
    model = LabModel(base, (ActiveEffect.of("pendulum_cubic_damping", {"k": 0.2}, users),))
    fit = fit_effects(meas, LabModel(base), ["pendulum_cubic_damping"], customs=users)

The decorator only builds the `CustomEffect`: nothing is registered (the engine keeps no global state).
Where an effect is given by name, the user effects it may refer to are passed in explicitly (``customs``,
any iterable of `CustomEffect`): `lookup(name, customs)`, `ActiveEffect.of(name, values, customs)`,
`umm_engine.lab.synth.parse_effect(text, customs)`, `umm_engine.lab.fitting.fit_effects(..., customs=...)`.
`EffectSet` is such a collection, checked once (each name once; no user effect may take a catalog name,
`CustomEffect` refuses that itself). An active user effect carries its `CustomEffect`
(`ActiveEffect.custom`), so a `LabModel` needs nothing more. `diagnose` tries catalog effects only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from umm_engine.model.effects.builtin import CATALOG
from umm_engine.model.effects.spec import SLIDER_MODES, EffectError, EffectSpec, ParamSpec

if TYPE_CHECKING:
    from umm_engine.model.effects.compiled import CompiledEffect, CompiledForce


@dataclass(frozen=True, eq=False)
class CustomEffect:
    """A user effect: ``func(t, x, u, params) -> F_eff (6,)`` (left-hand side of eq 10), with its parameters."""

    name: str
    func: Callable[[float, np.ndarray, np.ndarray, dict[str, float]], np.ndarray]
    params: tuple[ParamSpec, ...]
    meaning: str = ""
    signature: str = ""
    visible_in: tuple[str, ...] = SLIDER_MODES

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise EffectError(f"custom effect name {self.name!r}: must be an identifier")
        if self.name in CATALOG:
            raise EffectError(f"custom effect {self.name!r}: the name is a catalog effect; choose another")
        if not callable(self.func):
            raise EffectError(f"custom effect {self.name!r}: func must be callable")
        params = tuple(p if isinstance(p, ParamSpec) else ParamSpec(*p) for p in self.params)
        object.__setattr__(self, "params", params)
        names = [p.name for p in params]
        if len(set(names)) != len(names):
            raise EffectError(f"custom effect {self.name!r}: parameter names repeat: {names}")
        for m in self.visible_in:
            if m not in SLIDER_MODES:
                raise EffectError(f"custom effect {self.name!r}: visible_in {m!r}; allowed {list(SLIDER_MODES)}")

    @property
    def spec(self) -> EffectSpec:
        return EffectSpec(
            self.name,
            self.meaning or f"user effect {self.name}",
            self.params,
            self.signature or "(user effect)",
            tuple(self.visible_in),
            "custom",
        )

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray, values: Mapping[str, float]) -> np.ndarray:
        f = np.asarray(self.func(t, x, u, dict(values)), dtype=float)
        if f.shape != (6,):
            raise EffectError(f"custom effect {self.name!r}: returned shape {f.shape}, must be (6,)")
        return f

    def activate(self, **values: float) -> ActiveEffect:
        return ActiveEffect(self.name, values, custom=self)

    def __getstate__(self) -> dict:
        """Pickled without its compiled forms (numba's objects; rebuilt on first use)."""
        return {k: v for k, v in self.__dict__.items() if k not in ("compiled_effect", "_compiled_sets")}

    @cached_property
    def compiled_effect(self) -> CompiledEffect:
        """numba's compilation of `func` (or why there is none), built on first use and kept with the effect."""
        from umm_engine.model.effects.compiled import compile_effect

        return compile_effect(self)

    def compiled_forces(self, effects: Sequence[CustomEffect]) -> CompiledForce:
        """`effects` (this one first) as one compiled force (compiled.compile_forces), built once per set."""
        from umm_engine.model.effects.compiled import compile_forces

        key = tuple(effects)
        if not key or key[0] is not self:
            raise EffectError(f"compiled_forces of {self.name!r}: the set must start with this effect")
        memo = self.__dict__.setdefault("_compiled_sets", {})
        if key not in memo:
            memo[key] = compile_forces(key)
        return memo[key]


@dataclass(frozen=True)
class EffectSet:
    """An immutable collection of user effects, looked up by name alongside the catalog.

    Built from any iterable of `CustomEffect` (an `EffectSet` too); refuses two effects with one name.
    Functions that resolve effect names take ``customs`` (an iterable of `CustomEffect`) and build one.
    """

    effects: tuple[CustomEffect, ...] = ()

    def __post_init__(self) -> None:
        effects = tuple(self.effects)
        for e in effects:
            if not isinstance(e, CustomEffect):
                raise EffectError(f"user effects: {e!r} is not a CustomEffect (build it with @custom_effect)")
        names = [e.name for e in effects]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise EffectError(f"user effect(s) {dup} given more than once; give each name once")
        object.__setattr__(self, "effects", effects)

    @classmethod
    def of(cls, customs: Iterable[CustomEffect] = ()) -> EffectSet:
        """`customs` as an EffectSet (returned as is when it already is one)."""
        return customs if isinstance(customs, EffectSet) else cls(tuple(customs))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.effects)

    def __iter__(self) -> Iterator[CustomEffect]:
        return iter(self.effects)

    def __len__(self) -> int:
        return len(self.effects)

    def __contains__(self, name: object) -> bool:
        return any(e.name == name for e in self.effects)

    def get(self, name: str) -> CustomEffect | None:
        """The user effect called `name`, or None."""
        for e in self.effects:
            if e.name == name:
                return e
        return None

    def lookup(self, name: str) -> EffectSpec:
        """The spec of a catalog effect or of one of these user effects; EffectError listing both if unknown."""
        if name in CATALOG:
            return CATALOG[name]
        custom = self.get(name)
        if custom is not None:
            return custom.spec
        raise EffectError(
            f"effect {name!r}: unknown; catalog {list(CATALOG)}"
            + (f", user effects {list(self.names)}" if self.effects else "")
        )

    def activate(self, name: str, values: Mapping[str, float] | None = None) -> ActiveEffect:
        """The catalog or user effect `name` switched on with `values` (missing ones off)."""
        if name not in CATALOG:
            self.lookup(name)  # raises, naming the allowed effects
        return ActiveEffect(name, {} if values is None else values, custom=self.get(name))


def custom_effect(
    name: str | None = None,
    *,
    params: Sequence[ParamSpec | tuple] = (),
    meaning: str = "",
    signature: str = "",
    visible_in: Sequence[str] = SLIDER_MODES,
) -> Callable[[Callable], CustomEffect]:
    """Decorator turning ``f(t, x, u, params) -> F_eff`` into a `CustomEffect` (named after f by default).

    Nothing is registered: pass the effect (or `activate` it) where it is used.
    """

    def wrap(func: Callable) -> CustomEffect:
        return CustomEffect(name or func.__name__, func, tuple(params), meaning, signature, tuple(visible_in))

    return wrap


def lookup(name: str, customs: Iterable[CustomEffect] = ()) -> EffectSpec:
    """The spec of a catalog effect or of one of the user effects `customs`."""
    return EffectSet.of(customs).lookup(name)


@dataclass(frozen=True)
class ActiveEffect:
    """An effect switched on with values (missing parameters take their off value; all are range-checked).

    ``ActiveEffect(name, values)`` names a catalog effect; a user effect comes with its `CustomEffect`:
    ``custom.activate(**values)``, ``ActiveEffect(name, values, custom=custom)`` or, by name from a set of
    user effects, ``ActiveEffect.of(name, values, customs)``.
    """

    name: str
    values: Mapping[str, float] = field(default_factory=dict)
    custom: CustomEffect | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        custom = self.custom
        if custom is not None:
            if custom.name != self.name:
                raise EffectError(f"effect {self.name!r}: custom effect is named {custom.name!r}")
        elif self.name not in CATALOG:
            raise EffectError(
                f"effect {self.name!r}: unknown; catalog {list(CATALOG)} (a user effect comes with "
                "its CustomEffect: effect.activate(...) or ActiveEffect.of(name, values, customs))"
            )
        spec = CATALOG[self.name] if custom is None else custom.spec
        if not isinstance(self.values, Mapping):
            raise EffectError(f"effect {self.name!r}: values must be a mapping of parameter -> number")
        object.__setattr__(self, "values", spec.validate(self.values))

    @classmethod
    def of(
        cls, name: str, values: Mapping[str, float] | None = None, customs: Iterable[CustomEffect] = ()
    ) -> ActiveEffect:
        """Catalog or user effect `name` (one of `customs`) with `values`; EffectError listing both if unknown."""
        return EffectSet.of(customs).activate(name, values)

    @property
    def spec(self) -> EffectSpec:
        return CATALOG[self.name] if self.custom is None else self.custom.spec

    @property
    def kind(self) -> str:
        return self.spec.kind

    def __hash__(self) -> int:
        return hash((self.name, tuple(sorted(self.values.items()))))


def as_active(e: ActiveEffect | tuple | str) -> ActiveEffect:
    """`e` as an ActiveEffect: itself, a catalog name (all values off) or a (name, values) pair."""
    if isinstance(e, ActiveEffect):
        return e
    if isinstance(e, str):
        return ActiveEffect(e, {})
    name, values = e
    return ActiveEffect(name, values)
