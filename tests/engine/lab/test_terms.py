"""Readable terms outside the catalog: parsing and its refusals, the generated effect's force against the
expression evaluated by hand, and a record made with a term effect against one made with a hand-written effect."""

from __future__ import annotations

import numpy as np
import pytest

from umm_engine.errors import FieldError
from umm_engine.lab.catalog import CustomEffect, LabModel, ParamSpec
from umm_engine.lab.excitation import Excitation
from umm_engine.lab.replay import Replayer
from umm_engine.lab.synth import synthesize
from umm_engine.lab.terms import ROWS, Term, effect_terms, parse_term, terms_effect

CANONICAL = [
    "p_mz: p_s*p_mz",
    "theta_p1: abs(dtheta_p1)*dtheta_p1",
    "alpha_m: sin(theta_p1)",
    "beta_m: cos(theta_p2)*tau_p2",
    "p_mz: dp_mz**3",
    "p_s: sign(dp_s)",
    "theta_p2: sign(dtheta_p2)*p_s**2",
    "p_mz: (sin(theta_p1)*cos(theta_p2))**2",
    "p_mz: (p_mz**2)**2*dp_mz",
]


@pytest.mark.parametrize("text", CANONICAL)
def test_parse_format_round_trip(text: str) -> None:
    term = parse_term(text)
    row, _, expression = text.partition(": ")
    assert (term.row, term.expression, term.coefficient) == (row, expression, 0.0)
    again = parse_term(str(term))
    assert again == term
    spaced = expression.replace("**", " ^ ").replace("*", " * ").replace(" ^ ", " ** ")
    assert parse_term(f"{row}:   {spaced}  ") == term  # spacing is not meaning


def test_coefficient_leads_the_term() -> None:
    assert parse_term("p_mz: -4.0*dp_s") == Term("p_mz", "dp_s", -4.0)
    assert parse_term("p_mz: 2*p_s*3*p_mz") == Term("p_mz", "p_s*p_mz", 6.0)
    assert parse_term("p_mz: -dp_s") == Term("p_mz", "dp_s", -1.0)
    t = Term("p_mz", "dp_s", -4.0)
    assert parse_term(str(t)) == t


def test_variables_and_units() -> None:
    assert Term("p_mz", "p_s*p_mz").variables == ("p_mz", "p_s")
    assert Term("p_mz", "p_s*p_mz").units == "N/m^2"
    assert Term("p_mz", "dp_s").units == "N s/m"
    assert Term("theta_p1", "abs(dtheta_p1)*dtheta_p1").units == "N m s^2/rad^2"
    assert Term("alpha_m", "sin(theta_p1)").units == "N m"
    assert Term("theta_p1", "tau_p1").units == "1"
    d = Term("p_mz", "dp_s", -4.0).as_dict()
    assert d == {"row": "p_mz", "expression": "dp_s", "variables": ["dp_s"], "coefficient": -4.0, "units": "N s/m"}


@pytest.mark.parametrize(
    ("text", "field", "says"),
    [
        ("p_mz: foo*dp_s", "term", "unknown name 'foo'"),
        ("z: dp_s", "term", "row 'z' unknown"),
        ("p_mz dp_s", "term", "ROW: EXPRESSION"),
        ("p_mz: exp(dp_s)", "term", "unknown function 'exp'"),
        ("p_mz: dp_s**100", "term", "not an integer in 1..5"),
        ("p_mz: dp_s**-1", "term", "not an integer"),
        ("p_mz: dp_s**2.5", "term", "not an integer"),
        ("p_mz: dp_s + p_s", "term", "not allowed"),
        ("p_mz: dp_s/p_s", "term", "not allowed"),
        ("p_mz: __import__('os')", "term", "unknown function '__import__'"),
        ("p_mz: np.sin(theta_p1)", "term", "unknown function"),
        ("p_mz: sin(2*theta_p1)", "term", "may only lead the term"),
        ("p_mz: sin(p_s)", "term", "must be an angle"),
        ("p_mz: x[0]", "term", "not allowed"),
        ("p_mz: 3", "term", "no expression"),
        ("p_mz: ", "term", "no expression"),
        ("p_mz: dp_s(", "term", "not an expression"),
    ],
)
def test_refusals_name_field_value_and_allowed(text: str, field: str, says: str) -> None:
    with pytest.raises(FieldError) as err:
        parse_term(text)
    assert err.value.field == field
    assert says in str(err.value)
    assert repr(text) in str(err.value) or text.strip() in str(err.value)


def test_term_refusals() -> None:
    with pytest.raises(FieldError, match="row = 'q'"):
        Term("q", "dp_s")
    with pytest.raises(FieldError, match="coefficient = nan"):
        Term("p_mz", "dp_s", float("nan"))
    with pytest.raises(FieldError) as err:
        Term("p_mz", "open('x')")
    assert err.value.field == "expression"
    with pytest.raises(FieldError, match="at least one"):
        terms_effect([])
    with pytest.raises(FieldError, match="must be a Term"):
        terms_effect(["p_mz: dp_s"])
    with pytest.raises(FieldError, match="not made by terms_effect"):
        effect_terms(CustomEffect("plain", lambda t, x, u, p: np.zeros(6), ()))


