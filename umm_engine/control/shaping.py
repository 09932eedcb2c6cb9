"""Input shaping of the slider reference: ZV and ZVD shapers (Singer & Seering 1990) from the model's dominant mode.

A shaper is a train of impulses (times t_i, amplitudes A_i summing to 1) convolved with the slider reference: the
shaped move sum_i A_i p_ref(t - t_i) leaves no residual vibration in a second-order mode of natural frequency
omega and damping zeta when the impulses cancel there. With omega_d = omega sqrt(1 - zeta^2) and
K = exp(-zeta pi / sqrt(1 - zeta^2)): ZV = {0, pi/omega_d} x {1, K} / (1 + K) (V = 0 at omega), ZVD =
{0, pi/omega_d, 2 pi/omega_d} x {1, 2K, K^2} / (1 + K)^2 (V = 0 and dV/domega = 0 at omega: flatter, one half
period longer). `residual_vibration` is the classic percentage V (0..1) and `robustness` V over frequency ratios.

The mode to cancel is the lightly damped out-of-plane mode (p_mz / alpha_m / beta_m) that a slider move excites
most, from the linearisation (eq 13) at the equilibrium of slider position p_s (eqs 15-18), pendulum torques held
at u_r (the open loop's passive pendulums at the plumb equilibrium). The slider is either force-driven (f_s is the
input, eq 10) or, as the rig's stepper, its motion is imposed (the platform and pendulums see the slider's
acceleration; the slider row of eq 10 drops out). "Excites most" is the modal residue: with G(s) = sum r_i /
(s - lambda_i) the transfer from the slider input (stepper: its acceleration; force: f_s) to p_mz, a fast unit
slider step leaves 2 |r_i lambda_i| of p_mz in mode i (per m of step; force: times m_s, the doublet that moves a
free slider by 1 m). Table 1, plumb: the p_mz mode, 1.434 Hz zeta 0.060 (force) or 1.394 Hz zeta 0.031 (stepper),
almost independent of p_s, is excited 3-10x more than the alpha_m mode (3-6 Hz); beta_m not at all (x_s0 = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from umm_engine.control.trajectory import Quintic, Shaped
from umm_engine.model.dynamics import STATE_NAMES, Model
from umm_engine.model.equilibrium import Policy
from umm_engine.model.equilibrium import solve as solve_equilibrium

#: Shaper kinds: zero vibration (two impulses) and zero vibration and derivative (three impulses).
SHAPERS = ("zv", "zvd")
#: How the slider is driven (the names of `sim.settings.SliderDrive.mode`): f_s is the input, or its motion imposed.
SLIDER_DRIVES = ("force", "stepper")
#: A mode is "lightly damped" below this damping ratio (the pendulum modes, ~0.25, are not; p_mz's ~0.06 is).
LIGHT_DAMPING = 0.2
#: Design frequency bounds, Hz: a shaper lasts at most one period (1000 s) and resolves at most 1 kHz.
MIN_FREQUENCY_HZ, MAX_FREQUENCY_HZ = 1e-3, 1e3
_OUT_OF_PLANE = ("p_mz", "alpha_m", "beta_m")
_Q_NAMES = STATE_NAMES[0::2]


def _check_frequency(name: str, value: object) -> float:
    """The value as a float in [MIN_FREQUENCY_HZ, MAX_FREQUENCY_HZ], else ValueError naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} = {value!r} Hz: must be a finite number")
    if not MIN_FREQUENCY_HZ <= value <= MAX_FREQUENCY_HZ:
        raise ValueError(f"{name} = {value!r} Hz: allowed {MIN_FREQUENCY_HZ} <= {name} <= {MAX_FREQUENCY_HZ}")
    return float(value)


