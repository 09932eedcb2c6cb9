"""Discovery on records with physics outside the catalog: the term found (row, variables, coefficient within
25 %, error then at the noise floor), or the refusal (no term, the channel and frequency of what remains).

Records are made by `synth` with user effects (the discovery is not told what is in them) or come from the
independent implementation in shared/data. The parts are checked on their own too: the residual generalised
force against the hidden force itself, the library's columns against their expressions, the pruning and the
sparse regression on known linear data.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from umm_engine.errors import FieldError
from umm_engine.lab.catalog import CustomEffect, LabModel, ParamSpec
from umm_engine.lab.discover import DiscoverSettings, discover, residual_forces
from umm_engine.lab.excitation import Excitation
from umm_engine.lab.measurement import load_measurement
from umm_engine.lab.replay import Replayer
from umm_engine.lab.synth import ExtraMode, Noise, synthesize
from umm_engine.lab.term_library import forward_select, library, prune
from umm_engine.lab.terms import ROWS, Term, terms_effect

SHARED = Path(__file__).resolve().parents[4] / "shared" / "data"
EXC = Excitation(duration=12.0)

DAMPING = Term("theta_p1", "abs(dtheta_p1)*dtheta_p1", -0.01)  #: quadratic joint damping: fit 86 % at baseline
STIFFNESS = Term("p_mz", "p_s*p_mz", -1500.0)  #: z stiffness changing along the slider: fit 71 % at baseline


def _disturbance(t, x, u, p):
    """An external periodic force on p_mz at 3.7 Hz, a function of time only (left of eq 10)."""
    F = np.zeros(6)
    F[0] = -p["a"] * np.sin(2.0 * math.pi * 3.7 * t)
    return F


DISTURBANCE = CustomEffect("shaker", _disturbance, (ParamSpec("a", "N", 0.0, 100.0, off=0.0, typical=5.0),))


def _noise_floor(effects, seed: int) -> float:
    """Mean NRMSE of the measurement against its own noise-free truth."""
    noisy, _ = synthesize(effects, EXC, seed=seed)
    clean, _ = synthesize(effects, EXC, seed=seed, noise=Noise(relative_std=0.0, quantise=False))
    vals = [
        np.linalg.norm(noisy.columns[c] - clean.columns[c]) / np.linalg.norm(noisy.columns[c] - noisy.columns[c].mean())
        for c in noisy.output_channels
    ]
    return float(np.mean(vals))


def _check_found(found, truth: Term, floor: float) -> None:
    assert len(found.terms) == 1, found.as_dict()
    term = found.terms[0]
    assert (term.row, term.variables) == (truth.row, truth.variables)
    assert term.coefficient == pytest.approx(truth.coefficient, rel=0.25)
    assert found.explained
    assert found.nrmse_after < 1.15 * floor < found.nrmse_before
    d = found.as_dict()
    assert d["terms"][0]["expression"] == truth.expression and d["explained"] is True
    assert "discovered" in d["message"] and truth.expression in d["message"]


@pytest.mark.parametrize("truth", [DAMPING, STIFFNESS], ids=["damping_law", "stiffness_along_slider"])
def test_discovers_a_term_outside_the_catalog(truth: Term) -> None:
    hidden = [terms_effect([truth]).activate(c0=truth.coefficient)]
    meas, _ = synthesize(hidden, EXC, seed=11)
    found = discover(meas)
    _check_found(found, truth, _noise_floor(hidden, 11))
    assert found.replays <= 30
    (tried,) = found.candidates  # the first row tried was the right one and left only noise
    assert tried["accepted"] and tried["improvement_percent"] > 50.0


def test_discovers_two_terms_in_turn() -> None:
    """Two rows lack a term: the strongest is accepted first, the second on top of it, then the noise floor."""
    hidden = [terms_effect([DAMPING, STIFFNESS]).activate(c0=DAMPING.coefficient, c1=STIFFNESS.coefficient)]
    meas, _ = synthesize(hidden, EXC, seed=7)
    found = discover(meas)
    assert [(t.row, t.variables) for t in found.terms] == [(x.row, x.variables) for x in (DAMPING, STIFFNESS)]
    for t, x in zip(found.terms, (DAMPING, STIFFNESS), strict=True):
        assert t.coefficient == pytest.approx(x.coefficient, rel=0.25)
    assert found.explained and found.nrmse_after < 1.15 * _noise_floor(hidden, 7)
    assert [c["accepted"] for c in found.candidates] == [True, True]


def test_refuses_a_record_too_short() -> None:
    meas, _ = synthesize([], Excitation(duration=1.0), seed=1)
    with pytest.raises(FieldError) as err:
        discover(meas)
    assert err.value.field == "meas" and f"{meas.n} samples" in str(err.value) and "at least 210" in str(err.value)


def test_discovers_a_slider_law_on_a_force_driven_record() -> None:
    """The slider row is a candidate when f_s drives it: a quadratic drag on the slider."""
    truth = Term("p_s", "abs(dp_s)*dp_s", -20.0)
    meas, _ = synthesize([terms_effect([truth]).activate(c0=-20.0)], EXC, seed=2, slider_mode="force")
    found = discover(meas)
    (term,) = found.terms
    assert (term.row, term.variables) == ("p_s", ("dp_s",))
    assert term.coefficient == pytest.approx(-20.0, rel=0.25)
    assert found.nrmse_after < 0.05 * found.nrmse_before
    # Not asserted: `explained`. Diagnose's noise rule calls even the nominal model on a clean force-driven
    # record unexplained on p_s (NRMSE 0.0002: an encoder without noise has no noise floor to compare with).


def _refusal(found, channel: str, hz: float) -> None:
    assert found.terms == () and not found.explained
    assert found.unexplained["channel"] == channel
    assert found.unexplained["frequency_hz"] == pytest.approx(hz, abs=0.3)
    assert found.nrmse_after == found.nrmse_before
    assert "no term proposed" in found.message and channel in found.message
    assert f"{found.unexplained['frequency_hz']:.2f} Hz" in found.message
    assert found.model.effect("discovered") is None


def test_refuses_a_resonance_the_model_lacks() -> None:
    meas, _ = synthesize([], EXC, seed=12, extra_modes=[ExtraMode(channel="p_mz", frequency_hz=4.3, gain=2e-3)])
    _refusal(discover(meas), "p_mz", 4.3)


def test_refuses_an_external_periodic_disturbance() -> None:
    meas, _ = synthesize([DISTURBANCE.activate(a=5.0)], EXC, seed=13)
    _refusal(discover(meas), "p_mz", 3.7)


def test_proposes_nothing_on_a_record_the_model_explains() -> None:
    meas, _ = synthesize([], EXC, seed=14)
    found = discover(meas)
    assert found.terms == () and found.explained and found.unexplained is None
    assert found.nrmse_after == found.nrmse_before and "no term proposed" in found.message


def test_residual_force_is_the_hidden_force() -> None:
    """Physics check of step 1: on a noise-free record, R on the hidden term's row is c * expr (the others ~0)."""
    c = -1500.0
    hidden = terms_effect([STIFFNESS]).activate(c0=c)
    meas, _ = synthesize([hidden], Excitation(duration=6.0), seed=15, noise=Noise(relative_std=0.0, quantise=False))
    base = LabModel.for_measurement(meas)
    rep = Replayer(meas).run(base)
    R, signals = residual_forces(meas, base, rep.outputs, DiscoverSettings())
    inner = slice(50, meas.n - 50)
    truth = c * signals["p_s"][inner] * signals["p_mz"][inner]
    err = R[inner, 0] - truth
    assert np.std(err) < 0.02 * np.std(truth)  # 0.4 % measured
    for i in (1, 2, 3, 4):  # the other rows carry no hidden force: small against the p_mz one (<= 0.06 % measured)
        assert np.std(R[inner, i]) < 0.005 * np.std(truth)