def _by_hand(name: str, x: np.ndarray, u: np.ndarray) -> float:
    """A signal's value at (x, u), independently of the module's tables."""
    rates = {"d" + r: x[2 * i + 1] for i, r in enumerate(ROWS)}
    coords = {r: x[2 * i] for i, r in enumerate(ROWS)}
    return {**coords, **rates, "tau_p1": u[0], "tau_p2": u[1], "f_s": u[2]}[name]


HAND = {  # expression -> its value computed by hand from the signals
    "p_s*p_mz": lambda s: s("p_s") * s("p_mz"),
    "abs(dtheta_p1)*dtheta_p1": lambda s: abs(s("dtheta_p1")) * s("dtheta_p1"),
    "sin(theta_p1)": lambda s: np.sin(s("theta_p1")),
    "cos(theta_p2)*tau_p2": lambda s: np.cos(s("theta_p2")) * s("tau_p2"),
    "dp_mz**3": lambda s: s("dp_mz") ** 3,
    "sign(dp_s)*f_s": lambda s: np.sign(s("dp_s")) * s("f_s"),
    "(sin(theta_p1)*cos(theta_p2))**2": lambda s: (np.sin(s("theta_p1")) * np.cos(s("theta_p2"))) ** 2,
}
ROWS_OF = ["p_mz", "theta_p1", "alpha_m", "beta_m", "p_mz", "p_s", "theta_p2"]


def test_effect_force_is_minus_coefficient_times_expression() -> None:
    """The effect is on the left of eq 10: it returns -c * expr on the term's row (two terms may share a row)."""
    terms = [Term(row, expr) for row, expr in zip(ROWS_OF, HAND, strict=True)]
    effect = terms_effect(terms, "several")
    assert effect.spec.param_names == tuple(f"c{i}" for i in range(len(terms)))
    assert effect.visible_in == ("force",)  # f_s and the p_s row act only with the slider force-driven
    rng = np.random.default_rng(3)
    for _ in range(50):
        x, u = rng.normal(size=12), rng.normal(size=3)
        c = rng.normal(size=len(terms)) * 5
        values = {f"c{i}": float(v) for i, v in enumerate(c)}
        expected = np.zeros(6)
        for ci, (row, fn) in zip(c, zip(ROWS_OF, HAND.values(), strict=True), strict=True):
            expected[ROWS.index(row)] -= ci * fn(lambda n, x=x, u=u: _by_hand(n, x, u))
        np.testing.assert_allclose(effect(0.0, x, u, values), expected, rtol=1e-13, atol=1e-13)


def test_effect_terms_round_trip() -> None:
    terms = (Term("p_mz", "dp_s", -4.0), Term("theta_p1", "abs(dtheta_p1)*dtheta_p1", 0.02))
    effect = terms_effect(terms)
    assert effect_terms(effect) == terms
    assert effect_terms(effect.activate(c0=-3.5, c1=0.01)) == (
        Term("p_mz", "dp_s", -3.5),
        Term("theta_p1", "abs(dtheta_p1)*dtheta_p1", 0.01),
    )
    spec = effect.spec
    assert spec.param("c0").unit == "N s/m"
    assert spec.param("c0").lower <= -40.0 and spec.param("c0").upper >= 40.0
    assert spec.param("c1").typical == 0.02 and spec.param("c1").off == 0.0
    assert "abs(dtheta_p1)*dtheta_p1" in spec.meaning and effect.visible_in == ("kinematic", "force")
    fresh = terms_effect([Term("p_mz", "p_s*p_mz")]).spec.param("c0")
    assert fresh.typical != 0.0 and fresh.lower < 0.0 < fresh.upper  # a coefficient still to be fitted


def test_record_with_term_effect_replays_like_hand_written_effect() -> None:
    """rig-sample-c's hidden drag as a term and as a hand-written user effect: the same record, the same replay."""
    term = terms_effect([Term("p_mz", "dp_s", -4.0)])

    def drag(t, x, u, p):
        F = np.zeros(6)
        F[0] = p["c"] * x[11]  # left of eq 10: +4 dp_s there is -4 dp_s on the right
        return F

    hand = CustomEffect("drag", drag, (ParamSpec("c", "N s/m", 0.0, 10.0, off=0.0, typical=4.0),))
    exc = Excitation(duration=4.0)
    a, _ = synthesize([term.activate(c0=-4.0)], exc, seed=5)
    b, _ = synthesize([hand.activate(c=4.0)], exc, seed=5)
    plain, _ = synthesize([], exc, seed=5)
    for c in a.output_channels:
        np.testing.assert_array_equal(a.columns[c], b.columns[c])
    assert np.max(np.abs(a.columns["p_mz"] - plain.columns["p_mz"])) > 1e-5  # the term does act
    x0 = Replayer(a).initial_state(LabModel.for_measurement(a), method="poly")
    ra = Replayer(a).run(LabModel.for_measurement(a, effects=(term.activate(c0=-4.0),)), x0=x0)
    rb = Replayer(a).run(LabModel.for_measurement(a, effects=(hand.activate(c=4.0),)), x0=x0)
    for c in a.output_channels:
        np.testing.assert_array_equal(ra.outputs[c], rb.outputs[c])
