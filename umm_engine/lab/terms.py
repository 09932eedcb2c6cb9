"""Readable model terms outside the catalog: ``Term(row, expression, coefficient)`` and the user effect of a set.

A term is a generalised force ``coefficient * expression`` ADDED to the right-hand side of the equation of
motion of `row` (eq 10, rows in the state order of eq 12: ``x[2i]`` = q_i, ``x[2i + 1]`` = dq_i), so a
measured extra force reads with its physical sign (rig-sample-c's hidden drag is ``Term("p_mz", "dp_s",
-4.0)``). Expressions use the state's signal names, ``abs sign sin cos``, ``*``, ``**`` (small integer
powers) and unary ``-``; they are parsed with `ast` against a whitelist, never evaluated. `terms_effect`
turns terms into ONE user effect (left-hand-side convention of umm_engine.model.effects: it returns
``-coefficient * expression``), generated as plain scalar code in the documented user-effect style;
`effect_terms` reads the terms (with fitted values) back from such an effect.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.errors import FieldError
from umm_engine.lab.catalog import ActiveEffect, CustomEffect, ParamSpec

ROWS = ("p_mz", "alpha_m", "beta_m", "theta_p1", "theta_p2", "p_s")
RATES = tuple("d" + r for r in ROWS)
INPUTS = ("tau_p1", "tau_p2", "f_s")
#: signal name -> (code in the user-effect function, unit as {base unit: exponent})
SIGNALS: dict[str, tuple[str, dict[str, int]]] = {
    **{r: (f"x[{2 * i}]", {"m" if r in ("p_mz", "p_s") else "rad": 1}) for i, r in enumerate(ROWS)},
    **{d: (f"x[{2 * i + 1}]", {"m" if d in ("dp_mz", "dp_s") else "rad": 1, "s": -1}) for i, d in enumerate(RATES)},
    "tau_p1": ("u[0]", {"N": 1, "m": 1}),
    "tau_p2": ("u[1]", {"N": 1, "m": 1}),
    "f_s": ("u[2]", {"N": 1}),
}
FUNCTIONS = {"abs": "abs", "sign": "np.sign", "sin": "np.sin", "cos": "np.cos"}
MAX_POWER = 5  #: largest integer power allowed in an expression
MAX_LENGTH = 200  #: characters of an expression
#: what an expression may contain, for the refusals
ALLOWED = (
    f"signals {list(SIGNALS)}, functions {list(FUNCTIONS)}, '*', '**' with an integer power 1..{MAX_POWER}, unary '-'"
)


def _unit_text(unit: Mapping[str, int]) -> str:
    """{'N': 1, 's': 1, 'm': -1} -> 'N s/m' (SI, exponents as ^k)."""

    def part(items: list[tuple[str, int]]) -> str:
        return " ".join(b if e == 1 else f"{b}^{e}" for b, e in items)

    order = ("N", "m", "rad", "s")
    num = [(b, e) for b in order if (e := unit.get(b, 0)) > 0]
    den = [(b, -e) for b in order if (e := unit.get(b, 0)) < 0]
    top = part(num) or "1"
    if not den:
        return top
    bottom = part(den)
    return f"{top}/{bottom}" if len(den) == 1 else f"{top}/({bottom})"


class _Expr:
    """A validated expression: canonical text, code, unit, variables (built by `_build` from the ast)."""

    def __init__(self, text: str, code: str, unit: dict[str, int], variables: frozenset[str], neg: bool = False):
        self.text, self.code, self.unit, self.variables, self.neg = text, code, unit, variables, neg


def _refuse(field: str, text: str, why: str) -> FieldError:
    return FieldError(field, f"{field} = {text!r}: {why}; allowed {ALLOWED}")


def _build(node: ast.AST, field: str, text: str) -> _Expr:
    """The expression of a validated ast node (FieldError naming `field` on anything outside the whitelist)."""
    if isinstance(node, ast.Name):
        if node.id not in SIGNALS:
            raise _refuse(field, text, f"unknown name {node.id!r}")
        code, unit = SIGNALS[node.id]
        return _Expr(node.id, code, dict(unit), frozenset({node.id}))
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise _refuse(field, text, f"unknown function {name!r}")
        if len(node.args) != 1 or node.keywords:
            raise _refuse(field, text, f"{node.func.id}() takes exactly one argument")
        arg = _build(node.args[0], field, text)
        fn = node.func.id
        if fn in ("sin", "cos") and any(arg.unit.get(b, 0) for b in ("N", "m", "s")):
            raise _refuse(field, text, f"{fn}() of {arg.text!r}: the argument must be an angle (rad)")
        unit = arg.unit if fn == "abs" else {}
        return _Expr(f"{fn}({arg.text})", f"{FUNCTIONS[fn]}({arg.code})", dict(unit), arg.variables)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
        power = node.right
        if not (isinstance(power, ast.Constant) and type(power.value) is int and 1 <= power.value <= MAX_POWER):
            raise _refuse(field, text, f"power {ast.unparse(power)!r} is not an integer in 1..{MAX_POWER}")
        base = _build(node.left, field, text)
        k = power.value
        atom = isinstance(node.left, (ast.Name, ast.Call))  # a name or a call needs no parentheses
        b_text = base.text if atom else f"({base.text})"
        return _Expr(f"{b_text}**{k}", f"({base.code})**{k}", {u: e * k for u, e in base.unit.items()}, base.variables)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mult):
        a, b = _build(node.left, field, text), _build(node.right, field, text)
        unit = dict(a.unit)
        for u, e in b.unit.items():
            unit[u] = unit.get(u, 0) + e
        a_t = f"({a.text})" if a.neg else a.text
        b_t = f"({b.text})" if b.neg else b.text
        return _Expr(f"{a_t}*{b_t}", f"{a.code}*{b.code}", unit, a.variables | b.variables)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        inner = _build(node.operand, field, text)
        return _Expr(f"-{inner.text}", f"(-{inner.code})", inner.unit, inner.variables, neg=True)
    if isinstance(node, ast.Constant):
        raise _refuse(field, text, f"a number ({node.value!r}) may only lead the term as its coefficient")
    raise _refuse(field, text, f"{type(node).__name__} is not allowed")


def _parse_expression(text: object, field: str = "expression", shown: str | None = None) -> _Expr:
    if not isinstance(text, str) or not text.strip():
        raise FieldError(field, f"{field} = {text!r}: must be a non-empty text; allowed {ALLOWED}")
    if len(text) > MAX_LENGTH:
        raise FieldError(field, f"{field} = {text[:40]!r}...: {len(text)} characters, at most {MAX_LENGTH} allowed")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise _refuse(field, shown or text, f"not an expression ({exc.msg})") from None
    expr = _build(tree.body, field, shown or text)
    if expr.neg:
        raise _refuse(field, text, "a sign belongs to the coefficient, not the expression")
    return expr


def _unit_of(row: str, expr: _Expr) -> str:
    unit = {"N": 1} if row in ("p_mz", "p_s") else {"N": 1, "m": 1}
    for u, e in expr.unit.items():
        unit[u] = unit.get(u, 0) - e
    return _unit_text({u: e for u, e in unit.items() if e})


@dataclass(frozen=True)
class Term:
    """A generalised force ``coefficient * expression`` added to the right-hand side of the `row` equation (eq 10)."""

    row: str
    expression: str
    coefficient: float = 0.0

    def __post_init__(self) -> None:
        if self.row not in ROWS:
            raise FieldError("row", f"row = {self.row!r}: unknown; allowed {list(ROWS)}")
        c = self.coefficient
        if isinstance(c, bool) or not isinstance(c, (int, float, np.floating, np.integer)) or not math.isfinite(c):
            raise FieldError("coefficient", f"coefficient = {c!r}: must be a finite number")
        expr = _parse_expression(self.expression)
        object.__setattr__(self, "expression", expr.text)
        object.__setattr__(self, "coefficient", float(c))

    @property
    def _expr(self) -> _Expr:
        return _parse_expression(self.expression)

    @property
    def variables(self) -> tuple[str, ...]:
        """The signal names the expression uses, sorted."""
        return tuple(sorted(self._expr.variables))

    @property
    def units(self) -> str:
        """SI unit of the coefficient: the row's force (N, or N m for angles) over the expression's unit."""
        return _unit_of(self.row, self._expr)

    @property
    def visible_in(self) -> tuple[str, ...]:
        """Slider modes in which the term can act: a force on the p_s row or one in f_s only where f_s drives the
        slider (with the slider kinematic its motion is imposed and f_s is not an input)."""
        return ("force",) if self.row == "p_s" or "f_s" in self._expr.variables else ("kinematic", "force")

    @property
    def code(self) -> str:
        """The expression as scalar code on x (state of eq 12) and u ([tau_p1, tau_p2, f_s])."""
        return self._expr.code

    def __str__(self) -> str:
        return f"{self.row}: {self.coefficient!r}*{self.expression}"

    def as_dict(self) -> dict[str, object]:
        return {
            "row": self.row,
            "expression": self.expression,
            "variables": list(self.variables),
            "coefficient": self.coefficient,
            "units": self.units,
        }


def _factors(node: ast.AST) -> list[ast.AST]:
    """The factors of a top-level product, left to right."""
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mult):
        return _factors(node.left) + _factors(node.right)
    return [node]


def parse_term(text: object, field: str = "term") -> Term:
    """'ROW: [NUMBER*]EXPRESSION' -> Term ('p_mz: p_s*p_mz', 'p_mz: -4.0*dp_s'); no number: coefficient 0 (to fit)."""
    if not isinstance(text, str):
        raise FieldError(field, f"{field} = {text!r}: must be text 'ROW: EXPRESSION', e.g. 'p_mz: p_s*p_mz'")
    row, colon, rest = text.partition(":")
    row = row.strip()
    if not colon:
        raise FieldError(field, f"{field} = {text!r}: must be 'ROW: EXPRESSION' with ROW one of {list(ROWS)}")
    if row not in ROWS:
        raise FieldError(field, f"{field} = {text!r}: row {row!r} unknown; allowed {list(ROWS)}")
    rest = rest.strip()
    try:
        tree = ast.parse(rest, mode="eval").body if rest else None
    except SyntaxError as exc:
        raise _refuse(field, text, f"not an expression ({exc.msg})") from None
    sign, numbers, factors = 1.0, [], []
    for node in _factors(tree) if tree is not None else []:
        while isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            sign, node = -sign, node.operand
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            numbers.append(float(node.value))
        else:
            factors.append(node)
    if not factors:
        raise FieldError(field, f"{field} = {text!r}: no expression after the row; allowed {ALLOWED}")
    expression = "*".join(ast.unparse(f) for f in factors)
    _parse_expression(expression, field, shown=text)  # refusals name the term's field and show its text
    coefficient = sign * math.prod(numbers) if numbers or sign < 0 else 0.0
    if not math.isfinite(coefficient):
        raise FieldError(field, f"{field} = {text!r}: coefficient {coefficient} is not a finite number")
    return Term(row, expression, coefficient)


def _bound(c: float) -> float:
    """Symmetric parameter bound: wide around a known coefficient, generous when it is still unknown."""
    return max(10.0 * abs(c), 1e-6) if c else DEFAULT_BOUND


DEFAULT_BOUND = 1.0e4  #: |coefficient| bound of a term whose coefficient is not known yet, SI
_MEANING_PREFIX = "terms added to the right-hand side of eq 10: "


def terms_effect(terms: Sequence[Term], name: str = "discovered") -> CustomEffect:
    """ONE user effect carrying `terms` (parameters c0, c1, ...; left-hand convention: returns -c_i * expr_i)."""
    terms = tuple(terms)
    if not terms:
        raise FieldError("terms", "terms: at least one Term is needed")
    for i, term in enumerate(terms):
        if not isinstance(term, Term):
            raise FieldError(f"terms[{i}]", f"terms[{i}] = {term!r}: must be a Term (parse_term('ROW: EXPR'))")
    lines = ["def f(t, x, u, p):", "    F = np.zeros(6)"]
    params = []
    for i, term in enumerate(terms):
        lines.append(f'    F[{ROWS.index(term.row)}] -= p["c{i}"] * ({term.code})')
        bound = _bound(term.coefficient)
        typical = term.coefficient if term.coefficient else 1e-4 * bound
        params.append(ParamSpec(f"c{i}", term.units, -bound, bound, off=0.0, typical=typical))
    lines.append("    return F")
    source = "\n".join(lines) + "\n"
    namespace: dict[str, object] = {"np": np}
    exec(compile(source, f"<terms_effect {name}>", "exec"), namespace)  # the code is built from the validated ast
    func = namespace["f"]
    func.__doc__ = source
    func.__name__ = name
    meaning = _MEANING_PREFIX + "; ".join(f"{t.row}: c{i}*{t.expression}" for i, t in enumerate(terms))
    force_only = any(t.visible_in == ("force",) for t in terms)
    return CustomEffect(
        name,
        func,
        tuple(params),
        meaning,
        "a generalised force that is a function of state and inputs",
        ("force",) if force_only else ("kinematic", "force"),
    )


def effect_terms(effect: CustomEffect | ActiveEffect) -> tuple[Term, ...]:
    """The terms of a `terms_effect` (an active one: with its values as coefficients, else its typical values)."""
    custom = effect.custom if isinstance(effect, ActiveEffect) else effect
    if not isinstance(custom, CustomEffect) or not custom.meaning.startswith(_MEANING_PREFIX):
        raise FieldError("effect", f"effect {getattr(effect, 'name', effect)!r}: not made by terms_effect")
    values = dict(effect.values) if isinstance(effect, ActiveEffect) else custom.spec.typical_values()
    out = []
    for part in custom.meaning[len(_MEANING_PREFIX) :].split("; "):
        row, _, rest = part.partition(": ")
        pname, _, expression = rest.partition("*")
        out.append(Term(row, expression, values[pname]))
    return tuple(out)


def term_forces(terms: Sequence[Term], signals: Mapping[str, np.ndarray]) -> np.ndarray:
    """The terms' generalised force (N, 6), right-hand side of eq 10, on sampled signals (name -> (N,) array)."""
    effect = terms_effect(terms, "forces")
    values = {f"c{i}": t.coefficient for i, t in enumerate(terms)}
    n = len(next(iter(signals.values())))
    X = np.column_stack([signals[n_] for pair in zip(ROWS, RATES, strict=True) for n_ in pair])
    zeros = np.zeros(n)
    U = np.column_stack([signals.get(k, zeros) for k in INPUTS])
    return -np.array([effect.func(0.0, X[j], U[j], values) for j in range(n)])