def test_library_columns_are_their_expressions() -> None:
    """Each column equals its expression evaluated through the generated effect (the code the model runs)."""
    rng = np.random.default_rng(4)
    n = 8
    signals = {name: rng.normal(size=n) for name in (*ROWS, *("d" + r for r in ROWS), "tau_p1", "tau_p2", "f_s")}
    names, cols = library(signals, "force")
    assert len(names) == len(set(names)) == cols.shape[1]
    assert {"p_s*p_mz", "dp_s", "abs(dtheta_p1)*dtheta_p1", "sin(theta_p1)", "dp_mz**3", "tau_p1*p_s"} <= set(names)
    effect = terms_effect([Term("p_mz", e, 1.0) for e in names])
    for k in range(n):
        x = np.empty(12)
        x[0::2] = [signals[r][k] for r in ROWS]
        x[1::2] = [signals["d" + r][k] for r in ROWS]
        u = np.array([signals["tau_p1"][k], signals["tau_p2"][k], signals["f_s"][k]])
        values = {f"c{i}": 0.0 for i in range(len(names))}
        for i in range(len(names)):
            values[f"c{i}"] = 1.0
            assert -effect(0.0, x, u, values)[0] == pytest.approx(cols[k, i], rel=1e-12, abs=1e-12), names[i]
            values[f"c{i}"] = 0.0
    assert "f_s" not in library(signals, "kinematic")[0]


