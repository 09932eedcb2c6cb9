"""Output-error fit of catalog parameters with the linearised sensitivities as Jacobian (`refine`).

Trust-region least squares (scipy `trf`, within the catalog's bounds) on the residual of the nonlinear replay
(initial state held), whose Jacobian is the output sensitivity of `umm_engine.lab.screening` at the current
iterate: an iteration costs one replay of the whole record and one sensitivity pass (about half a replay
for one parameter), where finite differences cost a replay per parameter. `diagnose` fits its candidates so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.catalog import CATALOG, EffectError, LabModel
from umm_engine.lab.measurement import Measurement
from umm_engine.lab.screening import output_sensitivities, with_param


@dataclass(frozen=True, eq=False)
class RefinedFit:
    """An output-error fit with the linearised sensitivities as Jacobian: the model, its replay, the cost."""

    model: LabModel
    theta: np.ndarray  #: fitted values, in the order of `params`
    params: tuple[tuple[str, str], ...]
    uncertainty: np.ndarray  #: standard deviations (Jacobian at the optimum, inflated N / N_eff)
    outputs: dict[str, np.ndarray]  #: the fitted model's replay of the whole record (initial state held)
    replays: int  #: nonlinear replays of the whole record used
    sensitivity_passes: int  #: sensitivity passes used (each about one replay's cost)


def refine(
    meas: Measurement,
    replayer,
    model: LabModel,
    params: Sequence[tuple[str, str]],
    start: np.ndarray,
    x0: np.ndarray | str,
    scales: dict[str, float],
    rows: slice,
    max_nfev: int = 8,
) -> RefinedFit:
    """Fit catalog parameters `params` of `model` (from `start`) by output error on the samples `rows`.

    Trust-region least squares (scipy `trf`, within the catalog's bounds) whose Jacobian is the linearised
    output sensitivity at the current iterate (`output_sensitivities`), so an iteration costs one replay of
    the whole record (the held-out rest comes for free) and one sensitivity pass. x0: the initial state, held
    (an array) or estimated for every trial model ("fit", as `Replayer.run` takes it; its dependence on the
    parameters is left out of the Jacobian).
    """
    from scipy.optimize import least_squares

    from umm_engine.lab.fitting import effective_n

    if not 1 <= int(max_nfev) <= 200:
        raise ValueError(f"max_nfev = {max_nfev!r}: allowed 1..200")
    specs = []
    for effect, param in params:
        active = model.effect(effect)
        spec = active.spec if active is not None else CATALOG.get(effect)
        if spec is None:
            raise EffectError(f"refine: effect {effect!r} is not a catalog effect")
        specs.append(spec.param(param))
    lower = np.array([s.lower for s in specs])
    upper = np.array([s.upper for s in specs])
    typical = np.array([abs(s.scale) or 1.0 for s in specs])
    chans = list(scales)
    cache: dict[bytes, tuple[LabModel, dict[str, np.ndarray], np.ndarray]] = {}
    count = {"replays": 0, "passes": 0}

    def model_at(theta: np.ndarray) -> LabModel:
        mdl = model
        for (effect, param), v in zip(params, theta, strict=True):
            mdl = with_param(mdl, effect, param, float(v))
        return mdl

    def run(theta: np.ndarray):
        key = np.asarray(theta, dtype=float).tobytes()
        if key not in cache:
            mdl = model_at(theta)
            count["replays"] += 1
            try:
                rep = replayer.run(mdl, x0=x0)
                cache[key] = (mdl, {c: np.asarray(rep.outputs[c]) for c in chans}, np.asarray(rep.x))
            except FloatingPointError:  # diverged: a cost the trust region rejects
                cache[key] = (mdl, {c: np.full(meas.n, 1e6) for c in chans}, None)
        return cache[key]

    def residual(theta: np.ndarray) -> np.ndarray:
        _, out, _ = run(theta)
        r = np.concatenate([(meas.columns[c][rows] - out[c][rows]) / scales[c] for c in chans])
        return np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6)

    def jac(theta: np.ndarray) -> np.ndarray:
        mdl, _, x = run(theta)
        if x is None:
            return np.zeros((len(chans) * len(range(meas.n)[rows]), len(params)))
        count["passes"] += 1
        J = -output_sensitivities(meas, mdl, x, params).matrix(scales, rows)
        return np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)

    start = np.clip(np.asarray(start, dtype=float), lower, upper)
    sol = least_squares(
        residual,
        start,
        jac=jac,
        bounds=(lower, upper),
        x_scale=typical,
        method="trf",
        max_nfev=int(max_nfev),
        ftol=1e-3,
        xtol=1e-4,
    )
    mdl, out, _ = run(sol.x)
    r = sol.fun
    n_ch = len(chans)
    sigma2 = float(r @ r) / max(len(r) - len(params), 1)
    n_eff = min(effective_n(p) for p in np.split(r, n_ch)) * n_ch
    try:
        with np.errstate(all="ignore"):
            cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2 * len(r) / max(n_eff, 1.0)
            std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        std = np.full(len(params), np.nan)
    return RefinedFit(mdl, sol.x.copy(), tuple(params), std, out, count["replays"], count["passes"])
