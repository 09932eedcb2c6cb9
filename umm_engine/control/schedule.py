"""Gain schedules over the slider travel: a design at every grid point, interpolated in between.

The live loop moves the slider along a trajectory, so the operating point changes every sample. Designing at
every sample (about 2 ms each) would eat the 10 ms budget; instead a `GainSchedule` holds the designs at `points`
slider references spread over the travel, each judged by eqs 28-30, and `law_at` interpolates the law's arrays
linearly between neighbours. Building one is also the check of a tuning change: an equilibrium at every grid
point and a spectral radius below 1 at every grid point, or the offending points and modes are reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.control.constrained import qp_schedule_from
from umm_engine.control.design import (
    Design,
    design_from,
    operating_point,
    resolve_policy,
    resolve_preset,
    slowest_modes,
)
from umm_engine.control.presets import MPCCPreset, Preset
from umm_engine.control.qp_condense import QPSchedule
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import Equilibrium, Policy
from umm_engine.model.linearize import LinearModel

#: Default grid: 49 points over +-0.295 m is one design every 12.3 mm.
DEFAULT_POINTS = 49


@dataclass(frozen=True)
class OperatingPoints:
    """Equilibria and continuous linearisations on a travel grid (reused by every tuning at that policy)."""

    policy: Policy
    p: np.ndarray  #: (N,) slider references, m
    equilibria: tuple[Equilibrium, ...]
    linear: tuple[LinearModel, ...]


def operating_points(model: Model, policy: Policy | str, points: int = DEFAULT_POINTS) -> OperatingPoints:
    """Solve and linearise at `points` slider references over the whole travel (EquilibriumError if one fails)."""
    if not (isinstance(points, int) and points >= 2):
        raise ValueError(f"points = {points!r}: need an integer >= 2")
    policy = Policy(policy)
    grid = np.linspace(-model.params.travel, model.params.travel, points)
    eqs, lins = [], []
    for p in grid:
        eq, lin = operating_point(model, float(p), policy)
        eqs.append(eq)
        lins.append(lin)
    return OperatingPoints(policy=policy, p=grid, equilibria=tuple(eqs), linear=tuple(lins))


@dataclass(frozen=True)
class GainSchedule:
    """One controller's designs on a travel grid, stacked for interpolation (fields as `AffineLaw`'s, per point)."""

    name: str  #: controller name
    preset: Preset
    policy: Policy
    p: np.ndarray  #: (N,) grid, m, increasing
    designs: tuple[Design, ...]
    linear: tuple[LinearModel, ...]  #: continuous linearisation per point
    x_r: np.ndarray  #: (N, 12)
    u_r: np.ndarray  #: (N, 3)
    r: np.ndarray  #: (N, 3)
    Kx: np.ndarray  #: (N, 3, 12)
    Kz: np.ndarray  #: (N, 3, 3)
    Ke: np.ndarray  #: (N, 3, 3)
    u_min: np.ndarray  #: (N, 3)
    u_max: np.ndarray  #: (N, 3)
    rho: np.ndarray  #: (N,) augmented closed-loop spectral radius per point (eqs 28-30)
    Ts: float
    qp: QPSchedule | None = None  #: mpc-c: what the online QP needs per point (None for every other controller)

    @property
    def max_spectral_radius(self) -> float:
        return float(np.max(self.rho))

    @property
    def stable(self) -> bool:
        """Stable at every grid point."""
        return bool(np.all(self.rho < 1.0))

    def unstable_points(self, modes: int = 4) -> list[dict[str, object]]:
        """Every grid point with spectral radius >= 1: p_s_ref, rho and its eigenvalues outside the unit circle."""
        out: list[dict[str, object]] = []
        for i in np.flatnonzero(self.rho >= 1.0):
            d = self.designs[i]
            lin_Ts = self.linear[i].discretize(d.law.Ts)
            bad = [m for m in slowest_modes(d.law, lin_Ts, 2 * modes) if m["abs"] >= 1.0][:modes]
            out.append({"p_s_ref": float(self.p[i]), "spectral_radius": float(self.rho[i]), "modes": bad})
        return out

    def law_at(self, p_s: float) -> dict[str, np.ndarray]:
        """The interpolated law at slider reference p_s (m), as named arrays (clamped to the grid ends)."""
        i, w = locate(self.p, p_s)
        return {
            f: (1 - w) * getattr(self, f)[i] + w * getattr(self, f)[i + 1]
            for f in ("x_r", "u_r", "r", "Kx", "Kz", "Ke", "u_min", "u_max")
        }


def locate(grid: np.ndarray, p: float) -> tuple[int, float]:
    """(i, w) with p = (1 - w) grid[i] + w grid[i + 1], w in [0, 1] (clamped at the ends)."""
    n = len(grid)
    if p <= grid[0]:
        return 0, 0.0
    if p >= grid[-1]:
        return n - 2, 1.0
    i = int(np.searchsorted(grid, p, side="right")) - 1
    i = min(max(i, 0), n - 2)
    return i, float((p - grid[i]) / (grid[i + 1] - grid[i]))


def build_schedule(
    name: str,
    model: Model,
    preset: str | Preset = "ours",
    policy: str | Policy | None = None,
    ops: OperatingPoints | None = None,
    points: int = DEFAULT_POINTS,
) -> GainSchedule:
    """Design `name` at every point of the travel grid (reusing `ops` when its policy matches)."""
    pre = resolve_preset(name, preset)
    pol = resolve_policy(name, pre, policy)
    if ops is None or ops.policy is not pol:
        ops = operating_points(model, pol, points)
    designs = tuple(design_from(name, pre, eq, lin) for eq, lin in zip(ops.equilibria, ops.linear, strict=True))
    laws = [d.law for d in designs]
    qp = None
    if isinstance(pre, MPCCPreset):
        prm = model.params
        P = [d.mpc.P for d in designs]
        qp = qp_schedule_from(pre, ops.p, ops.equilibria, ops.linear, P, prm.travel, prm.m_s, prm.slider_drag)

    def stack(f: str) -> np.ndarray:
        return np.ascontiguousarray(np.stack([getattr(w, f) for w in laws]), dtype=float)

    return GainSchedule(
        name=name,
        preset=pre,
        policy=pol,
        p=ops.p.copy(),
        designs=designs,
        linear=ops.linear,
        x_r=stack("x_r"),
        u_r=stack("u_r"),
        r=stack("r"),
        Kx=stack("Kx"),
        Kz=stack("Kz"),
        Ke=stack("Ke"),
        u_min=stack("u_min"),
        u_max=stack("u_max"),
        rho=np.array([d.spectral_radius for d in designs]),
        Ts=float(laws[0].Ts),
        qp=qp,
    )


#: Share of each input bound a schedule must leave free beyond holding the equilibrium (and, on the slider,
#: the fastest move's feed-forward): the stability gate's saturation check (`headroom_shortfalls`).
HEADROOM = 0.25
INPUTS = ("tau_p1", "tau_p2", "f_s")
_INPUT_UNITS = ("N m", "N m", "N")


def headroom_shortfalls(
    s: GainSchedule, m_s: float, slider_drag: float, max_speed: float, max_accel: float, margin: float = HEADROOM
) -> list[dict[str, object]]:
    """Where the input bounds cannot hold the loop the rig will run: per input, the worst grid point whose need
    exceeds (1 - margin) of its bound on either side.

    The need is the equilibrium input |u_r| over the travel; on the slider force it also carries a move at
    `max_speed` and `max_accel` (m_s a + c v, eq 10). Spectral radii judge the unsaturated law only: bounds of
    1e-9 passed them as stable while the open-loop-unstable slider drifted to the end of the rail (issue 11).
    """
    extra = np.array([0.0, 0.0, m_s * max_accel + slider_drag * max_speed])
    need = np.abs(s.u_r) + extra  # (N, 3)
    room = (1.0 - margin) * np.minimum(s.u_max, -s.u_min)  # the smaller side counts
    out: list[dict[str, object]] = []
    for j, name in enumerate(INPUTS):
        if np.all(need[:, j] == 0.0) and np.all(s.u_max[:, j] == 0.0):
            continue  # an input the controller does not use (the open loop's passive pendulums)
        short = need[:, j] - room[:, j]
        i = int(np.argmax(short))
        if short[i] > 0.0:
            out.append(
                {
                    "input": name,
                    "p_s_ref": float(s.p[i]),
                    "need": float(need[i, j]),
                    "bounds": [float(s.u_min[i, j]), float(s.u_max[i, j])],
                    "units": _INPUT_UNITS[j],
                    "message": f"u_max[{j}] ({name}) = {float(s.u_max[i, j]):.4g} {_INPUT_UNITS[j]}: holding "
                    f"p_s = {float(s.p[i]):+.3f} m needs {float(need[i, j]):.4g} {_INPUT_UNITS[j]}"
                    f"{' with the fastest move' if j == 2 else ''}, and {margin:.0%} of the bound "
                    f"must stay free: at least {float(need[i, j]) / (1 - margin):.4g}",
                }
            )
    return out


def finite_or_none(v: float) -> float | None:
    """JSON has no infinity: an infinite time constant (a mode on the unit circle) is reported as null."""
    return v if math.isfinite(v) else None