def test_prune_drops_constant_and_collinear_columns() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=500), rng.normal(size=500)
    cols = np.column_stack([a, np.ones(500), b, 2 * a - b + 1e-4 * rng.normal(size=500), a * b, 3 * a + 0.5])
    assert list(prune(cols, slice(0, 400))) == [0, 2, 4]


def test_forward_select_recovers_sparse_law_and_stops_on_noise() -> None:
    rng = np.random.default_rng(6)
    X = rng.normal(size=(2000, 40))
    y = 3.0 * X[:, 7] - 0.5 * X[:, 21] + 2.0 + 0.1 * rng.normal(size=2000)
    sel = forward_select(X, y, slice(0, 1400), slice(1400, 2000), max_terms=4)
    assert sorted(sel.columns) == [7, 21]
    coef = dict(zip(sel.columns, sel.coefficients, strict=True))
    assert coef[7] == pytest.approx(3.0, rel=0.02) and coef[21] == pytest.approx(-0.5, rel=0.05)
    assert sel.holdout_gain > 0.99
    noise = forward_select(X, rng.normal(size=2000), slice(0, 1400), slice(1400, 2000))
    assert noise.columns == () and noise.holdout_gain == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"savgol_window": 20}, "savgol_window"),
        ({"savgol_window": 3}, "savgol_window"),
        ({"savgol_degree": 9}, "savgol_degree"),
        ({"max_terms_per_row": 0}, "max_terms_per_row"),
        ({"min_force_gain": 1.5}, "min_force_gain"),
        ({"max_candidates": 99}, "max_candidates"),
        ({"max_nfev": True}, "max_nfev"),
        ({"savgol_window": 21.0}, "savgol_window"),
        ({"judge": 0.3}, "judge"),
    ],
)
def test_settings_refuse_out_of_bounds(kwargs: dict, field: str) -> None:
    with pytest.raises(FieldError) as err:
        DiscoverSettings(**kwargs)
    assert err.value.field == field and repr(next(iter(kwargs.values()))) in str(err.value)


@pytest.mark.skipif(not (SHARED / "rig-sample-c.csv").exists(), reason="shared data not present")
def test_rig_sample_c_drag_of_the_cable_carrier() -> None:
    """The independent implementation's hidden term: -4.0 * dp_s on p_mz; the error then at the noise floor."""
    meas = load_measurement(SHARED / "rig-sample-c.csv")
    nominal = load_measurement(SHARED / "rig-sample-nominal.csv")
    floor = Replayer(nominal).run(LabModel.for_measurement(nominal)).nrmse(nominal)  # explained to within noise
    found = discover(meas)
    _check_found(found, Term("p_mz", "dp_s", -4.0), floor)
    assert found.replays <= 30
    # the term in the model: nothing left to discover
    again = discover(meas, base=found.model)
    assert again.terms == () and again.explained and again.nrmse_after < 1.15 * floor


@pytest.mark.parametrize(
    "case, channel",
    [("damping_law", "theta_p1"), ("stiffness_along_slider", "p_mz"), ("resonance", "p_mz"), ("shaker", "p_mz")],
)
def test_diagnose_names_no_catalog_effect_on_these_records(case: str, channel: str) -> None:
    """The other half of each case above: diagnose must not call a catalog effect the missing one when the truth is
    outside the catalog; it says where the error remains (and what its best candidate explains, if anything)."""
    from umm_engine.lab.diagnose import diagnose

    if case == "resonance":
        meas, _ = synthesize([], EXC, seed=12, extra_modes=[ExtraMode(channel="p_mz", frequency_hz=4.3, gain=2e-3)])
    elif case == "shaker":
        meas, _ = synthesize([DISTURBANCE.activate(a=5.0)], EXC, seed=13)
    else:
        truth = DAMPING if case == "damping_law" else STIFFNESS
        meas, _ = synthesize([terms_effect([truth]).activate(c0=truth.coefficient)], EXC, seed=11)
    result = diagnose(meas)
    assert result.missing_effect is None, result.message
    assert result.unexplained is not None and result.unexplained["channel"] == channel, result.message
    if result.partial is not None:
        assert 0.0 < result.partial["explained_percent"] < 100.0, result.partial
        assert result.partial["effect"] in result.message