def _check_zeta(name: str, value: object) -> float:
    """The value as a float in [0, 1), else ValueError naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} = {value!r}: must be a finite number")
    if not 0.0 <= value < 1.0:
        raise ValueError(f"{name} = {value!r}: allowed 0 <= {name} < 1 (an underdamped mode)")
    return float(value)


def _check_kind(kind: object) -> str:
    if kind not in SHAPERS:
        raise ValueError(f"kind = {kind!r}: allowed {list(SHAPERS)}")
    return str(kind)


def _impulses(kind: str, frequency_hz: float, zeta: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Singer & Seering's impulse times (s) and amplitudes for a mode (natural frequency Hz, damping ratio)."""
    half = 0.5 / (frequency_hz * math.sqrt(1.0 - zeta * zeta))  # pi / omega_d
    K = math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta * zeta))
    if kind == "zv":
        return (0.0, half), (1.0 / (1.0 + K), K / (1.0 + K))
    s = (1.0 + K) ** 2
    return (0.0, half, 2.0 * half), (1.0 / s, 2.0 * K / s, K * K / s)


@dataclass(frozen=True)
class Shaper:
    """An impulse train designed for one mode: times[0] = 0 < times[1] < ..., amplitudes > 0 summing to 1.

    frequency_hz is the mode's natural frequency (the spacing uses the damped one); the times and amplitudes must
    be the ones `kind` prescribes for (frequency_hz, zeta) (build it with `zv`, `zvd` or `shaper_at`).
    """

    kind: str  #: "zv" or "zvd"
    frequency_hz: float  #: natural frequency of the design mode, Hz
    zeta: float  #: damping ratio of the design mode
    times: tuple[float, ...]  #: impulse times, s
    amplitudes: tuple[float, ...]  #: impulse amplitudes (sum 1)

    def __post_init__(self) -> None:
        _check_kind(self.kind)
        _check_frequency("frequency_hz", self.frequency_hz)
        _check_zeta("zeta", self.zeta)
        times, amps = _impulses(self.kind, float(self.frequency_hz), float(self.zeta))
        for name, got, want in (("times", self.times, times), ("amplitudes", self.amplitudes, amps)):
            ok = isinstance(got, tuple) and len(got) == len(want)
            ok = ok and all(isinstance(v, (int, float)) and math.isfinite(v) for v in got)
            if not (ok and np.allclose(got, want, rtol=1e-9, atol=1e-12)):
                raise ValueError(
                    f"{name} = {got!r}: a {self.kind} shaper at {self.frequency_hz} Hz, zeta {self.zeta} has "
                    f"{name} {tuple(round(v, 12) for v in want)} (build it with {self.kind}())"
                )

    @property
    def duration(self) -> float:
        """How much longer the shaped move lasts than the reference, s (the last impulse time)."""
        return float(self.times[-1])

    def as_dict(self) -> dict[str, object]:
        """JSON-ready view."""
        return {
            "kind": self.kind,
            "frequency_hz": float(self.frequency_hz),
            "zeta": float(self.zeta),
            "times": [float(v) for v in self.times],
            "amplitudes": [float(v) for v in self.amplitudes],
        }


def make_shaper(kind: str, frequency_hz: float, zeta: float = 0.0) -> Shaper:
    """The `kind` shaper (one of SHAPERS) for a mode of natural frequency frequency_hz (Hz) and damping ratio zeta."""
    kind = _check_kind(kind)
    f = _check_frequency("frequency_hz", frequency_hz)
    z = _check_zeta("zeta", zeta)
    times, amps = _impulses(kind, f, z)
    return Shaper(kind, f, z, times, amps)


def zv(frequency_hz: float, zeta: float = 0.0) -> Shaper:
    """Zero-vibration shaper: two impulses half a damped period apart, amplitudes {1, K} / (1 + K)."""
    return make_shaper("zv", frequency_hz, zeta)


def zvd(frequency_hz: float, zeta: float = 0.0) -> Shaper:
    """Zero-vibration-and-derivative shaper: three impulses, amplitudes {1, 2K, K^2} / (1 + K)^2."""
    return make_shaper("zvd", frequency_hz, zeta)


