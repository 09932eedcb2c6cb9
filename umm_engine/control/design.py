"""Controller factory: named controllers with presets, gain-scheduled over the slider target.

`make_controller(name, model, p_s_ref)` designs the named controller at the operating point of slider
reference p_s_ref (exact equilibrium, linearisation, Ts-discrete closed-loop check of eqs 28-30) and returns a
`ScheduledController` with the uniform interface `step(measurement) -> u`. `set_target(p_s_ref)` re-designs at a
new operating point (gain scheduling) and keeps the integrator state. `analyze_controller` reports a design
for `umm analyze`; the readings study of docs/CONTROLLERS.md is `control.readings`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.control.constrained import ConstrainedMPC, qp_schedule_from
from umm_engine.control.law import AffineLaw, LinearController, UnstableGainError
from umm_engine.control.lqr import lqr_i_law
from umm_engine.control.mpc import MPCDesign, mpc_i_law, mpc_pi_law
from umm_engine.control.presets import (
    CONTROLLER_NAMES,
    PRESET_NAMES,
    LQRIPreset,
    MPCCPreset,
    MPCIPreset,
    MPCPIPreset,
    OpenLoopPreset,
    Preset,
    Reading,
    get_preset,
)
from umm_engine.control.slider_pi import open_loop_law
from umm_engine.model import equilibrium as _eq
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import Equilibrium, Policy
from umm_engine.model.linearize import LinearModel, linearize

#: The operating point of the paper's scenarios (Sec. 4): slider reference, m.
PAPER_P_SR = -0.15


@dataclass(frozen=True)
class Design:
    """A law designed at one operating point, with its stability verdict (eqs 28-30 at Ts)."""

    p_s_ref: float  #: slider reference, m
    equilibrium: Equilibrium
    law: AffineLaw
    spectral_radius: float  #: of the augmented closed loop on the Ts-discrete linearisation
    mpc: MPCDesign | None  #: the MPC part, if any

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0


def resolve_preset(name: str, preset: str | Preset) -> Preset:
    """The preset object for a controller name and a preset name (or object), checked against each other."""
    if name not in CONTROLLER_NAMES:
        raise ValueError(f"controller = {name!r}: allowed {list(CONTROLLER_NAMES)}")
    if isinstance(preset, str):
        return get_preset(name, preset)
    kinds = {
        "open-loop": OpenLoopPreset,
        "mpc-i": MPCIPreset,
        "mpc-pi": MPCPIPreset,
        "lqr-i": LQRIPreset,
        "mpc-c": MPCCPreset,
    }
    if not isinstance(preset, kinds[name]):
        raise ValueError(
            f"preset = {preset!r}: controller {name!r} needs a {kinds[name].__name__} "
            f"or one of the names {list(PRESET_NAMES)}"
        )
    return preset


def resolve_policy(name: str, preset: Preset, policy: str | Policy | None) -> Policy:
    """The equilibrium policy to design at: the given one or the preset's default (open loop: plumb only)."""
    chosen = preset.policy if policy is None else policy
    try:
        chosen = Policy(chosen)
    except ValueError:
        raise ValueError(f"policy = {chosen!r}: allowed {[p.value for p in Policy]}") from None
    if name == "open-loop" and chosen is not Policy.PLUMB:
        raise ValueError(
            f"policy = {chosen.value!r}: the open loop applies no pendulum torque, so its only "
            f"equilibrium is policy 'plumb'"
        )
    return chosen


def _terminal(preset: MPCIPreset | MPCPIPreset | MPCCPreset, reading: Reading) -> str | np.ndarray:
    """The terminal weight: the preset's explicit diagonal P if it has one, else the reading's rule."""
    return reading.terminal if preset.P is None else np.diag(np.asarray(preset.P, dtype=float))


def _law(
    name: str, preset: Preset, lin: LinearModel, eq: Equilibrium, reading: Reading | None
) -> tuple[AffineLaw, MPCDesign | None]:
    """The AffineLaw of a preset at one operating point (lin: continuous linearisation at eq).

    mpc-c's law is the UNCONSTRAINED MPC-I of the same weights: the QP's fallback, judged by eqs 28-30.
    """
    if isinstance(preset, (MPCIPreset, MPCCPreset)):
        rd = reading or preset.reading
        return mpc_i_law(
            lin,
            eq,
            np.diag(preset.Q),
            np.diag(preset.R),
            np.array(preset.K_fbi),
            np.array(preset.u_max),
            terminal=_terminal(preset, rd),
            fbi_on=rd.fbi_on,
            integrator=rd.integrator,
            Np=preset.Np,
            Nc=preset.Nc,
            dT=preset.dT,
            Ts=preset.Ts,
        )
    if isinstance(preset, MPCPIPreset):
        rd = reading or preset.reading
        return mpc_pi_law(
            lin,
            eq,
            np.diag(preset.Q),
            np.diag(preset.R),
            np.array(preset.K_fbi),
            preset.K_pi,
            np.array(preset.u_max),
            terminal=_terminal(preset, rd),
            fbi_on=rd.fbi_on,
            integrator=rd.integrator,
            pi_integral=rd.pi_integral,
            Np=preset.Np,
            Nc=preset.Nc,
            dT=preset.dT,
            Ts=preset.Ts,
        )
    if isinstance(preset, OpenLoopPreset):
        rd = reading or preset.reading
        return open_loop_law(eq, preset.K_pi, preset.f_max, pi_integral=rd.pi_integral, Ts=preset.Ts), None
    return lqr_i_law(
        lin, eq, np.diag(preset.Q), np.diag(preset.Qz), np.diag(preset.R), np.array(preset.u_max), Ts=preset.Ts
    ), None


