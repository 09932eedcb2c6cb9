"""The readings study: which reading of the paper's ambiguous gain tables is stable (spectral radii of eqs
28-30 over the travel, every preset and equilibrium policy), and the free slider mode's facts.

`python -m umm_engine.control.readings` prints it (docs/CONTROLLERS.md quotes its tables).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from umm_engine.control.design import (
    PAPER_P_SR,
    design,
    design_from,
    operating_point,
    resolve_policy,
    slowest_modes,
    travel_grid,
)
from umm_engine.control.presets import (
    CONTROLLER_NAMES,
    PRESET_NAMES,
    MPCPIPreset,
    OpenLoopPreset,
    Preset,
    Reading,
    get_preset,
)
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import Equilibrium, Policy
from umm_engine.model.linearize import LinearModel, linearize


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


def readings_table(
    model: Model | None = None, p_s_ref: float = PAPER_P_SR, points: int = 25
) -> list[dict[str, object]]:
    """The readings study: for every paper preset and reading, and for ours, the spectral radius at p_s_ref and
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
                here = design_from(name, pre, *op(p_s_ref, pol), rd)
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


def policy_table(model: Model | None = None, p_s_ref: float = PAPER_P_SR, points: int = 25) -> list[dict[str, object]]:
    """Every shipped preset with its chosen reading, at every equilibrium policy it accepts: the spectral
    radius and slowest closed-loop time constant at p_s_ref, and the largest spectral radius across the travel."""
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
                here = design(name, model, p_s_ref, preset=pre, policy=pol)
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


def slider_mode_facts(model: Model | None = None, p_s_ref: float = PAPER_P_SR) -> dict[str, float]:
    """The free slider mode at p_s_ref (policy 'paper') and what it does to the MPC-I terminal weights."""
    if model is None:
        from umm_engine.model.params import table1

        model = Model(table1())
    eq, lin = operating_point(model, p_s_ref, Policy.PAPER)
    lam = np.linalg.eigvals(lin.A)
    unstable = lam[np.argmax(lam.real)]
    pre = get_preset("mpc-i", "paper-sim")
    out: dict[str, float] = {
        "p_s_ref": p_s_ref,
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
    """Print the readings study (`python -m umm_engine.control.readings`)."""
    facts = slider_mode_facts()
    print(
        f"Free slider mode at p_s_ref = {facts['p_s_ref']} m (policy paper): continuous eigenvalue "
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