def residual_vibration(shaper: Shaper, frequency_hz: float, zeta: float | None = None) -> float:
    """The classic percentage residual vibration V (0..1) the impulse train leaves in a mode (Hz, zeta).

    V = exp(-zeta omega t_N) |sum_i A_i exp(zeta omega t_i) exp(j omega_d t_i)| (Singer & Seering): the residual
    amplitude at the last impulse t_N over the initial amplitude of one unit impulse (or unshaped step); the
    same-time ratio to the unshaped response is V exp(zeta omega t_N). zeta defaults to the shaper's.
    """
    f = _check_frequency("frequency_hz", frequency_hz)
    z = shaper.zeta if zeta is None else _check_zeta("zeta", zeta)
    w = 2.0 * math.pi * f
    wd = w * math.sqrt(1.0 - z * z)
    t = np.asarray(shaper.times)
    a = np.asarray(shaper.amplitudes)
    s = np.sum(a * np.exp(z * w * (t - t[-1])) * np.exp(1j * wd * t))
    return float(abs(s))


def robustness(shaper: Shaper, ratios: np.ndarray) -> np.ndarray:
    """V (`residual_vibration`) at actual/design frequency ratios, damping the shaper's: the sensitivity curve."""
    r = np.asarray(ratios, dtype=float)
    if r.ndim != 1 or r.size == 0 or not np.all(np.isfinite(r)) or not np.all(r > 0):
        raise ValueError(f"ratios = {ratios!r}: need a non-empty 1-D array of finite ratios > 0")
    return np.array([residual_vibration(shaper, float(v) * shaper.frequency_hz) for v in r])


def insensitivity(shaper: Shaper, level: float = 0.05) -> tuple[float, float]:
    """(lo, hi): the actual/design frequency ratios either side of 1 where V first reaches `level` (0 < level < 0.5).

    hi - lo is the classic insensitivity width (undamped: ZV 0.064, ZVD 0.287 at 5 %): V is walked out from its
    zero at ratio 1 in steps of 1/64 (lo down to 0.01, hi up to 3) and the crossing bisected. ValueError if V
    stays below `level` over that range (a heavily damped design).
    """
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0.0 < level < 0.5:
        raise ValueError(f"level = {level!r}: allowed 0 < level < 0.5")
    f0 = shaper.frequency_hz
    grid_lo = 1.0 - np.arange(1, 64) / 64.0 * 0.99  # 1 -> 0.01
    grid_hi = 1.0 + np.arange(1, 129) / 64.0  # 1 -> 3

    def v(r: float) -> float:
        return residual_vibration(shaper, min(max(r * f0, MIN_FREQUENCY_HZ), MAX_FREQUENCY_HZ))

    def edge(grid: np.ndarray) -> float:
        near = 1.0
        for r in grid:
            if v(float(r)) >= level:
                a, b = near, float(r)
                for _ in range(60):
                    mid = 0.5 * (a + b)
                    a, b = (mid, b) if v(mid) < level else (a, mid)
                return 0.5 * (a + b)
            near = float(r)
        raise ValueError(f"level = {level!r}: V stays below it for ratios {grid[0]:.3g} .. {grid[-1]:.3g}")

    return edge(grid_lo), edge(grid_hi)


def shaped_sample(traj: Quintic, shaper: Shaper, t: float) -> tuple[float, float, float]:
    """(position m, velocity m/s, acceleration m/s^2) of the shaped reference sum_i A_i traj(t - t_i) at time t."""
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise ValueError(f"t = {t!r} s: must be a finite number")
    return Shaped(traj, shaper.times, shaper.amplitudes).sample(t)  # the supervisor's own shaped move


