"""The model lab's catalog of physical effects, and `LabModel`: base parameters plus active effects.

Every effect is a candidate explanation for what the nominal model (eq 10, Table 1) misses. Each entry
(`EffectSpec`) carries a one-line physical meaning, its parameters (`ParamSpec`: unit, bounds, the "off"
value that makes it vanish, a typical value used as initial guess and scale), the residual signature it
leaves and the slider modes in which it is visible.

Sign convention (issue 3): a force-type effect adds a generalised force ``F_eff`` to the LEFT-hand side
of eq 10, ``M ddq + C + G + F_K + F_B + F_fri + F_eff = u``, i.e. it is subtracted on the right. So a
positive friction opposes the motion. Smooth sign: ``sgn(v) ~ tanh(v / eps)`` with ``eps = 0.01 rad/s``
for the joints and ``0.001 m/s`` for the slider. The pendulum friction acts on the theta rows only (a
joint torque in a relative coordinate does virtual work on theta_pk alone; the paper's viscous F_B also
puts B_p in the alpha row, the catalog entry follows the issue's table and does not).

How a set of active effects reaches the model (`LabModel`):

(a) force-type effects (coulomb frictions, cubic and cross stiffness, quadratic damping) compile into a
    fixed-layout vector `LabModel.force_vector()` (layout `FORCE_LAYOUT`) read by the numba kernel
    `effect_forces(x, fp, out)`, which the replay kernel calls inside every RK4 stage;
(b) `payload_mass_error` and `stiffness_scale` change the parameters (`LabModel.params()`:
    `Params.with_load(load + delta_mass)`, which scales I_s with m_s; K_z, K_a, K_b times the scales);
(c) `input_delay`, `actuator_lag`, `torque_gain_error` transform the measured input series
    (`LabModel.transform_inputs`), sample by sample, into the per-sample value that acts (held over the
    sample, as the rig holds its commands):
    - delay d: linear interpolation of the samples at ``t_k - d`` (before the first sample: the first
      value). For a zero-order-hold input this is exactly the mean of the delayed signal over
      ``[t_k, t_k + Ts)``, so the impulse each sample delivers is exact for any d, fractional or not;
    - lag tau: 1/(tau s + 1) discretised exactly for a ZOH input, ``y[k+1] = a y[k] + (1 - a) u[k]``,
      ``a = exp(-Ts / tau)``, starting settled at ``y[0] = u[0]``; the value held over the sample is the
      exact mean of the continuous lagged torque over it, ``u[k] + (y[k] - u[k]) (tau / Ts) (1 - a)``;
    - gain: the pendulum torques times gain (f_s untouched).
    Order: gain, lag, delay (all linear and time-invariant; they commute up to the start-up sample).
    Delay applies to the torques and to f_s (f_s only matters in force mode); lag and gain to the torques.
(d) `sensor_bias` adds its offsets to the model's outputs (`LabModel.transform_outputs`): measured =
    true + offset. An offset on p_s in kinematic mode, where p_s is imposed, means the true slider
    position is measured - offset: the replay imposes that.

User-defined effects
--------------------
A user effect is a Python function ``f(t, x, u, params) -> F_eff`` (6,) in the same LEFT-hand-side
convention as the table, with declared parameters. ``x`` is the state of eq 12 (``x[2i]`` = q_i,
``x[2i + 1]`` = dq_i, order p_mz, alpha_m, beta_m, theta_p1, theta_p2, p_s), ``u`` the acting input
[tau_p1, tau_p2, f_s] (f_s is NaN in kinematic mode, where the drive force is a result), ``params`` a dict
of the effect's parameter values. It runs on the replay's slower Python path (about 50x slower than the
compiled one, a few seconds for 30 s of data), and is fitted exactly like a catalog effect::

    import numpy as np
    from umm_engine.catalog import ActiveEffect, LabModel, ParamSpec, custom_effect
    from umm_engine.fitting import fit_effects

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
`umm_engine.synth.parse_effect(text, customs)`, `umm_engine.fitting.fit_effects(..., customs=...)`.
`EffectSet` is such a collection, checked once (each name once; no user effect may take a catalog name,
`CustomEffect` refuses that itself). An active user effect carries its `CustomEffect`
(`ActiveEffect.custom`), so a `LabModel` needs nothing more. `diagnose` tries catalog effects only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from umm_engine.params import Params

SLIDER_MODES = ("kinematic", "force")
#: Smooth-sign rates: tanh(v / eps).
EPS_JOINT = 0.01  #: rad/s
EPS_SLIDER = 0.001  #: m/s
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
            raise EffectError(f"parameter {self.name!r}: need lower <= off, typical <= upper, got "
                              f"[{self.lower}, {self.upper}], off {self.off}, typical {self.typical}")

    @property
    def scale(self) -> float:
        """Magnitude for normalising this parameter in a fit."""
        return abs(self.typical - self.off) or 1.0

    def check(self, effect: str, value: object) -> float:
        """The value as a float, or EffectError naming effect, parameter, value and the allowed range."""
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise EffectError(f"effect {effect!r}: parameter {self.name!r} = {value!r}: must be a number "
                              f"({self.unit}) in [{self.lower:g}, {self.upper:g}]")
        v = float(value)
        if not (math.isfinite(v) and self.lower <= v <= self.upper):
            raise EffectError(f"effect {effect!r}: parameter {self.name!r} = {v!r} {self.unit} is outside the "
                              f"allowed range [{self.lower:g}, {self.upper:g}] {self.unit}")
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
            raise EffectError(f"effect {self.name!r}: unknown parameter(s) {unknown}; "
                              f"allowed {list(self.param_names)}")
        return {p.name: p.check(self.name, values.get(p.name, p.off)) for p in self.params}

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "meaning": self.meaning, "kind": self.kind, "signature": self.signature,
                "visible_in": list(self.visible_in),
                "params": [{"name": p.name, "unit": p.unit, "lower": p.lower, "upper": p.upper, "off": p.off,
                            "typical": p.typical} for p in self.params]}


_BOTH = SLIDER_MODES

CATALOG: dict[str, EffectSpec] = {s.name: s for s in (
    EffectSpec(
        "pendulum_coulomb_friction",
        "dry (Coulomb) friction in both pendulum joints: F_eff on theta_pk = torque * tanh(dtheta_pk / 0.01)",
        (ParamSpec("torque", "N m", 0.0, 0.5, 0.0, 0.01),),
        "pendulum swings die out linearly rather than exponentially and stop short, off the equilibrium; the "
        "theta residual correlates with sign(dtheta) and is largest after the impulses, at small amplitudes",
        _BOTH, "force"),
    EffectSpec(
        "slider_coulomb_friction",
        "dry friction on the slider rail: F_eff on p_s = force * tanh(dp_s / 0.001)",
        (ParamSpec("force", "N", 0.0, 50.0, 0.0, 1.0),),
        "p_s lags the model during moves and stops early (a dead band); the residual on p_s follows "
        "sign(dp_s). Only with the slider force-driven: a kinematic (imposed) slider hides it",
        ("force",), "force"),
    EffectSpec(
        "cubic_stiffness_z",
        "hardening/softening cable stiffness in p_mz: F_eff on p_mz = k3 p_mz^3",
        (ParamSpec("k3", "N/m^3", -1e9, 1e9, 0.0, 5e6),),
        "the p_mz frequency depends on amplitude (higher for hardening k3 > 0 at large swings); the residual "
        "grows with |p_mz|^3 and has power at three times the p_mz mode frequency",
        _BOTH, "force"),
    EffectSpec(
        "cubic_stiffness_alpha",
        "amplitude-dependent tilt stiffness about X: F_eff on alpha_m = k3 alpha_m^3",
        (ParamSpec("k3", "N m/rad^3", -1e7, 1e7, 0.0, 2e4),),
        "the alpha_m frequency and static tilt depend on amplitude: the residual grows with |alpha_m|^3, "
        "largest at large slider offsets and swings",
        _BOTH, "force"),
    EffectSpec(
        "cross_stiffness_z_beta",
        "a cable coupling between translation p_mz and tilt beta_m: F_eff on p_mz += k beta_m, "
        "on beta_m += k p_mz",
        (ParamSpec("k", "N/rad", -2000.0, 2000.0, 0.0, 20.0),),
        "beta_m responds at the p_mz mode frequency (and p_mz at the beta mode); the beta_m residual "
        "correlates with p_mz",
        _BOTH, "force"),
    EffectSpec(
        "quadratic_damping_z",
        "velocity-squared (aerodynamic/material) damping in p_mz: F_eff on p_mz = c |dp_mz| dp_mz",
        (ParamSpec("c", "N s^2/m^2", 0.0, 1e5, 0.0, 100.0),),
        "large p_mz oscillations decay faster than the model's, small ones as the model; the residual is "
        "at the p_mz mode and scales with amplitude squared",
        _BOTH, "force"),
    EffectSpec(
        "input_delay",
        "the commanded torques (and f_s in force mode) act `delay` later (bus and servo latency)",
        (ParamSpec("delay", "s", 0.0, 0.1, 0.0, 0.01),),
        "the model responds early: the residual looks like the derivative of the response, with phase "
        "lag growing linearly with frequency; largest just after the torque impulses",
        _BOTH, "input"),
    EffectSpec(
        "actuator_lag",
        "the servo torque follows the command through a first-order lag 1/(tau s + 1)",
        (ParamSpec("tau", "s", 0.0, 0.2, 0.0, 0.01),),
        "the response to torque impulses is smaller and later than the model's, high frequencies most: "
        "a low-pass signature on the pendulum channels",
        _BOTH, "input"),
    EffectSpec(
        "torque_gain_error",
        "the servo torque constant is off: applied pendulum torque = gain * commanded",
        (ParamSpec("gain", "-", 0.2, 3.0, 1.0, 0.9),),
        "the torque-driven response is scaled: the pendulum residual is proportional to the model's "
        "pendulum response to the torques, in phase, at every frequency",
        _BOTH, "input"),
    EffectSpec(
        "payload_mass_error",
        "the load on the slider differs from the stated one: m_s -> m_s + delta_mass (I_s scales with it)",
        (ParamSpec("delta_mass", "kg", -1.3, 3.0, 0.0, 0.2),),
        "platform tilt (alpha_m) and p_mz during slider moves and at the parked offsets are off in "
        "proportion to the slider's acceleration and offset; the mode frequencies shift slightly",
        _BOTH, "params"),
    EffectSpec(
        "stiffness_scale",
        "the cable stiffnesses differ from Table 1: K_z, K_a, K_b multiplied by scale_z, scale_alpha, scale_beta",
        (ParamSpec("scale_z", "-", 0.2, 5.0, 1.0, 0.9), ParamSpec("scale_alpha", "-", 0.2, 5.0, 1.0, 0.9),
         ParamSpec("scale_beta", "-", 0.2, 5.0, 1.0, 0.9)),
        "a mode frequency is off: the residual grows over each free oscillation as model and data drift "
        "out of phase (a beat), and the static tilt under the slider's offset is off",
        _BOTH, "params"),
    EffectSpec(
        "sensor_bias",
        "a constant offset on each measured channel (encoder zero, estimator bias): measured = true + offset",
        (ParamSpec("p_mz", "m", -0.01, 0.01, 0.0, 1e-4), ParamSpec("alpha_m", "rad", -0.1, 0.1, 0.0, 1e-3),
         ParamSpec("beta_m", "rad", -0.05, 0.05, 0.0, 1e-4), ParamSpec("theta_p1", "rad", -0.2, 0.2, 0.0, 1e-3),
         ParamSpec("theta_p2", "rad", -0.2, 0.2, 0.0, 1e-3), ParamSpec("p_s", "m", -0.02, 0.02, 0.0, 1e-4)),
        "a constant residual on a channel (non-zero mean) that nothing dynamic explains; a p_s offset in "
        "kinematic mode shows as a static tilt error proportional to the slider's moment",
        _BOTH, "output"),
)}

#: Where each force-type parameter sits in `LabModel.force_vector()`.
FORCE_LAYOUT = {("pendulum_coulomb_friction", "torque"): 0, ("slider_coulomb_friction", "force"): 1,
                ("cubic_stiffness_z", "k3"): 2, ("cubic_stiffness_alpha", "k3"): 3,
                ("cross_stiffness_z_beta", "k"): 4, ("quadratic_damping_z", "c"): 5}
FP_EPS_JOINT = 6
FP_EPS_SLIDER = 7
N_FORCE = 8


@numba.njit(cache=True, nogil=True)
def effect_forces(x, fp, out):
    """F_eff (6,) of the compiled force-type effects at state x (LEFT-hand side of eq 10; subtract it)."""
    v_z = x[1]
    out[0] = fp[2] * x[0] ** 3 + fp[4] * x[4] + fp[5] * abs(v_z) * v_z
    out[1] = fp[3] * x[2] ** 3
    out[2] = fp[4] * x[0]
    out[3] = fp[0] * np.tanh(x[7] / fp[6])
    out[4] = fp[0] * np.tanh(x[9] / fp[6])
    out[5] = fp[1] * np.tanh(x[11] / fp[7])
    return out


def zero_force_vector() -> np.ndarray:
    fp = np.zeros(N_FORCE)
    fp[FP_EPS_JOINT] = EPS_JOINT
    fp[FP_EPS_SLIDER] = EPS_SLIDER
    return fp


# --- user-defined effects ------------------------------------------------------------------------------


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
        return EffectSpec(self.name, self.meaning or f"user effect {self.name}", self.params,
                          self.signature or "(user effect)", tuple(self.visible_in), "custom")

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray, values: Mapping[str, float]) -> np.ndarray:
        f = np.asarray(self.func(t, x, u, dict(values)), dtype=float)
        if f.shape != (6,):
            raise EffectError(f"custom effect {self.name!r}: returned shape {f.shape}, must be (6,)")
        return f

    def activate(self, **values: float) -> ActiveEffect:
        return ActiveEffect(self.name, values, custom=self)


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
        raise EffectError(f"effect {name!r}: unknown; catalog {list(CATALOG)}"
                          + (f", user effects {list(self.names)}" if self.effects else ""))

    def activate(self, name: str, values: Mapping[str, float] | None = None) -> ActiveEffect:
        """The catalog or user effect `name` switched on with `values` (missing ones off)."""
        if name not in CATALOG:
            self.lookup(name)  # raises, naming the allowed effects
        return ActiveEffect(name, {} if values is None else values, custom=self.get(name))


def custom_effect(name: str | None = None, *, params: Sequence[ParamSpec | tuple] = (), meaning: str = "",
                  signature: str = "", visible_in: Sequence[str] = SLIDER_MODES) -> Callable[[Callable], CustomEffect]:
    """Decorator turning ``f(t, x, u, params) -> F_eff`` into a `CustomEffect` (named after f by default).

    Nothing is registered: pass the effect (or `activate` it) where it is used.
    """

    def wrap(func: Callable) -> CustomEffect:
        return CustomEffect(name or func.__name__, func, tuple(params), meaning, signature, tuple(visible_in))

    return wrap


def lookup(name: str, customs: Iterable[CustomEffect] = ()) -> EffectSpec:
    """The spec of a catalog effect or of one of the user effects `customs`."""
    return EffectSet.of(customs).lookup(name)


# --- active effects and the lab model -------------------------------------------------------------------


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
            raise EffectError(f"effect {self.name!r}: unknown; catalog {list(CATALOG)} (a user effect comes with "
                              "its CustomEffect: effect.activate(...) or ActiveEffect.of(name, values, customs))")
        spec = CATALOG[self.name] if custom is None else custom.spec
        if not isinstance(self.values, Mapping):
            raise EffectError(f"effect {self.name!r}: values must be a mapping of parameter -> number")
        object.__setattr__(self, "values", spec.validate(self.values))

    @classmethod
    def of(cls, name: str, values: Mapping[str, float] | None = None,
           customs: Iterable[CustomEffect] = ()) -> ActiveEffect:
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


def _as_active(e: ActiveEffect | tuple | str) -> ActiveEffect:
    if isinstance(e, ActiveEffect):
        return e
    if isinstance(e, str):
        return ActiveEffect(e, {})
    name, values = e
    return ActiveEffect(name, values)


@dataclass(frozen=True, eq=False)
class LabModel:
    """The model the lab replays: base parameters, an optional extra cable coupling, active effects."""

    base: Params
    effects: tuple[ActiveEffect, ...] = ()
    #: Extra constant stiffness (3x3) on [p_mz, alpha_m, beta_m], e.g. the off-centre cable coupling.
    coupling: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        effects = tuple(_as_active(e) for e in self.effects)
        object.__setattr__(self, "effects", effects)
        names = [e.name for e in effects]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise EffectError(f"effect(s) {dup} given more than once; give each effect once with all its values")
        if self.coupling:
            C = np.asarray(self.coupling, dtype=float)
            if C.shape != (3, 3) or not np.all(np.isfinite(C)):
                raise EffectError(f"coupling: shape {C.shape}, must be a finite 3x3 matrix")
            object.__setattr__(self, "coupling", tuple(tuple(float(v) for v in row) for row in C))
        self.params()  # validates the parameter changes against the base (e.g. load + delta_mass >= 0)

    # -- construction
    @classmethod
    def for_measurement(cls, meas, base: Params | None = None, effects: Sequence = ()) -> LabModel:
        """The nominal model of a measurement: `base` (Table 1) with its stated load and in-plane position.

        The in-plane position changes K_z, K_a, K_b and adds the cable coupling (umm_engine.stiffness).
        """
        from umm_engine.params import table1
        from umm_engine.stiffness import params_at, stiffness_at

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
        for e in self.effects:
            if e.name == name:
                return e
        return None

    def value(self, name: str, param: str) -> float:
        """A parameter's value (its off value when the effect is not active)."""
        e = self.effect(name)
        return e.values[param] if e is not None else float(lookup(name).param(param).off)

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
            out.append(ActiveEffect(e.name, dict(zip(e.spec.param_names, theta[i:i + n], strict=True)),
                                    custom=e.custom))
            i += n
        return LabModel(self.base, tuple(out), self.coupling)

    def effects_dict(self) -> dict[str, dict[str, float]]:
        return {e.name: dict(e.values) for e in self.effects}

    # -- (b) parameter changes
    def params(self) -> Params:
        """Base parameters with payload_mass_error and stiffness_scale applied."""
        p = self.base
        e = self.effect("payload_mass_error")
        if e is not None and e.values["delta_mass"] != 0.0:
            load = p.load_mass + e.values["delta_mass"]
            if load < 0:
                raise EffectError(
                    f"effect 'payload_mass_error': parameter 'delta_mass' = {e.values['delta_mass']!r} kg would make "
                    f"the load {load:.4g} kg; allowed [{-p.load_mass:g}, 3] kg for a load of {p.load_mass:g} kg")
            p = p.with_load(load)
        e = self.effect("stiffness_scale")
        if e is not None:
            v = e.values
            p = p.replace(K_z=p.K_z * v["scale_z"], K_a=p.K_a * v["scale_alpha"], K_b=p.K_b * v["scale_beta"])
        return p

    def K_ext(self) -> np.ndarray:
        """The extra constant stiffness (6x6) on q (the coupling), for the kernels."""
        K = np.zeros((6, 6))
        if self.coupling:
            K[:3, :3] = np.asarray(self.coupling)
        return K

    # -- (a) compiled force-type effects
    def force_vector(self) -> np.ndarray:
        """The compiled parameter vector of the force-type effects (layout FORCE_LAYOUT, then the eps)."""
        fp = zero_force_vector()
        for (name, param), i in FORCE_LAYOUT.items():
            e = self.effect(name)
            if e is not None:
                fp[i] = e.values[param]
        return fp

    @property
    def custom_effects(self) -> tuple[ActiveEffect, ...]:
        return tuple(e for e in self.effects if e.custom is not None)

    @property
    def compiled(self) -> bool:
        """True when the compiled replay covers every effect (no user effect)."""
        return not self.custom_effects

    def generalized_force(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Total F_eff (6,) of the force-type and user effects at (t, x, u), left-hand side of eq 10."""
        x = np.ascontiguousarray(x, dtype=float)
        f = effect_forces(x, self.force_vector(), np.empty(6))
        for e in self.custom_effects:
            f = f + e.custom(t, x, u, e.values)
        return f

    # -- (c) inputs
    def transform_inputs(self, t: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Acting per-sample inputs (N, 3) [tau_p1, tau_p2, f_s] from the measured (commanded) ones."""
        u = np.array(inputs, dtype=float)
        if u.ndim != 2 or u.shape[1] != 3:
            raise EffectError(f"transform_inputs: inputs of shape {u.shape}, must be (N, 3) [tau_p1, tau_p2, f_s]")
        t = np.asarray(t, dtype=float)
        gain = self.value("torque_gain_error", "gain")
        if gain != 1.0:
            u[:, :2] *= gain
        tau = self.value("actuator_lag", "tau")
        if tau > 0:
            for j in (0, 1):
                u[:, j] = lag_series(t, u[:, j], tau)
        delay = self.value("input_delay", "delay")
        if delay > 0:
            for j in (0, 1, 2):
                u[:, j] = delay_series(t, u[:, j], delay)
        return u

    # -- (d) outputs
    def bias(self) -> dict[str, float]:
        e = self.effect("sensor_bias")
        return {} if e is None else {k: v for k, v in e.values.items() if v != 0.0}

    def transform_outputs(self, outputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Model outputs as the sensors report them (sensor_bias added to the channels it names)."""
        b = self.bias()
        return {k: (np.asarray(v) + b[k] if k in b else np.asarray(v)) for k, v in outputs.items()}

    def describe(self) -> dict[str, object]:
        return {"effects": self.effects_dict(), "coupling": [list(r) for r in self.coupling] or None}


def delay_series(t: np.ndarray, y: np.ndarray, delay: float) -> np.ndarray:
    """Per-sample value of a ZOH signal delayed by `delay`: linear interpolation at t - delay (exact mean)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if delay == 0:
        return y.copy()
    return np.interp(t - delay, t, y)  # before the first sample: the first value


@numba.njit(cache=True)
def _lag_loop(u, a, c):
    out = np.empty_like(u)
    y = u[0]
    for k in range(u.shape[0]):
        out[k] = u[k] + (y - u[k]) * c
        y = a * y + (1.0 - a) * u[k]
    return out


def lag_series(t: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """Per-sample mean of u (ZOH) through 1/(tau s + 1), exactly discretised; starts settled at u[0]."""
    u = np.ascontiguousarray(u, dtype=float)
    if tau <= 0:
        return u.copy()
    Ts = float(np.median(np.diff(t)))
    a = math.exp(-Ts / tau)
    return _lag_loop(u, a, tau / Ts * (1.0 - a))
