"""A ledger version's effects as a model, and a fitted model's effects as ledger records.

The ledger (`umm_engine.lab.ledger`) stores names and values only; catalog effects are rebuilt by name, user
effects from the `CustomEffect`s the caller passes (their code lives in the user's file), and discovered effects
(`umm_engine.lab.terms.terms_effect`) from the terms the record keeps, so a model with discovered terms travels
through the ledger, the CLI and the service with nothing else to carry.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

from umm_engine.errors import FieldError
from umm_engine.lab.catalog import CATALOG, ActiveEffect, CustomEffect, EffectError, EffectSet
from umm_engine.lab.ledger_records import EffectRecord
from umm_engine.lab.terms import Term, effect_terms, parse_term, terms_effect

#: Name of the effect `umm fit --term/--discovered` adds (then discovered2, discovered3, ... if taken).
DISCOVERED = "discovered"


def record_effect(record: EffectRecord | Mapping[str, object], customs: Iterable[CustomEffect] = ()) -> ActiveEffect:
    """One stored effect switched on: catalog by name, discovered from its terms, user effect from `customs`.

    record: an `EffectRecord` or its `as_dict()` (the service passes those to its workers). EffectError naming
    the effect when a user effect's code is not among `customs`.
    """
    if isinstance(record, EffectRecord):
        name, params, terms = record.name, dict(record.params), record.terms
    else:
        name, params, terms = str(record["name"]), dict(record.get("params", {})), tuple(record.get("terms", ()))
    if terms:
        effect = terms_effect([Term(t["row"], t["expression"]) for t in terms], name=name)
        return effect.activate(**params)
    if name in CATALOG:
        return ActiveEffect(name, params)
    users = EffectSet.of(customs)
    if name not in users:
        raise EffectError(
            f"effect {name!r} is a user effect: give the file defining it with --effects-module FILE.py"
            + (f" (loaded: {sorted(users.names)})" if len(users) else "")
        )
    return users.activate(name, params)


def record_dict(effect: ActiveEffect, uncertainty: Mapping[str, float] | None = None) -> dict[str, object]:
    """A model's effect as the ledger stores it ({"name", "params", "uncertainty"} and, discovered, "terms")."""
    doc: dict[str, object] = {
        "name": effect.name,
        "params": dict(effect.values),
        "uncertainty": dict(uncertainty or {}),
    }
    if is_discovered(effect):
        doc["terms"] = [{"row": t.row, "expression": t.expression} for t in effect_terms(effect)]
    return doc


def is_discovered(effect: ActiveEffect) -> bool:
    """Whether the effect was made from terms (`terms_effect`)."""
    try:
        effect_terms(effect)
    except (ValueError, KeyError):
        return False
    return True


def parse_terms(texts: Sequence[str], field: str = "term") -> list[Term]:
    """'ROW: EXPRESSION' texts (`umm fit --term`, the REST fit's `terms`) as Terms; FieldError naming the bad one."""
    return [parse_term(text, f"{field}[{i}]" if len(texts) > 1 else field) for i, text in enumerate(texts)]


def check_visible(terms: Sequence[Term], slider_mode: str, field: str = "term") -> None:
    """FieldError naming the first term that cannot act in a record of `slider_mode` (`Term.visible_in`)."""
    for i, t in enumerate(terms):
        if slider_mode not in t.visible_in:
            where = f"{field}[{i}]" if len(terms) > 1 else field
            raise FieldError(
                where,
                f"{where} = '{t.row}: {t.expression}': a term on the p_s row or in f_s cannot show in a "
                f"{slider_mode} record (the slider's motion is imposed); allowed there: rows "
                "p_mz, alpha_m, beta_m, theta_p1, theta_p2 without f_s",
            )


def discovered_name(taken: Iterable[str]) -> str:
    """`DISCOVERED`, or the first of discovered2, discovered3, ... that no effect of the model is called."""
    taken = set(taken)
    if DISCOVERED not in taken:
        return DISCOVERED
    n = 2
    while f"{DISCOVERED}{n}" in taken:
        n += 1
    return f"{DISCOVERED}{n}"


def term_effect_for(terms: Sequence[Term], taken: Iterable[str]) -> ActiveEffect:
    """The terms as one new effect (named by `discovered_name`), started at their coefficients (or typical)."""
    custom = terms_effect(terms, name=discovered_name(taken))
    return custom.activate(**{p.name: (t.coefficient or p.typical) for p, t in zip(custom.params, terms, strict=True)})
