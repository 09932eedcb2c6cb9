"""Controller gain presets: the paper's Table 2 ("paper-sim") and Table 3 ("paper-exp"), and ours.

A preset holds the numbers; a `Reading` says how they enter `AffineLaw` (the tables are ambiguous, see
docs/CONTROLLERS.md). `python -m umm_engine.control.readings` prints the readings study (spectral radii of eqs 28-30).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

CONTROLLER_NAMES = ("open-loop", "mpc-i", "mpc-pi", "lqr-i", "mpc-c")
PRESET_NAMES = ("paper-sim", "paper-exp", "ours")
#: Slider force bound where the tables give none (MPC+PI, open loop): the MPC-I's +-10 N of Tables 2-3.
SLIDER_FORCE_BOUND = 10.0


@dataclass(frozen=True)
class Reading:
    """How printed gains map onto `AffineLaw` (the readings study of docs/CONTROLLERS.md)."""

    #: "z": K_fbi multiplies the integrator z (Theorems 1-2, eqs 28-30, Fig. 5's integral compensator);
    #: "e": K_fbi multiplies the error r - y (eqs 24 and 27 as printed: a proportional term).
    fbi_on: str = "z"
    #: "time": z is the time integral (per-sample gain K_fbi Ts; gains in 1/s units);
    #: "sum": z(k+1) = z(k) + e(k) as eq 14 with the gain as printed (per-sample units).
    integrator: str = "time"
    #: The same choice for the PI's sum in eq 27 (K_i).
    pi_integral: str = "time"
    #: Terminal weight P: "Q", "lyapunov" (A P A' - P = -Q as printed), "lyapunov-T" (A' P A - P = -Q),
    #: "riccati" (DARE; ours only). See `mpc.terminal_weight`.
    terminal: str = "Q"

    def __post_init__(self) -> None:
        allowed = {
            "fbi_on": ("z", "e"),
            "integrator": ("sum", "time"),
            "pi_integral": ("sum", "time"),
            "terminal": ("Q", "lyapunov", "lyapunov-T", "riccati"),
        }
        for name, values in allowed.items():
            if getattr(self, name) not in values:
                raise ValueError(f"reading {name} = {getattr(self, name)!r}: allowed {list(values)}")

    def label(self) -> str:
        return f"fbi_on={self.fbi_on} integrator={self.integrator} pi={self.pi_integral} P={self.terminal}"


@dataclass(frozen=True)
class MPCIPreset:
    """MPC with integral action (eq 24). Units: Q per state unit^2 (m, rad, m/s, rad/s), R per (N m)^2 / N^2."""

    name: str
    source: str  #: where the numbers come from
    Q: tuple[float, ...]  #: diagonal of the 12x12 state weight
    R: tuple[float, float, float]  #: diagonal of the input weight (tau_p1, tau_p2, f_s)
    K_fbi: tuple[float, float, float]  #: integral compensator gains on [theta_p1, theta_p2, p_s] errors
    u_max: tuple[float, float, float]  #: input bounds +-: N m, N m, N
    reading: Reading
    policy: str  #: default equilibrium policy
    Np: int = 5  #: prediction horizon, steps of dT
    Nc: int = 5  #: control horizon, steps
    dT: float = 0.02  #: prediction-model step Delta_T, s
    Ts: float = 0.01  #: controller sample time, s
    notes: str = ""
    P: tuple[float, ...] | None = None  #: explicit terminal-weight diagonal (12); None: per `reading.terminal`


@dataclass(frozen=True)
class MPCPIPreset:
    """MPC+PI with integral action (eqs 25-27): MPC on 10 states/2 torques, PI on the slider."""

    name: str
    source: str
    Q: tuple[float, ...]  #: diagonal of the 10x10 state weight (platform and pendulums)
    R: tuple[float, float]  #: diagonal of the pendulum torque weight
    K_fbi: tuple[float, float, float]  #: integral compensator gains on [theta_p1, theta_p2, p_s] errors
    K_pi: tuple[float, float]  #: slider PI [K_i, K_p] on p_s_ref - p_s (eq 27): N/(m sample or s), N/m
    u_max: tuple[float, float, float]  #: +-[tau_p1, tau_p2, f_s] bounds: N m, N m, N (f_s: ours, see module)
    reading: Reading
    policy: str
    Np: int = 5
    Nc: int = 5
    dT: float = 0.02
    Ts: float = 0.01
    notes: str = ""
    P: tuple[float, ...] | None = None  #: explicit terminal-weight diagonal (10); None: per `reading.terminal`


@dataclass(frozen=True)
class OpenLoopPreset:
    """The paper's baseline: slider PI only, no pendulum input; always at the plumb equilibrium."""

    name: str
    source: str
    K_pi: tuple[float, float]  #: [K_i, K_p] as in the MPC+PI
    f_max: float  #: slider force bound, N
    reading: Reading  #: only pi_integral matters
    policy: str = "plumb"
    Ts: float = 0.01
    notes: str = ""


