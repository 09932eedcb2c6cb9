"""Controller factory: named controllers with presets, gain-scheduled over the slider target.

`make_controller(name, model, p_sr)` designs the named controller at the operating point of slider
reference p_sr (exact equilibrium, linearisation, Ts-discrete closed-loop check of eqs 28-30) and returns a
`ScheduledController` with the uniform interface `step(measurement) -> u`. `set_target(p_sr)` re-designs at a
new operating point (gain scheduling) and keeps the integrator state. `analyze_controller` reports a design
for `umm analyze`; `readings_table` is the readings study of docs/CONTROLLERS.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from umm_engine.control.law import AffineLaw, LinearController, UnstableGainError
from umm_engine.control.lqr import lqr_i_law
from umm_engine.control.mpc import MPCDesign, mpc_i_law, mpc_pi_law
from umm_engine.control.presets import (
    CONTROLLER_NAMES,
    PRESET_NAMES,
    LQRIPreset,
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

    p_sr: float  #: slider reference, m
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
    kinds = {"open-loop": OpenLoopPreset, "mpc-i": MPCIPreset, "mpc-pi": MPCPIPreset, "lqr-i": LQRIPreset}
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


def _terminal(preset: MPCIPreset | MPCPIPreset, reading: Reading) -> str | np.ndarray:
    """The terminal weight: the preset's explicit diagonal P if it has one, else the reading's rule."""
    return reading.terminal if preset.P is None else np.diag(np.asarray(preset.P, dtype=float))


def _law(
    name: str, preset: Preset, lin: LinearModel, eq: Equilibrium, reading: Reading | None
) -> tuple[AffineLaw, MPCDesign | None]:
    """The AffineLaw of a preset at one operating point (lin: continuous linearisation at eq)."""
    if isinstance(preset, MPCIPreset):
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
        p_sr=eq.p_sr, equilibrium=eq, law=law, spectral_radius=law.spectral_radius(lin_Ts.A, lin_Ts.B), mpc=mpc
    )


def operating_point(model: Model, p_sr: float, policy: Policy) -> tuple[Equilibrium, LinearModel]:
    """The exact equilibrium at p_sr and the continuous linearisation there."""
    eq = _eq.solve(model, p_sr, policy)
    return eq, linearize(model, eq.x_r, eq.u_r)


def design(
    name: str,
    model: Model,
    p_sr: float,
    *,
    preset: str | Preset = "ours",
    policy: str | Policy | None = None,
    reading: Reading | None = None,
) -> Design:
    """Design controller `name` at slider reference p_sr (m) and judge it (no refusal here)."""
    pre = resolve_preset(name, preset)
    eq, lin = operating_point(model, p_sr, resolve_policy(name, pre, policy))
    return design_from(name, pre, eq, lin, reading)


class ScheduledController:
    """A named controller, re-designed at each slider target (gain scheduling), run by `LinearController`.

    Designs are cached by p_sr; the integrator state z is kept across target changes, so the integrators
    carry over what they have learnt (e.g. an unmodelled load) to the new operating point.
    """

    def __init__(
        self,
        name: str,
        model: Model,
        p_sr: float,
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
        self._design = self._design_at(p_sr)
        self._runner = LinearController(self._design.law, name=name, anti_windup=anti_windup)

    def _design_at(self, p_sr: float) -> Design:
        if isinstance(p_sr, bool) or not isinstance(p_sr, (int, float)) or not math.isfinite(p_sr):
            raise ValueError(f"p_sr = {p_sr!r}: must be a finite number (m)")
        key = round(float(p_sr), 12)
        d = self._cache.get(key)
        if d is None:
            d = design(self.name, self.model, key, preset=self.preset, policy=self.policy, reading=self.reading)
            self._cache[key] = d
        if not d.stable and not self.force:
            raise UnstableGainError(
                f"controller {self.name!r} preset {self.preset.name!r} at p_sr = {key} m (policy "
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
    def p_sr(self) -> float:
        return self._design.p_sr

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
        return self._runner.step(measurement)

    def set_target(self, p_sr: float) -> None:
        """Move the operating point to slider reference p_sr (m): re-solve, re-design, keep z."""
        d = self._design_at(p_sr)
        self._design = d
        self._runner.law = d.law


def make_controller(
    name: str,
    model: Model,
    p_sr: float,
    *,
    preset: str | Preset = "ours",
    policy: str | Policy | None = None,
    force: bool = False,
    reading: Reading | None = None,
) -> ScheduledController:
    """The named controller ('open-loop', 'mpc-i', 'mpc-pi', 'lqr-i') designed at p_sr (m).

    preset: 'paper-sim' (Table 2), 'paper-exp' (Table 3) or 'ours' (or a preset object); policy: equilibrium
    policy (default: the preset's); reading: override of the preset's reading of the tables. An unstable gain
    set raises `UnstableGainError` unless force=True.
    """
    return ScheduledController(name, model, p_sr, preset=preset, policy=policy, reading=reading, force=force)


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
    p_sr: float,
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
    d = design(name, model, p_sr, preset=pre, policy=policy, reading=reading)
    law = d.law
    lin_Ts = linearize(model, d.equilibrium.x_r, d.equilibrium.u_r).discretize(law.Ts)
    rd = getattr(pre, "reading", None) if reading is None else reading
    out: dict[str, object] = {
        "controller": name,
        "preset": pre.name,
        "source": pre.source,
        "policy": d.equilibrium.policy.value,
        "reading": None if rd is None or name == "lqr-i" else rd.label(),
        "p_sr": d.p_sr,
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
            rows.append({"p_sr": float(p), "spectral_radius": dp.spectral_radius, "stable": dp.stable})
        out["travel"] = rows
        out["travel_max_spectral_radius"] = max(r["spectral_radius"] for r in rows)
    return out


def _readings_for(pre: Preset) -> list[Reading]:
    """Every reading of a paper preset the study enumerates."""
    if isinstance(pre, OpenLoopPreset):
        return [replace(pre.reading, pi_integral=m) for m in ("sum", "time")] if pre.K_pi[0] else [pre.reading]
    out = []
    pis = ("sum", "time") if isinstance(pre, MPCPIPreset) and pre.K_pi[0] else ("time",)
    for terminal in ("Q", "lyapunov", "lyapunov-T"):
        for fbi_on, integrator in (("z", "sum"), ("z", "time"), ("e", "time")):
            for pi in pis:
                out.append(Reading(fbi_on=fbi_on, integrator=integrator, pi_integral=pi, terminal=terminal))
    return out


def readings_table(model: Model | None = None, p_sr: float = PAPER_P_SR, points: int = 25) -> list[dict[str, object]]:
    """The readings study: for every paper preset and reading, and for ours, the spectral radius at p_sr and
    its maximum over `points` designs across the travel (paper presets at policy 'paper', open loop at 'plumb',
    ours at their own policy)."""
    if model is None:
        from umm_engine.model.params import table1

        model = Model(table1())
    grid = travel_grid(model, points)
    ops: dict[tuple[float, Policy], tuple[Equilibrium, LinearModel]] = {}

    def op(p: float, policy: Policy) -> tuple[Equilibrium, LinearModel]:
        if (p, policy) not in ops:
            ops[(p, policy)] = operating_point(model, p, policy)
        return ops[(p, policy)]

    rows: list[dict[str, object]] = []
    for name in CONTROLLER_NAMES:
        for pname in PRESET_NAMES:
            try:
                pre = get_preset(name, pname)
            except ValueError:
                continue
            pol = resolve_policy(name, pre, None)
            readings = _readings_for(pre) if pname != "ours" else [getattr(pre, "reading", None)]
            for rd in readings:
                here = design_from(name, pre, *op(p_sr, pol), rd)
                across = [design_from(name, pre, *op(float(p), pol), rd).spectral_radius for p in grid]
                rows.append(
                    {
                        "controller": name,
                        "preset": pname,
                        "policy": pol.value,
                        "reading": rd,
                        "chosen": rd is None or rd == getattr(pre, "reading", None),
                        "rho": here.spectral_radius,
                        "rho_travel_max": max(across),
                        "stable_here": here.stable,
                        "stable_travel": max(across) < 1.0,
                        "n_stable": sum(r < 1.0 for r in across),
                        "n_points": len(across),
                        "terminal_psd": None if here.mpc is None else here.mpc.terminal_psd,
                        "qp_convex": None if here.mpc is None else here.mpc.H_min_eig > 0.0,
                    }
                )
    return rows


def policy_table(model: Model | None = None, p_sr: float = PAPER_P_SR, points: int = 25) -> list[dict[str, object]]:
    """Every shipped preset with its chosen reading, at every equilibrium policy it accepts: the spectral
    radius and slowest closed-loop time constant at p_sr, and the largest spectral radius across the travel."""
    if model is None:
        from umm_engine.model.params import table1

        model = Model(table1())
    rows: list[dict[str, object]] = []
    for name in CONTROLLER_NAMES:
        for pname in PRESET_NAMES:
            try:
                pre = get_preset(name, pname)
            except ValueError:
                continue
            for pol in [Policy.PLUMB] if name == "open-loop" else list(Policy):
                here = design(name, model, p_sr, preset=pre, policy=pol)
                lin_Ts = linearize(model, here.equilibrium.x_r, here.equilibrium.u_r).discretize(here.law.Ts)
                tau = slowest_modes(here.law, lin_Ts, 1)[0]["time_constant_s"]
                across = [
                    design(name, model, float(p), preset=pre, policy=pol).spectral_radius
                    for p in travel_grid(model, points)
                ]
                rows.append(
                    {
                        "controller": name,
                        "preset": pname,
                        "policy": pol.value,
                        "rho": here.spectral_radius,
                        "tau_s": tau,
                        "rho_travel_max": max(across),
                        "n_stable": sum(r < 1.0 for r in across),
                        "n_points": len(across),
                        "default": pol is resolve_policy(name, pre, None),
                    }
                )
    return rows


def format_policy_table(rows: list[dict[str, object]]) -> str:
    """Markdown table of `policy_table` rows."""
    lines = [
        "| controller | preset | policy | rho(-0.15 m) | slowest tau, s | max rho (travel) | stable points | default |",
        "|" + "---|" * 8,
    ]
    for r in rows:
        lines.append(
            f"| {r['controller']} | {r['preset']} | {r['policy']} | {r['rho']:.5f} | {r['tau_s']:.2f} | "
            f"{r['rho_travel_max']:.5f} | {r['n_stable']}/{r['n_points']} | "
            f"{'**yes**' if r['default'] else ''} |"
        )
    return "\n".join(lines)


def slider_mode_facts(model: Model | None = None, p_sr: float = PAPER_P_SR) -> dict[str, float]:
    """The free slider mode at p_sr (policy 'paper') and what it does to the MPC-I terminal weights."""
    if model is None:
        from umm_engine.model.params import table1

        model = Model(table1())
    eq, lin = operating_point(model, p_sr, Policy.PAPER)
    lam = np.linalg.eigvals(lin.A)
    unstable = lam[np.argmax(lam.real)]
    pre = get_preset("mpc-i", "paper-sim")
    out: dict[str, float] = {
        "p_sr": p_sr,
        "eig_re": float(unstable.real),
        "eig_im": float(unstable.imag),
        "eig_hz": float(abs(unstable) / (2 * math.pi)),
    }
    for dt_name, dt in (("dT", pre.dT), ("Ts", pre.Ts)):
        out[f"max_abs_eig_{dt_name}"] = float(np.max(np.abs(np.linalg.eigvals(lin.discretize(dt).A))))
    for terminal in ("Q", "lyapunov", "lyapunov-T"):
        d = design_from("mpc-i", pre, eq, lin, replace(pre.reading, terminal=terminal))
        out[f"P_min_eig_{terminal}"] = d.mpc.P_min_eig
        out[f"H_min_eig_{terminal}"] = d.mpc.H_min_eig
    reduced = lin.reduced(list(range(10)), [0, 1]).discretize(pre.dT)
    out["max_abs_eig_reduced_dT"] = float(np.max(np.abs(np.linalg.eigvals(reduced.A))))
    return out


def format_readings_table(rows: list[dict[str, object]]) -> str:
    """Markdown table of `readings_table` rows."""
    head = (
        "| controller | preset | policy | K_fbi on | integrator | PI sum | P | P >= 0 | QP convex | rho(-0.15 m) | "
        "max rho (travel) | stable points | used |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        rd = r["reading"]
        name = r["controller"]
        if rd is None:
            fbi = integ = pi = term = "-"
        else:
            mpc = name in ("mpc-i", "mpc-pi")
            fbi = rd.fbi_on if mpc else "-"
            integ = rd.integrator if mpc and rd.fbi_on == "z" else "-"
            pi = rd.pi_integral if name in ("mpc-pi", "open-loop") else "-"
            term = rd.terminal if mpc else "-"
        psd = "-" if r["terminal_psd"] is None else ("yes" if r["terminal_psd"] else "no")
        cvx = "-" if r["qp_convex"] is None else ("yes" if r["qp_convex"] else "no")
        lines.append(
            f"| {name} | {r['preset']} | {r['policy']} | {fbi} | {integ} | {pi} | {term} | {psd} | {cvx} | "
            f"{r['rho']:.5f} | {r['rho_travel_max']:.5f} | {r['n_stable']}/{r['n_points']} | "
            f"{'**yes**' if r['chosen'] else ''} |"
        )
    return "\n".join(lines)


def main() -> None:
    """Print the readings study (`python -m umm_engine.control.design`)."""
    facts = slider_mode_facts()
    print(
        f"Free slider mode at p_sr = {facts['p_sr']} m (policy paper): continuous eigenvalue "
        f"{facts['eig_re']:+.5f}{facts['eig_im']:+.5f}j rad/s ({facts['eig_hz']:.4f} Hz); max |eig| of A at "
        f"Delta_T {facts['max_abs_eig_dT']:.6f}, at Ts {facts['max_abs_eig_Ts']:.6f}; 10-state MPC+PI model at "
        f"Delta_T {facts['max_abs_eig_reduced_dT']:.6f}"
    )
    for terminal in ("Q", "lyapunov", "lyapunov-T"):
        print(
            f"  MPC-I (Table 2 weights) P = {terminal}: min eig P = {facts[f'P_min_eig_{terminal}']:.6g}, "
            f"min eig QP Hessian = {facts[f'H_min_eig_{terminal}']:.6g}"
        )
    print()

    print("Readings study: augmented closed-loop spectral radius (eqs 28-30, Ts = 0.01 s)\n")
    print(format_readings_table(readings_table()))
    print("\nChosen readings at every equilibrium policy\n")
    print(format_policy_table(policy_table()))


if __name__ == "__main__":
    main()