@dataclass(frozen=True)
class SliderMode:
    """One lightly damped out-of-plane mode of the linearisation and how much a slider step excites it in p_mz."""

    eigenvalue: complex  #: continuous-time, Im > 0
    frequency_hz: float  #: natural frequency |lambda| / 2 pi
    zeta: float  #: damping ratio -Re(lambda) / |lambda|
    excitation: float  #: p_mz amplitude left in this mode per m of fast slider step, 2 |r lambda| (m/m)
    states: tuple[str, ...]  #: coordinates by share of the mode's kinetic energy, largest first

    @property
    def damped_frequency_hz(self) -> float:
        """Frequency of the free oscillation, Hz (what an FFT of p_mz shows)."""
        return abs(self.eigenvalue.imag) / (2.0 * math.pi)

    def as_dict(self) -> dict[str, object]:
        return {
            "eigenvalue": [self.eigenvalue.real, self.eigenvalue.imag],
            "frequency_hz": self.frequency_hz,
            "zeta": self.zeta,
            "excitation": self.excitation,
            "states": list(self.states),
        }


def slider_system(
    model: Model, p_s: float, policy: str | Policy = "plumb", slider: str = "force"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, mass matrix (6, 6)) of the linearisation (eq 13) at the equilibrium of p_s, slider inputs only.

    force: the 12 states of eq 13, B (12, 1) = df/df_s. stepper: the slider's motion is imposed, so the states are
    the 10 of (p_mz .. theta_p2) and B (10, 3) takes [p_s, dp_s, ddp_s]: rows 1-5 of eq 10 linearised,
    M_rr ddq_r + (K q + D dq)_r + M_r6 ddp_s = 0 with K = -M A_q, D = -M A_dq from the force-driven Jacobians (the
    static residual that d(M^-1)/dq multiplies vanishes at equilibrium).
    """
    if slider not in SLIDER_DRIVES:
        raise ValueError(f"slider = {slider!r}: allowed {list(SLIDER_DRIVES)}")
    travel = model.params.travel
    if isinstance(p_s, bool) or not isinstance(p_s, (int, float)) or not (math.isfinite(p_s) and abs(p_s) <= travel):
        raise ValueError(f"p_s = {p_s!r} m: must be a finite slider position within [-{travel}, {travel}] m")
    eq = solve_equilibrium(model, float(p_s), policy)  # EquilibriumError (a ValueError) names the policy
    A, B = model.jacobians(eq.x_r, eq.u_r)
    M = model.mass_matrix(eq.x_r[0::2])
    if slider == "force":
        return A, B[:, 2:3].copy(), M
    K, D = -M @ A[1::2, 0::2], -M @ A[1::2, 1::2]
    Mr_inv = np.linalg.inv(M[:5, :5])
    Ar = np.zeros((10, 10))
    Ar[0::2, 1::2] = np.eye(5)
    Ar[1::2, 0::2] = -Mr_inv @ K[:5, :5]
    Ar[1::2, 1::2] = -Mr_inv @ D[:5, :5]
    Br = np.zeros((10, 3))
    Br[1::2] = -Mr_inv @ np.column_stack([K[:5, 5], D[:5, 5], M[:5, 5]])
    return Ar, Br, M


def slider_modes(model: Model, p_s: float, policy: str | Policy = "plumb", slider: str = "force") -> list[SliderMode]:
    """The lightly damped (zeta < LIGHT_DAMPING) out-of-plane modes at slider position p_s, most excited first.

    Out-of-plane: the coordinate with the largest share of the mode's kinetic energy (|v_q,i| sqrt(M_ii)) is
    p_mz, alpha_m or beta_m. Excitation: the p_mz amplitude a fast unit slider step leaves in the mode, from the
    residue at lambda of the input -> p_mz transfer times the step's input (stepper: p_s = 1/s, i.e.
    [1, s, s^2] / s on B's columns; force: the doublet m_s s that moves a free slider by 1 m).
    """
    A, B, M = slider_system(model, p_s, policy, slider)
    lam, V = np.linalg.eig(A)
    W = np.linalg.inv(V)
    n_q = A.shape[0] // 2
    weights = np.sqrt(np.diag(M))[:n_q]
    out: list[SliderMode] = []
    for i, ev in enumerate(lam):
        ev = complex(ev)
        wn = abs(ev)
        if ev.imag <= 1e-9 * max(1.0, wn):
            continue  # real poles and the lower member of each pair
        zeta = -ev.real / wn
        energy = np.abs(V[0::2, i]) * weights
        order = np.argsort(-energy)
        names = tuple(_Q_NAMES[j] for j in order if energy[j] > 1e-3 * energy.max())
        if not (zeta < LIGHT_DAMPING and names[0] in _OUT_OF_PLANE):
            continue
        if slider == "force":
            step = B[:, 0] * model.params.m_s * ev
        else:
            step = B @ np.array([1.0, ev, ev * ev]) / ev
        residue = V[0, i] * (W[i] @ step)  # p_mz is state 0 in both systems
        out.append(SliderMode(ev, wn / (2.0 * math.pi), float(zeta), float(2.0 * abs(residue)), names))
    return sorted(out, key=lambda m: -m.excitation)


def dominant_mode(
    model: Model, p_s: float, policy: str | Policy = "plumb", *, slider: str = "force"
) -> tuple[float, float]:
    """(natural frequency Hz, damping ratio) of the out-of-plane mode a slider move at p_s excites most in p_mz."""
    found = slider_modes(model, p_s, policy, slider)
    if not found:
        raise ValueError(
            f"p_s = {p_s!r} m: no lightly damped (zeta < {LIGHT_DAMPING}) out-of-plane mode to shape for "
            f"(policy {policy!r}, slider {slider!r})"
        )
    return found[0].frequency_hz, found[0].zeta


def shaper_at(model: Model, p_s: float, kind: str, policy: str | Policy = "plumb", *, slider: str = "force") -> Shaper:
    """The `kind` shaper (zv, zvd) for the dominant out-of-plane mode at slider position p_s (m)."""
    kind = _check_kind(kind)
    return make_shaper(kind, *dominant_mode(model, p_s, policy, slider=slider))


@dataclass(frozen=True, eq=False)
class ShaperSchedule:
    """The `kind` shaper for each move's target over the travel: `at(p_s)` (the hook `Supervisor(shaper=...)` calls).

    The dominant mode is solved at `points` slider positions (numpy data, picklable with a GainSchedule) and its
    frequency and damping interpolated linearly in p_s (Table 1: they vary by 0.1 % over the travel).
    """

    kind: str
    p_s: np.ndarray  #: grid of slider positions, m (increasing)
    frequency_hz: np.ndarray  #: dominant mode's natural frequency at each, Hz
    zeta: np.ndarray  #: and its damping ratio
    slider: str = "force"

    def at(self, p_s: float) -> Shaper:
        """The shaper for a move to slider position p_s (m), clamped to the grid."""
        if isinstance(p_s, bool) or not isinstance(p_s, (int, float)) or not math.isfinite(p_s):
            raise ValueError(f"p_s = {p_s!r} m: must be a finite number")
        f = float(np.interp(p_s, self.p_s, self.frequency_hz))
        return make_shaper(self.kind, f, float(np.interp(p_s, self.p_s, self.zeta)))


def shaper_schedule(
    model: Model, kind: str, policy: str | Policy = "plumb", *, slider: str = "force", points: int = 13
) -> ShaperSchedule:
    """A `ShaperSchedule` of `kind`: the dominant out-of-plane mode at `points` (2..101) positions over the travel."""
    kind = _check_kind(kind)
    if isinstance(points, bool) or not isinstance(points, int) or not 2 <= points <= 101:
        raise ValueError(f"points = {points!r}: allowed an integer in 2..101")
    grid = np.linspace(-model.params.travel, model.params.travel, points)
    modes = np.array([dominant_mode(model, float(p), policy, slider=slider) for p in grid])
    return ShaperSchedule(kind, grid, modes[:, 0].copy(), modes[:, 1].copy(), slider)
