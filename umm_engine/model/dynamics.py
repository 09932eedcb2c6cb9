"""The exact nonlinear UMM model (eq 10-12): dynamics, energy, end effector and analytic Jacobians."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umm_engine.model import kernels as _k
from umm_engine.model.effects.plant import PlantEffects
from umm_engine.model.effects.spec import EffectError
from umm_engine.model.effects.transforms import InputStream
from umm_engine.model.params import Params

STATE_NAMES = (
    "p_mz",
    "dp_mz",
    "alpha_m",
    "dalpha_m",
    "beta_m",
    "dbeta_m",
    "theta_p1",
    "dtheta_p1",
    "theta_p2",
    "dtheta_p2",
    "p_s",
    "dp_s",
)
INPUT_NAMES = ("tau_p1", "tau_p2", "f_s")
OUTPUT_NAMES = ("theta_p1", "theta_p2", "p_s")
Q_NAMES = STATE_NAMES[0::2]
#: Output matrix C of eq 13: rows 7, 9, 11 (1-based) of x.
C_OUT = np.zeros((3, 12))
C_OUT[0, 6] = C_OUT[1, 8] = C_OUT[2, 10] = 1.0
C_OUT.setflags(write=False)


def linear_coefficients(params: Params) -> np.ndarray:
    """[K_z, K_a, K_b, K_za, B_z, B_a, B_b, B_p, B_s + mu_fs m_s g] for the kernels."""
    return np.array(
        [
            params.K_z,
            params.K_a,
            params.K_b,
            params.K_za,
            params.B_z,
            params.B_a,
            params.B_b,
            params.B_p,
            params.slider_drag,
        ]
    )


def split(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q, dq) from the interleaved state x."""
    x = np.asarray(x, dtype=float)
    return x[0::2].copy(), x[1::2].copy()