def design_from(name: str, pre: Preset, eq: Equilibrium, lin: LinearModel, reading: Reading | None = None) -> Design:
    """Design `name` with preset `pre` at a solved operating point (eq, its continuous linearisation lin)."""
    law, mpc = _law(name, pre, lin, eq, reading)
    lin_Ts = lin.discretize(law.Ts)
    return Design(
        p_s_ref=eq.p_s_ref, equilibrium=eq, law=law, spectral_radius=law.spectral_radius(lin_Ts.A, lin_Ts.B), mpc=mpc
    )


def operating_point(model: Model, p_s_ref: float, policy: Policy) -> tuple[Equilibrium, LinearModel]:
    """The exact equilibrium at p_s_ref and the continuous linearisation there."""
    eq = _eq.solve(model, p_s_ref, policy)
    return eq, linearize(model, eq.x_r, eq.u_r)


def design(
    name: str,
    model: Model,
    p_s_ref: float,
    *,
    preset: str | Preset = "ours",
    policy: str | Policy | None = None,
    reading: Reading | None = None,
) -> Design:
    """Design controller `name` at slider reference p_s_ref (m) and judge it (no refusal here)."""
    pre = resolve_preset(name, preset)
    eq, lin = operating_point(model, p_s_ref, resolve_policy(name, pre, policy))
    return design_from(name, pre, eq, lin, reading)


class ScheduledController:
    """A named controller, re-designed at each slider target (gain scheduling), run by `LinearController`.

    Designs are cached by p_s_ref; the integrator state z is kept across target changes, so the integrators
    carry over what they have learnt (e.g. an unmodelled load) to the new operating point.
    """

    def __init__(
        self,
        name: str,
        model: Model,
        p_s_ref: float,
        *,
        preset: str | Preset = "ours",
        policy: str | Policy | None = None,
        reading: Reading | None = None,
        force: bool = False,
        anti_windup: bool = True,
    ) -> None:
        self.name = name
        self.model = model
        self.preset = resolve_preset(name, preset)
        self.policy = resolve_policy(name, self.preset, policy)
        self.reading = reading
        self.force = bool(force)
        self._cache: dict[float, Design] = {}
        self._solvers: dict[float, ConstrainedMPC] = {}
        self._design = self._design_at(p_s_ref)
        self._runner = LinearController(self._design.law, name=name, anti_windup=anti_windup)
        self._qp = self._solver_at(self._design)

    @property
    def constrained(self) -> bool:
        """mpc-c: each sample solves the QP (the simulator's Python path runs it)."""
        return isinstance(self.preset, MPCCPreset)

    def _solver_at(self, d: Design) -> ConstrainedMPC | None:
        """mpc-c's online QP at the design's operating point (a one-point QP schedule, cached per target)."""
        if not self.constrained:
            return None
        qp = self._solvers.get(d.p_s_ref)
        if qp is None:
            eq, prm = d.equilibrium, self.model.params
            lin = linearize(self.model, eq.x_r, eq.u_r)
            sched = qp_schedule_from(
                self.preset, np.array([d.p_s_ref]), [eq], [lin], [d.mpc.P], prm.travel, prm.m_s, prm.slider_drag
            )
            qp = self._solvers[d.p_s_ref] = ConstrainedMPC(sched)
        return qp

    def _design_at(self, p_s_ref: float) -> Design:
        if isinstance(p_s_ref, bool) or not isinstance(p_s_ref, (int, float)) or not math.isfinite(p_s_ref):
            raise ValueError(f"p_s_ref = {p_s_ref!r}: must be a finite number (m)")
        key = round(float(p_s_ref), 12)
        d = self._cache.get(key)
        if d is None:
            d = design(self.name, self.model, key, preset=self.preset, policy=self.policy, reading=self.reading)
            self._cache[key] = d
        if not d.stable and not self.force:
            raise UnstableGainError(
                f"controller {self.name!r} preset {self.preset.name!r} at p_s_ref = {key} m (policy "
                f"{self.policy.value!r}): augmented closed-loop spectral radius {d.spectral_radius:.6f} >= 1 "
                f"(eqs 28-30, Ts = {d.law.Ts} s); refused, pass force=True to use it anyway"
            )
        return d

    @property
    def law(self) -> AffineLaw:
        """The law at the current operating point."""
        return self._runner.law

    @property
    def design(self) -> Design:
        return self._design

    @property
    def p_s_ref(self) -> float:
        return self._design.p_s_ref

    @property
    def equilibrium(self) -> Equilibrium:
        return self._design.equilibrium

    @property
    def spectral_radius(self) -> float:
        return self._design.spectral_radius

    @property
    def stable(self) -> bool:
        return self._design.stable

    @property
    def z(self) -> np.ndarray:
        """Integrator state (summed tracking errors, eq 14)."""
        return self._runner.z

    @property
    def last_raw(self) -> np.ndarray:
        """The last unsaturated output."""
        return self._runner.last_raw

    def reset(self) -> None:
        """Zero the integrators."""
        self._runner.reset()

    def step(self, measurement: np.ndarray) -> np.ndarray:
        """Input [tau_p1, tau_p2, f_s] for the measured state (12,), held over the next Ts."""
        if self._qp is not None:
            return self._runner.step_constrained(measurement, self._qp)
        return self._runner.step(measurement)

    def set_target(self, p_s_ref: float) -> None:
        """Move the operating point to slider reference p_s_ref (m): re-solve, re-design, keep z."""
        d = self._design_at(p_s_ref)
        self._design = d
        self._runner.law = d.law
        self._qp = self._solver_at(d)