@dataclass(frozen=True)
class LQRIPreset:
    """Our LQR with integral action on the Ts-discrete augmented model (eq 14)."""

    name: str
    source: str
    Q: tuple[float, ...]  #: diagonal of the 12x12 state weight
    Qz: tuple[float, float, float]  #: diagonal weight of the per-sample integrators z
    R: tuple[float, float, float]  #: diagonal input weight
    u_max: tuple[float, float, float]
    policy: str
    Ts: float = 0.01
    notes: str = ""


@dataclass(frozen=True)
class MPCCPreset:
    """Constrained MPC with integral action (eqs 21-22 solved online as a QP, eq 24's K_fbi): as `MPCIPreset`, plus
    the state constraints the QP enforces (pendulum angles, slider speed; the travel comes from the model)."""

    name: str
    source: str
    Q: tuple[float, ...]  #: diagonal of the 12x12 state weight
    R: tuple[float, float, float]  #: diagonal of the input weight (tau_p1, tau_p2, f_s)
    K_fbi: tuple[float, float, float]  #: integral compensator gains on [theta_p1, theta_p2, p_s] errors
    u_max: tuple[float, float, float]  #: input bounds +- on the TOTAL input: N m, N m, N
    reading: Reading
    policy: str
    Np: int = 20  #: prediction horizon, steps of dT (20 x 0.02 s: the QP previews 0.4 s of the move)
    Nc: int = 20  #: control horizon, steps (free inputs; beyond Nc the input follows the reference's)
    dT: float = 0.02  #: prediction-model step Delta_T, s
    Ts: float = 0.01  #: controller sample time, s
    theta_max_deg: float = 60.0  #: |theta_p1|, |theta_p2| bound over the horizon, deg (soft)
    v_max: float = 0.3  #: |dp_s| bound over the horizon, m/s (soft; the rig's top speed)
    notes: str = ""
    P: tuple[float, ...] | None = None  #: explicit terminal-weight diagonal (12); None: per `reading.terminal`


Preset = MPCIPreset | MPCPIPreset | OpenLoopPreset | LQRIPreset | MPCCPreset

_TABLE2_MPCI_Q = (100.0, 100.0, 1.0, 1.0, 1.0, 10.0, 1.0, 1.0, 1.0, 1.0, 150.0, 0.0)
_TABLE3_Q10 = (0.01, 1.0, 0.5, 1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0)

#: The reading we use for the paper's numbers (docs/CONTROLLERS.md explains the choice).
PAPER_READING = Reading(fbi_on="z", integrator="time", pi_integral="time", terminal="lyapunov-T")


