"""Ledger versions as models: a discovered effect travels through the ledger by its terms alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from umm_engine.errors import FieldError
from umm_engine.lab.catalog import ActiveEffect, EffectError, ParamSpec, custom_effect
from umm_engine.lab.ledger import Ledger
from umm_engine.lab.ledger_records import LedgerError
from umm_engine.lab.terms import Term
from umm_engine.lab.versions import (
    check_visible,
    discovered_name,
    parse_terms,
    record_dict,
    record_effect,
    term_effect_for,
)


def _force(effect: ActiveEffect, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return effect.custom(0.0, x, u, effect.values)


def test_a_discovered_effect_is_rebuilt_from_the_ledger_with_the_same_force(tmp_path: Path) -> None:
    terms = parse_terms(["p_mz: -4.0*dp_s", "theta_p1: abs(dtheta_p1)*dtheta_p1"])
    effect = term_effect_for(terms, taken=["pendulum_coulomb_friction"])
    assert effect.name == "discovered"
    ledger = Ledger(tmp_path / "l.sqlite")
    friction = ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})
    v = ledger.add_version(None, [record_dict(friction), record_dict(effect, {"c0": 0.1, "c1": float("nan")})])
    stored = Ledger(tmp_path / "l.sqlite").get(v.id)
    assert stored.effects[1].terms == (
        {"row": "p_mz", "expression": "dp_s"},
        {"row": "theta_p1", "expression": "abs(dtheta_p1)*dtheta_p1"},
    )
    assert stored.effects[0].terms == () and "terms" not in stored.effects[0].as_dict()
    assert stored.effects[1].uncertainty == {"c0": 0.1, "c1": None}
    rebuilt = [record_effect(e) for e in stored.effects]
    assert rebuilt[0] == friction
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, u = rng.normal(size=12), rng.normal(size=3)
        f = _force(rebuilt[1], x, u)
        # Independently: the applied forces -4 dp_s (x[11]) and 1 |dtheta_p1| dtheta_p1 (x[7]), LHS convention.
        expect = np.zeros(6)
        expect[0] = 4.0 * x[11]
        expect[3] = -abs(x[7]) * x[7]
        assert np.allclose(f, expect, rtol=1e-12, atol=0.0)
        assert np.array_equal(f, _force(effect, x, u))


def test_a_user_effect_needs_its_code_and_terms_must_match_the_parameters(tmp_path: Path) -> None:
    @custom_effect(params=[ParamSpec("k", "N m s^3/rad^3", 0.0, 10.0, 0.0, 0.1)])
    def joint_cubic(t, x, u, p):
        f = np.zeros(6)
        f[3] = p["k"] * x[7] ** 3
        return f

    ledger = Ledger(tmp_path / "l.sqlite")
    v = ledger.add_version(None, [record_dict(joint_cubic.activate(k=0.3))])
    with pytest.raises(EffectError, match="'joint_cubic' is a user effect"):
        record_effect(ledger.get(v.id).effects[0])
    assert record_effect(ledger.get(v.id).effects[0], [joint_cubic]).values == {"k": 0.3}
    with pytest.raises(LedgerError, match="2 terms for 1 parameters"):
        ledger.add_version(
            None,
            [{"name": "discovered", "params": {"c0": 1.0}, "terms": [{"row": "p_mz", "expression": "dp_s"}] * 2}],
        )
    with pytest.raises(LedgerError, match="not a"):
        ledger.add_version(None, [{"name": "discovered", "params": {"c0": 1.0}, "terms": [{"row": "p_mz"}]}])


def test_names_and_refusals() -> None:
    assert discovered_name([]) == "discovered"
    assert discovered_name(["discovered", "discovered2"]) == "discovered3"
    with pytest.raises(ValueError, match=r"term\[1\]"):
        parse_terms(["p_mz: dp_s", "p_mz: __import__('os')"])
    effect = term_effect_for([Term("p_mz", "p_s*p_mz")], taken=["discovered"])
    assert effect.name == "discovered2" and effect.values["c0"] != 0.0  # an unknown coefficient starts off zero


def test_a_slider_term_is_refused_where_the_slider_is_imposed() -> None:
    slider = parse_terms(["p_mz: dp_s", "p_s: abs(dp_s)*dp_s"])
    check_visible(slider, "force")
    with pytest.raises(FieldError, match=r"term\[1\] = 'p_s: abs\(dp_s\)\*dp_s'.*kinematic") as err:
        check_visible(slider, "kinematic")
    assert err.value.field == "term[1]"
    with pytest.raises(FieldError, match="f_s"):
        check_visible(parse_terms(["p_mz: f_s"]), "kinematic", "terms")


def test_a_coefficient_that_is_not_finite_names_the_term() -> None:
    with pytest.raises(FieldError, match=r"term = 'p_mz: 1e400\*dp_s': coefficient inf") as err:
        parse_terms(["p_mz: 1e400*dp_s"])
    assert err.value.field == "term"