def make_controller(
    name: str,
    model: Model,
    p_s_ref: float,
    *,
    preset: str | Preset = "ours",
    policy: str | Policy | None = None,
    force: bool = False,
    reading: Reading | None = None,
) -> ScheduledController:
    """The named controller ('open-loop', 'mpc-i', 'mpc-pi', 'lqr-i') designed at p_s_ref (m).

    preset: 'paper-sim' (Table 2), 'paper-exp' (Table 3) or 'ours' (or a preset object); policy: equilibrium
    policy (default: the preset's); reading: override of the preset's reading of the tables. An unstable gain
    set raises `UnstableGainError` unless force=True.
    """
    return ScheduledController(name, model, p_s_ref, preset=preset, policy=policy, reading=reading, force=force)


def travel_grid(model: Model, points: int = 25) -> np.ndarray:
    """`points` slider references evenly spread over the whole travel, m."""
    t = model.params.travel
    return np.linspace(-t, t, points)


def slowest_modes(law: AffineLaw, lin_Ts: LinearModel, top: int) -> list[dict[str, float]]:
    """The `top` closed-loop eigenvalues of largest modulus (one per conjugate pair), with time constant and Hz."""
    lam = np.linalg.eigvals(law.closed_loop(lin_Ts.A, lin_Ts.B))
    out = []
    for v in sorted(lam, key=lambda z: -abs(z)):
        if v.imag < -1e-12:
            continue
        mag = abs(v)
        tau = -law.Ts / math.log(mag) if 0.0 < mag < 1.0 else math.inf
        out.append(
            {
                "re": float(v.real),
                "im": float(v.imag),
                "abs": float(mag),
                "time_constant_s": tau,
                "frequency_hz": float(abs(np.angle(v)) / (2 * math.pi * law.Ts)),
            }
        )
        if len(out) == top:
            break
    return out


def analyze_controller(
    name: str,
    model: Model,
    p_s_ref: float,
    *,
    preset: str | Preset = "ours",
    policy: str | Policy | None = None,
    reading: Reading | None = None,
    travel_points: int = 0,
) -> dict[str, object]:
    """Design report for `umm analyze` (JSON-ready): spectral radius, stability, gains, slowest modes.

    With travel_points > 0 also the spectral radius of a design at each of that many slider references.
    Never refuses: an unstable design is reported with stable = False.
    """
    pre = resolve_preset(name, preset)
    d = design(name, model, p_s_ref, preset=pre, policy=policy, reading=reading)
    law = d.law
    lin_Ts = linearize(model, d.equilibrium.x_r, d.equilibrium.u_r).discretize(law.Ts)
    rd = getattr(pre, "reading", None) if reading is None else reading
    out: dict[str, object] = {
        "controller": name,
        "preset": pre.name,
        "source": pre.source,
        "policy": d.equilibrium.policy.value,
        "reading": None if rd is None or name == "lqr-i" else rd.label(),
        "p_s_ref": d.p_s_ref,
        "spectral_radius": d.spectral_radius,
        "stable": d.stable,
        "slowest_modes": slowest_modes(law, lin_Ts, 6),
        "equilibrium": d.equilibrium.as_dict(),
        "gains": {"Kx": law.Kx.tolist(), "Kz": law.Kz.tolist(), "Ke": law.Ke.tolist(), "Ts": law.Ts},
        "u_min": law.u_min.tolist(),
        "u_max": law.u_max.tolist(),
    }
    if d.mpc is not None:
        out["mpc"] = {
            "terminal": d.mpc.terminal,
            "terminal_psd": d.mpc.terminal_psd,
            "P_min_eig": d.mpc.P_min_eig,
            "H_min_eig": d.mpc.H_min_eig,
        }
    if travel_points:
        rows = []
        for p in travel_grid(model, travel_points):
            dp = design(name, model, float(p), preset=pre, policy=policy, reading=reading)
            rows.append({"p_s_ref": float(p), "spectral_radius": dp.spectral_radius, "stable": dp.stable})
        out["travel"] = rows
        out["travel_max_spectral_radius"] = max(r["spectral_radius"] for r in rows)
    return out
