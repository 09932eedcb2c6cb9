"""The candidate library of `discover` and its sparse regression: readable functions of state and inputs.

`library` builds the columns an engineer can read as a term (`umm_engine.lab.terms` expressions):
monomials of the coordinates and rates up to degree 3 (cross products included), ``abs(v)*v`` and
``sign(v)`` of every rate, sin/cos of the pendulum angles, the inputs and their products with every
coordinate and rate. `prune` keeps what the record can identify (drops near-constant and near-collinear
columns, simplest first). `forward_select` is the sparse regression: orthogonal matching pursuit on
normalised columns, the sparsity chosen on held-out samples (a column enters only while it lowers the
held-out error clearly), which suits a record of a few thousand autocorrelated samples better than a
threshold on hundreds of jointly fitted coefficients.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np

from umm_engine.lab.terms import RATES, ROWS

ANGLES = ("theta_p1", "theta_p2")


def _monomial(names: tuple[str, ...]) -> str:
    """('p_s', 'p_mz') -> 'p_s*p_mz'; repeated names become powers ('dp_mz**3')."""
    parts, seen = [], []
    for n in names:
        if n not in seen:
            seen.append(n)
    for n in seen:
        k = names.count(n)
        parts.append(n if k == 1 else f"{n}**{k}")
    return "*".join(parts)


def library(signals: Mapping[str, np.ndarray], slider_mode: str = "kinematic") -> tuple[list[str], np.ndarray]:
    """Candidate expressions and their columns (N, m) evaluated on `signals` (name -> (N,) array).

    Ordered simplest first (degree 1, then |v|v, sign, sin/cos, inputs, degree 2, products with inputs,
    degree 3), so pruning keeps the simplest of collinear columns.
    """
    states = [*ROWS, *RATES]
    order = states[::-1]  # descending, so a monomial reads 'p_s*p_mz' (the other coordinate first)
    inputs = ["tau_p1", "tau_p2"] + (["f_s"] if slider_mode == "force" else [])
    exprs: list[str] = []
    cols: list[np.ndarray] = []

    def add(expr: str, col: np.ndarray) -> None:
        exprs.append(expr)
        cols.append(np.asarray(col, dtype=float))

    for v in order:
        add(v, signals[v])
    for v in RATES[::-1]:
        add(f"abs({v})*{v}", np.abs(signals[v]) * signals[v])
        add(f"sign({v})", np.sign(signals[v]))
    for a in ANGLES:
        add(f"sin({a})", np.sin(signals[a]))
        add(f"cos({a})", np.cos(signals[a]))
    for i in inputs:
        add(i, signals[i])
    for combo in combinations_with_replacement(order, 2):
        add(_monomial(combo), signals[combo[0]] * signals[combo[1]])
    for i in inputs:
        for v in order:
            add(f"{i}*{v}", signals[i] * signals[v])
    for combo in combinations_with_replacement(order, 3):
        add(_monomial(combo), signals[combo[0]] * signals[combo[1]] * signals[combo[2]])
    return exprs, np.column_stack(cols)


def prune(columns: np.ndarray, rows: slice, rel_tol: float = 0.02) -> np.ndarray:
    """Indices of the columns to keep: not near-constant, not within `rel_tol` of the span of earlier kept ones.

    Measured on `rows` (the fitting samples), columns centred (the regression has an intercept): a column
    whose part orthogonal to the kept ones has a norm below rel_tol of its own carries no identifiable term.
    Gram-Schmidt done on the Gram matrix, all columns' projections updated at once per kept column (the rows of
    L^-1 G of an incremental Cholesky factor L), so it costs m^2 per kept column, not a solve per column.
    """
    X = columns[rows]
    X = X - X.mean(axis=0)
    norms = np.linalg.norm(X, axis=0)
    scale = np.linalg.norm(columns[rows], axis=0)
    live = norms > 1e-9 * np.maximum(scale, 1e-300)
    Z = np.zeros_like(X)
    Z[:, live] = X[:, live] / norms[live]
    G = Z.T @ Z
    m = X.shape[1]
    P = np.zeros((m, m))  # row i: the i-th kept column's orthonormal direction, as projections of every column
    explained = np.zeros(m)  # squared norm of each column's projection on the kept directions
    keep: list[int] = []
    for j in range(m):
        if not live[j]:
            continue
        k = len(keep)
        r2 = 1.0 - explained[j]
        if r2 < rel_tol**2:
            continue
        row = (G[j] - P[:k, j] @ P[:k]) / np.sqrt(r2)
        P[k] = row
        explained += row**2
        keep.append(j)
    return np.array(keep, dtype=int)


@dataclass(frozen=True)
class Selection:
    """The sparse fit of one row: chosen columns, their coefficients (natural units), held-out evidence."""

    columns: tuple[int, ...]
    coefficients: tuple[float, ...]
    holdout_gain: float  #: held-out error variance explained: 1 - MSE(chosen) / MSE(intercept only), -
    path_mse: tuple[float, ...]  #: held-out MSE after 0, 1, 2, ... columns


def normalise(X: np.ndarray) -> np.ndarray:
    """Columns centred and scaled to unit standard deviation (a constant column stays zero)."""
    sd = X.std(axis=0)
    sd[sd == 0] = 1.0
    return (X - X.mean(axis=0)) / sd


def _lstsq(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    A = np.column_stack([np.ones(len(y)), X])
    return np.linalg.lstsq(A, y, rcond=None)[0]


def _predict(beta: np.ndarray, X: np.ndarray) -> np.ndarray:
    return beta[0] + X @ beta[1:]


def forward_select(
    columns: np.ndarray,
    y: np.ndarray,
    fit: slice,
    hold: slice,
    max_terms: int = 3,
    min_gain: float = 0.02,
    normalised: np.ndarray | None = None,
) -> Selection:
    """Orthogonal matching pursuit of y on the columns (intercept always in), stopped on held-out samples.

    A column enters while it lowers the held-out MSE by at least `min_gain` of the intercept-only MSE; the
    candidate at each step is the column most correlated with the current fitting-segment residual.
    normalised: `normalise(columns[fit])`, when several targets share the columns.
    """
    Xf, yf, Xh, yh = columns[fit], y[fit], columns[hold], y[hold]
    Zf = normalise(Xf) if normalised is None else normalised
    chosen: list[int] = []
    beta = np.array([float(np.mean(yf))])
    mse0 = float(np.mean((yh - beta[0]) ** 2))
    path = [mse0]
    best = (chosen.copy(), beta)
    resid = yf - beta[0]
    for _ in range(max_terms):
        score = np.abs(Zf.T @ resid)
        score[chosen] = -1.0
        j = int(np.argmax(score))
        trial = [*chosen, j]
        b = _lstsq(Xf[:, trial], yf)
        mse = float(np.mean((yh - _predict(b, Xh[:, trial])) ** 2))
        if path[-1] - mse < min_gain * mse0:
            break
        chosen, beta = trial, b
        path.append(mse)
        best = (chosen.copy(), beta)
        resid = yf - _predict(b, Xf[:, trial])
    cols, b = best
    gain = 1.0 - path[-1] / mse0 if mse0 > 0 else 0.0
    return Selection(tuple(cols), tuple(float(v) for v in b[1:]), gain, tuple(path))
