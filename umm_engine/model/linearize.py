"""Linearisation (eq 13), ZOH discretisation, modes and stability verdicts."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from umm_engine.model.dynamics import C_OUT, STATE_NAMES, Model

if TYPE_CHECKING:
    import control


@dataclass(frozen=True)
class LinearModel:
    """dx = A (x - x_r) + B (u - u_r), y = C x, around (x_r, u_r); discrete when dt > 0."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    x_r: np.ndarray
    u_r: np.ndarray
    dt: float = 0.0  #: 0 for continuous time, else the sampling period in s
    state_names: tuple[str, ...] = STATE_NAMES  #: names of the states, (q, dq) pairs interleaved

    def ss(self) -> control.StateSpace:
        """As a python-control state-space system."""
        import control  # lazy: python-control imports matplotlib (~0.8 s); `modes` and `umm compare` need neither

        return control.ss(self.A, self.B, self.C, np.zeros((self.C.shape[0], self.B.shape[1])), self.dt)

    def discretize(self, dt: float) -> LinearModel:
        """Zero-order-hold discretisation at dt (Ts or Delta_T)."""
        if self.dt != 0.0:
            raise ValueError("discretize: model is already discrete")
        if not dt > 0:
            raise ValueError(f"dt = {dt!r}: must be > 0")
        import control

        d = control.sample_system(self.ss(), dt, method="zoh")
        return LinearModel(np.asarray(d.A), np.asarray(d.B), np.asarray(d.C), self.x_r, self.u_r, dt, self.state_names)

    def reduced(self, states: slice | list[int], inputs: slice | list[int]) -> LinearModel:
        """The sub-model on some states and inputs (e.g. the 10 platform/pendulum states of eq 25b)."""
        A = self.A[np.ix_(_idx(states, 12), _idx(states, 12))]
        B = self.B[np.ix_(_idx(states, 12), _idx(inputs, 3))]
        C = self.C[:, _idx(states, 12)]
        names = tuple(self.state_names[i] for i in _idx(states, 12))
        return LinearModel(A, B, C, self.x_r[_idx(states, 12)], self.u_r[_idx(inputs, 3)], self.dt, names)


def _idx(sel: slice | list[int], n: int) -> list[int]:
    return list(range(n))[sel] if isinstance(sel, slice) else list(sel)


def linearize(model: Model, x_r: np.ndarray, u_r: np.ndarray) -> LinearModel:
    """A = df/dx, B = df/du at (x_r, u_r) from the analytic Jacobians; C selects the outputs of eq 13."""
    A, B = model.jacobians(x_r, u_r)
    return LinearModel(A, B, C_OUT.copy(), np.asarray(x_r, float).copy(), np.asarray(u_r, float).copy())


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of A (a complex pair counted once)."""

    eigenvalue: complex
    frequency_hz: float  #: natural frequency |lambda| / 2 pi
    damping_ratio: float  #: -Re(lambda) / |lambda| (+-1 for a real pole; 1 for a pole at 0)
    states: tuple[str, ...]  #: the coordinates that move most, largest first

    def as_dict(self) -> dict[str, object]:
        return {
            "eigenvalue": [self.eigenvalue.real, self.eigenvalue.imag],
            "frequency_hz": self.frequency_hz,
            "damping_ratio": self.damping_ratio,
            "states": list(self.states),
        }


def modes(lin: LinearModel, model: Model | None = None, top: int = 2) -> list[Mode]:
    """Continuous-time modes of A: natural frequency, damping ratio and the coordinates that move.

    Participation is the eigenvector's position part weighted by sqrt(M_ii) at x_r when a model is
    given for the full 12-state model (each coordinate's share of the mode's kinetic energy), else
    unweighted. A complex pair is reported once (its member with Im > 0); repeated modes all appear.
    """
    if lin.dt:
        raise ValueError("modes: pass the continuous-time model")
    lam, V = np.linalg.eig(lin.A)
    n_q = lin.A.shape[0] // 2
    weights = np.ones(n_q)
    if model is not None and n_q == 6:
        weights = np.sqrt(np.diag(model.mass_matrix(lin.x_r[0::2])))
    positions = lin.state_names[0::2]
    out: list[Mode] = []
    for i in np.argsort(np.abs(lam), kind="stable"):
        ev = complex(lam[i])
        if ev.imag < 0 and abs(ev.imag) > 1e-12 * max(1.0, abs(ev)):
            continue
        wn = abs(ev)
        zeta = 1.0 if wn < 1e-12 else -ev.real / wn
        amp = np.abs(V[0::2, i]) * weights
        order = np.argsort(-amp)
        names = tuple(positions[j] for j in order[:top] if amp[j] > 1e-3 * amp.max())
        out.append(Mode(ev, wn / (2 * math.pi), float(zeta), names))
    return out


def stability(lin: LinearModel, tol: float = 1e-9) -> str:
    """'stable', 'marginal' (a pole on the boundary, e.g. the free slider) or 'unstable'."""
    lam = np.linalg.eigvals(lin.A)
    margin = np.abs(lam) - 1.0 if lin.dt else lam.real
    worst = float(np.max(margin))
    if worst < -tol:
        return "stable"
    return "marginal" if worst <= tol else "unstable"