def join(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Interleaved state x from (q, dq)."""
    x = np.empty(12)
    x[0::2] = q
    x[1::2] = dq
    return x


@dataclass(frozen=True)
class Model:
    """The UMM plant: parameters plus the effects acting on it (`PlantEffects`, umm_engine.model.effects.plant).

    `rhs` is the dynamics under the input that acts: the force-type and user effects (left-hand side of
    eq 10) and the constant stiffness enter it. Input effects act on the sampled commands (`input_stream`),
    sensor effects on what is measured (`measure`). `effects` may be given as an iterable of active effects.
    Parameter-changing effects are refused: pass their parameters (`PlantEffects.params(base)`) as `params`.
    """

    params: Params
    effects: PlantEffects = field(default_factory=PlantEffects)
    _p: np.ndarray = field(init=False, repr=False, compare=False)
    _k: np.ndarray = field(init=False, repr=False, compare=False)
    _forces: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        effects = PlantEffects.of(self.effects)
        if effects.has_params:
            names = [e.name for e in effects.active if e.kind == "params"]
            raise EffectError(
                f"Model: effect(s) {names} change the parameters; pass effects.params(base) as params and "
                "effects.without_params() as effects (LabModel.model() does)"
            )
        object.__setattr__(self, "effects", effects)
        object.__setattr__(self, "_p", self.params.vector())
        object.__setattr__(self, "_k", linear_coefficients(self.params))
        object.__setattr__(self, "_forces", effects.has_forces)

    @property
    def K_ext(self) -> np.ndarray:
        """The effects' constant stiffness (6x6; shared, do not modify), compiled into the kernels."""
        return self.effects.K

    @property
    def compiled(self) -> bool:
        """True when the compiled kernels cover the dynamics: no force-type or user effect (K_ext is compiled in)."""
        return not self._forces

    @property
    def p(self) -> np.ndarray:
        """Parameter vector of the symbolic model (read-only use)."""
        return self._p

    @property
    def k(self) -> np.ndarray:
        """Stiffness/damping coefficient vector (read-only use)."""
        return self._k

    def input_stream(self, Ts: float, initial: np.ndarray | None = None) -> InputStream:
        """The input effects at sample period Ts: `step(u_cmd)` gives the input acting over the sample."""
        return self.effects.input_stream(Ts, initial)

    def measure(self, t: float, x: np.ndarray) -> np.ndarray:
        """The state as the sensors report it (sensor effects applied; x itself when there are none)."""
        return self.effects.measure(x)

    def _ext(self, t: float, x: np.ndarray, u: np.ndarray, q_ext: np.ndarray | None) -> np.ndarray:
        """The right-hand-side generalised force for the kernels: q_ext - F_eff."""
        if not self._forces:
            return np.zeros(6) if q_ext is None else np.asarray(q_ext, dtype=float)
        ext = -self.effects.generalized_force(t, x, u)
        return ext if q_ext is None else ext + q_ext

    def rhs(self, t: float, x: np.ndarray, u: np.ndarray, q_ext: np.ndarray | None = None) -> np.ndarray:
        """dx/dt = f(t, x, u) (eq 12) with the slider force-driven, u acting; q_ext adds external forces (right)."""
        x = np.ascontiguousarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        dx = np.empty(12)
        _k.derivative(
            x,
            u,
            self._ext(t, x, u, q_ext),
            self.effects.K,
            _k.SLIDER_FORCE,
            0.0,
            self._p,
            self._k,
            np.empty((6, 6)),
            np.empty((5, 6)),
            np.empty(6),
            dx,
        )
        return dx

    def rhs_kinematic(
        self, t: float, x: np.ndarray, u: np.ndarray, slider_acc: float, q_ext: np.ndarray | None = None
    ) -> tuple[np.ndarray, float]:
        """dx/dt with the slider's acceleration imposed (stepper, measured position); also the slider force."""
        x = np.ascontiguousarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        dx = np.empty(12)
        f = _k.derivative(
            x,
            u,
            self._ext(t, x, u, q_ext),
            self.effects.K,
            _k.SLIDER_KINEMATIC,
            float(slider_acc),
            self._p,
            self._k,
            np.empty((6, 6)),
            np.empty((5, 6)),
            np.empty(6),
            dx,
        )
        return dx, f

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) of eq 10."""
        return _k.mass_matrix(np.asarray(q, dtype=float), self._p, np.empty((6, 6)))

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) of eq 10."""
        return _k.coriolis(np.asarray(q, dtype=float), np.asarray(dq, dtype=float), self._p, np.empty(6))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q) of eq 10."""
        return _k.gravity(np.asarray(q, dtype=float), self._p, np.empty(6))

    def elastic(self, q: np.ndarray) -> np.ndarray:
        """F_K of eq 10."""
        return _k.linear_forces(np.asarray(q, dtype=float), np.zeros(6), self._k, np.empty(6))

    def static_force(self, q: np.ndarray) -> np.ndarray:
        """G(q) + F_K(q) (+ the effects' linear stiffness): what the inputs must balance at rest (eq 15-20)."""
        q = np.asarray(q, dtype=float)
        return self.gravity(q) + self.elastic(q) + self.effects.K @ q

    def end_effector(self, x: np.ndarray) -> np.ndarray:
        """End-effector position p_e = [x_e, y_e, z_e] (eq 3c)."""
        q, _ = split(x)
        return _k.end_effector(q, self._p, np.empty(3))

    def energy(self, x: np.ndarray) -> float:
        """Total energy: kinetic + gravity + elastic (K_z, K_a, K_b). K_za is not conservative."""
        q, dq = split(x)
        p = self.params
        elastic = 0.5 * (p.K_z * q[0] ** 2 + p.K_a * q[1] ** 2 + p.K_b * q[2] ** 2)
        return float(_k.kinetic_energy(q, dq, self._p) + _k.potential_energy(q, self._p) + elastic)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic A = df/dx, B = df/du (eq 13) at (x, u), slider force-driven.

        Includes the effects' linear stiffness (K_ext) but not their nonlinear generalised forces.
        """
        A = np.empty((12, 12))
        B = np.empty((12, 3))
        _k.jacobians(
            np.ascontiguousarray(x, dtype=float),
            np.asarray(u, dtype=float),
            np.zeros(6),
            self.effects.K,
            self._p,
            self._k,
            A,
            B,
        )
        return A, B