def _presets() -> dict[tuple[str, str], Preset]:
    """All shipped presets keyed by (controller, preset); built fresh (no module-level mutable state)."""
    mpc_bounds = (3.0, 3.0, 10.0)
    return {
        ("mpc-i", "paper-sim"): MPCIPreset(
            name="paper-sim",
            source="Table 2, MPC with integral action",
            Q=_TABLE2_MPCI_Q,
            R=(0.014, 0.014, 0.0015),
            K_fbi=(1.0, 1.0, 22.75),
            u_max=mpc_bounds,
            reading=PAPER_READING,
            policy="paper",
            notes="Table 2 prints both P = Lyapunov solution and P = Q; neither is stable on the exact model. "
            "The stable reading (lyapunov-T) has an indefinite P and QP Hessian: a reconstruction",
        ),
        ("mpc-i", "paper-exp"): MPCIPreset(
            name="paper-exp",
            source="Table 3, MPC with integral action",
            Q=(0.01, 1.0, 0.5, 1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 150.0, 0.0),
            R=(0.014, 0.014, 0.0015),
            K_fbi=(1.0, 1.0, 22.75),
            u_max=mpc_bounds,
            reading=PAPER_READING,
            policy="paper",
            notes="Table 3 prints P = Q, unstable on the exact model. The stable reading (lyapunov-T) has an "
            "indefinite P and QP Hessian: a reconstruction",
        ),
        ("mpc-pi", "paper-sim"): MPCPIPreset(
            name="paper-sim",
            source="Table 2, MPC+PI with integral action (Q printed as a second 'R_p')",
            Q=(1.5e4, 1.5e4, 1e2, 1e2, 2e2, 2e2, 1.0, 1.0, 1.0, 1.0),
            R=(0.3, 0.3),
            K_fbi=(1.0, 1.0, 1.0),
            K_pi=(30.0, 50.0),
            u_max=(3.0, 3.0, SLIDER_FORCE_BOUND),
            reading=PAPER_READING,
            policy="paper",
            notes="Table 2 prints P = Lyapunov solution; slider bound 10 N is ours",
        ),
        ("mpc-pi", "paper-exp"): MPCPIPreset(
            name="paper-exp",
            source="Table 3, MPC+PI with integral action",
            Q=_TABLE3_Q10,
            R=(0.014, 0.014),
            K_fbi=(1.0, 1.0, 35.0),
            K_pi=(0.0, 30.0),
            u_max=(3.0, 3.0, SLIDER_FORCE_BOUND),
            reading=PAPER_READING,
            policy="paper",
            notes="Table 3 prints P = Q; slider bound 10 N is ours",
        ),
        ("mpc-c", "paper-sim"): MPCCPreset(
            name="paper-sim",
            source="Table 2, MPC with integral action, constrained (the QP the paper's PLC could not run, Sec. 3.1)",
            Q=_TABLE2_MPCI_Q,
            R=(0.014, 0.014, 0.0015),
            K_fbi=(1.0, 1.0, 22.75),
            u_max=mpc_bounds,
            reading=replace(PAPER_READING, terminal="Q"),
            policy="paper",
            notes="P = Q (Table 2 prints it): the one printed terminal weight whose QP is convex (lyapunov-T's P is "
            "indefinite); at Np = 20 it is stable over the travel (at Np = 5 it is not: rho 1.0095)",
        ),
        ("open-loop", "paper-sim"): OpenLoopPreset(
            name="paper-sim",
            source="Table 2 MPC+PI's K_pi (Sec. 4.1: the same PI drives the slider)",
            K_pi=(30.0, 50.0),
            f_max=SLIDER_FORCE_BOUND,
            reading=PAPER_READING,
        ),
        ("open-loop", "paper-exp"): OpenLoopPreset(
            name="paper-exp",
            source="Table 3 MPC+PI's K_pi",
            K_pi=(0.0, 30.0),
            f_max=SLIDER_FORCE_BOUND,
            reading=PAPER_READING,
        ),
        **_ours(),
    }


def _bryson(*limits: float) -> tuple[float, ...]:
    """Diagonal weights 1 / limit^2 (Bryson's rule): each term costs 1 at its acceptable excursion."""
    return tuple(1.0 / v**2 for v in limits)


#: Acceptable excursions behind our state weights (SI units, state order of eq 12): p_mz 1 mm, dp_mz 9 mm/s
#: (1 mm at the 1.4 Hz p_mz mode), alpha and beta 0.05 deg, dalpha 0.026 rad/s and dbeta 0.05 rad/s (0.05 deg at
#: the 4.9 and 8.7 Hz tilt modes), theta 5 deg, dtheta 5 rad/s (the pendulums are the dampers: let them swing
#: fast), p_s 5 mm, dp_s 0.3 m/s (the rig's top slider speed).
_OURS_STATE_LIMITS = (
    1e-3,
    9e-3,
    math.radians(0.05),
    0.026,
    math.radians(0.05),
    0.05,
    math.radians(5.0),
    5.0,
    math.radians(5.0),
    5.0,
    5e-3,
    0.3,
)
#: mpc-c's excursions: as ours but p_mz 0.25 mm, p_s 0.3 mm and dp_s 0.03 m/s. With the move previewed, the QP
#: tracks the slider tightly and plans the move so the platform does not ring: item 3 of issue 13 (overshoot,
#: settling, residual p_mz <= 0.5 mm; measured worst 0.23 mm, 0.29 s, 0.29 mm over 10 start points and 3 noise
#: seeds, stepper slider; tests/engine/live/test_constrained_moves.py).
_MPCC_STATE_LIMITS = (2.5e-4, *_OURS_STATE_LIMITS[1:10], 3e-4, 0.03)
#: Acceptable inputs: 1 N m per pendulum (a third of the servo bound), 10 N on the slider (its bound).
_OURS_INPUT_LIMITS = (1.0, 1.0, 10.0)
#: Our slider PI [K_i, K_p]: K_p = 60 N/m gives the force-driven slider (m_s 2.121 kg, drag 13.3 N s/m)
#: about 5.3 rad/s at damping ratio 0.6; K_i = 40 N/(m s) (time reading) puts the integral zero near 0.67 rad/s.
#: A larger K_i winds up over a 0.15 m step and overshoots; a larger K_p excites the platform more.
_OURS_K_PI = (40.0, 60.0)
#: Our reading: K_fbi on the time integral of the error and the DARE terminal weight (see docs).
OURS_READING = Reading(fbi_on="z", integrator="time", pi_integral="time", terminal="riccati")


