"""The exact nonlinear UMM model (eq 10-12): dynamics, energy, end effector and analytic Jacobians."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umm_engine.model import kernels as _k
from umm_engine.model.effects.base import Effect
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
    """The UMM plant: Table 1 parameters plus optional effects (see `effects.py`)."""

    params: Params
    effects: tuple[Effect, ...] = ()
    _p: np.ndarray = field(init=False, repr=False, compare=False)
    _k: np.ndarray = field(init=False, repr=False, compare=False)
    _K_ext: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_p", self.params.vector())
        object.__setattr__(self, "_k", linear_coefficients(self.params))
        K_ext = np.zeros((6, 6))
        for e in self.effects:
            K = e.stiffness(self.params)
            if K is not None:
                K_ext = K_ext + np.asarray(K, dtype=float)
        object.__setattr__(self, "_K_ext", K_ext)

    @property
    def K_ext(self) -> np.ndarray:
        """Sum of the effects' constant linear stiffness matrices (6x6), compiled into the kernels."""
        return self._K_ext

    @property
    def compiled(self) -> bool:
        """True when every effect is a constant linear stiffness, so the compiled kernels cover the plant."""
        return all(e.stiffness_only for e in self.effects)

    @property
    def p(self) -> np.ndarray:
        """Parameter vector of the symbolic model (read-only use)."""
        return self._p

    @property
    def k(self) -> np.ndarray:
        """Stiffness/damping coefficient vector (read-only use)."""
        return self._k

    def acting_input(self, t: float, u: np.ndarray) -> np.ndarray:
        """The input that acts after every effect's input transform."""
        u = np.asarray(u, dtype=float)
        for e in self.effects:
            u = e.transform_input(t, u)
        return u

    def extra_force(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Sum of the effects' generalised forces (6,)."""
        total = np.zeros(6)
        for e in self.effects:
            f = e.generalized_force(t, x, u, self.params)
            if f is not None:
                total += f
        return total

    def measure(self, t: float, x: np.ndarray) -> np.ndarray:
        """The state as the sensors report it (every effect's output transform)."""
        for e in self.effects:
            x = e.transform_output(t, x)
        return x

    def rhs(self, t: float, x: np.ndarray, u: np.ndarray, q_ext: np.ndarray | None = None) -> np.ndarray:
        """dx/dt = f(t, x, u) (eq 12) with the slider force-driven; q_ext adds generalised forces."""
        x = np.ascontiguousarray(x, dtype=float)
        u = self.acting_input(t, u)
        ext = self.extra_force(t, x, u)
        if q_ext is not None:
            ext = ext + q_ext
        dx = np.empty(12)
        _k.derivative(
            x,
            u,
            ext,
            self._K_ext,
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
        u = self.acting_input(t, u)
        ext = self.extra_force(t, x, u)
        if q_ext is not None:
            ext = ext + q_ext
        dx = np.empty(12)
        f = _k.derivative(
            x,
            u,
            ext,
            self._K_ext,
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
        return self.gravity(q) + self.elastic(q) + self._K_ext @ q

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
            self._K_ext,
            self._p,
            self._k,
            A,
            B,
        )
        return A, B