def _ours() -> dict[tuple[str, str], Preset]:
    """Our defaults, stable across the whole slider travel (docs/CONTROLLERS.md, "ours")."""
    Q = _bryson(*_OURS_STATE_LIMITS)
    R = _bryson(*_OURS_INPUT_LIMITS)
    bounds = (3.0, 3.0, SLIDER_FORCE_BOUND)
    return {
        ("open-loop", "ours"): OpenLoopPreset(
            name="ours",
            source="ours: the MPC+PI's slider PI alone",
            K_pi=_OURS_K_PI,
            f_max=SLIDER_FORCE_BOUND,
            reading=OURS_READING,
        ),
        ("mpc-i", "ours"): MPCIPreset(
            name="ours",
            source="ours: Bryson weights, DARE terminal weight",
            Q=Q,
            R=R,
            K_fbi=(1.0, 1.0, 200.0),
            u_max=bounds,
            reading=OURS_READING,
            policy="least-tilt",
            notes="K_fbi in N m/(rad s), N m/(rad s), N/(m s)",
        ),
        ("mpc-pi", "ours"): MPCPIPreset(
            name="ours",
            source="ours: Bryson weights on the 10 states, DARE terminal weight",
            Q=Q[:10],
            R=R[:2],
            K_fbi=(1.0, 1.0, 0.0),
            K_pi=_OURS_K_PI,
            u_max=bounds,
            reading=OURS_READING,
            policy="least-tilt",
            notes="the slider's integral action is the PI's K_i alone",
        ),
        ("lqr-i", "ours"): LQRIPreset(
            name="ours",
            source="ours: Bryson weights, integrators 10 rad sample and 1 m sample",
            Q=Q,
            Qz=_bryson(10.0, 10.0, 1.0),
            R=R,
            u_max=bounds,
            policy="least-tilt",
        ),
        ("mpc-c", "ours"): MPCCPreset(
            name="ours",
            source="ours: Bryson weights (p_mz 0.25 mm, p_s 0.3 mm, dp_s 0.03 m/s), DARE terminal weight, "
            "constraints solved online (QP)",
            Q=_bryson(*_MPCC_STATE_LIMITS),
            R=R,
            K_fbi=(1.0, 1.0, 200.0),
            u_max=bounds,
            reading=OURS_READING,
            policy="plumb",
            notes="plumb: least-tilt holds the pendulums at their 60 deg limit beyond |p_s| ~ 3 cm, so a move across "
            "the middle swings them 120 deg (8-10 mm overshoot measured); K_fbi in N m/(rad s), N/(m s)",
        ),
    }


def get_preset(controller: str, preset: str = "ours") -> Preset:
    """The preset for a controller name; ValueError naming the field, value and allowed values."""
    if controller not in CONTROLLER_NAMES:
        raise ValueError(f"controller = {controller!r}: allowed {list(CONTROLLER_NAMES)}")
    table = _presets()
    allowed = [p for p in PRESET_NAMES if (controller, p) in table]
    if preset not in allowed:
        raise ValueError(f"preset = {preset!r} for controller {controller!r}: allowed {allowed}")
    return table[(controller, preset)]


def available() -> dict[str, list[str]]:
    """Controller name -> preset names it accepts."""
    table = _presets()
    return {c: [p for p in PRESET_NAMES if (c, p) in table] for c in CONTROLLER_NAMES}
