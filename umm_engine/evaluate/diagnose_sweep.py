"""A sweep of the model lab's `diagnose` over many datasets: one row per dataset (its verdict, best effect, NRMSE).

The spec is `[diagnose] datasets = ["runs/*.csv", ...]` (file patterns; the caller resolves them) and optionally
`candidates = [catalog effect names]`. `diagnose_row` loads one recorded measurement and diagnoses it against
the base model exactly as `umm diagnose FILE` does; a dataset that cannot be read or diagnosed is a row with
status "failed" and the reason, never an exception. Pure computation apart from reading the dataset.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from umm_engine.errors import FieldError
from umm_engine.jsonable import jsonable
from umm_engine.model.effects.builtin import CATALOG

MAX_DATASETS = 10_000
KEYS = ("datasets", "candidates")
#: Columns of a diagnose sweep's table as (name, type).
COLUMNS: tuple[tuple[str, str], ...] = (
    ("dataset", "str"),
    ("status", "str"),
    ("message", "str"),
    ("baseline_nrmse", "float"),
    ("best_effect", "str"),
    ("best_significant", "int"),
    ("best_improvement_percent", "float"),
    ("best_explained_percent", "float"),
    ("best_params", "str"),
    ("missing_effect", "str"),
    ("verdict", "str"),
    ("unexplained_channel", "str"),
    ("unexplained_frequency_hz", "float"),
    ("seconds", "float"),
)


@dataclass(frozen=True)
class DiagnoseSpec:
    """Which datasets to diagnose (file patterns) and which catalog effects to try (None: the whole catalog)."""

    datasets: tuple[str, ...]
    candidates: tuple[str, ...] | None = None

    @classmethod
    def from_dict(cls, d: object) -> DiagnoseSpec:
        """The `[diagnose]` table; FieldError naming the field, its value and what is allowed."""
        if not isinstance(d, Mapping):
            raise FieldError("diagnose", f"diagnose = {d!r}: allowed a table with {list(KEYS)}")
        unknown = sorted(set(d) - set(KEYS))
        if unknown:
            raise FieldError(f"diagnose.{unknown[0]}", f"diagnose.{unknown[0]}: not a key; allowed {list(KEYS)}")
        ds = d.get("datasets")
        if not isinstance(ds, list) or not 1 <= len(ds) <= MAX_DATASETS:
            raise FieldError("diagnose.datasets", f"diagnose.datasets = {ds!r}: allowed 1..{MAX_DATASETS} patterns")
        for i, p in enumerate(ds):
            if not isinstance(p, str) or not p.strip():
                raise FieldError(f"diagnose.datasets[{i}]", f"diagnose.datasets[{i}] = {p!r}: allowed a file pattern")
        cands = d.get("candidates")
        if cands is not None:
            if not isinstance(cands, list) or not cands:
                raise FieldError("diagnose.candidates", f"diagnose.candidates = {cands!r}: a non-empty list of effects")
            for i, c in enumerate(cands):
                if c not in CATALOG:
                    raise FieldError(
                        f"diagnose.candidates[{i}]", f"diagnose.candidates[{i}] = {c!r}: allowed {list(CATALOG)}"
                    )
            cands = tuple(cands)
        return cls(tuple(ds), cands)


def _num(v: object) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def diagnose_row(path: str, candidates: Sequence[str] | None = None) -> dict[str, object]:
    """Diagnose the dataset at `path` on the base model (as `umm diagnose FILE`): one row of COLUMNS."""
    from umm_engine.lab.diagnose import diagnose
    from umm_engine.lab.measurement import load_measurement

    t0 = time.perf_counter()
    row: dict[str, object] = {name: None for name, _ in COLUMNS} | {"dataset": path}
    try:
        result = diagnose(load_measurement(path), candidates=candidates)
    except Exception as exc:  # an unreadable or undiagnosable dataset is a row, never the end of the sweep
        return row | {
            "status": "failed",
            "message": f"{type(exc).__name__}: {exc}",
            "seconds": time.perf_counter() - t0,
        }
    best = result.candidates[0] if result.candidates else None
    unexplained = result.unexplained or {}
    row |= {
        "status": "ok",
        "baseline_nrmse": _num(result.baseline_nrmse),
        "missing_effect": result.missing_effect,
        "verdict": result.message,
        "unexplained_channel": unexplained.get("channel"),
        "unexplained_frequency_hz": _num(unexplained.get("frequency_hz")),
    }
    if best is not None:
        row |= {
            "best_effect": best.effect,
            "best_significant": int(bool(best.significant)),
            "best_improvement_percent": _num(best.improvement_percent),
            "best_explained_percent": _num(best.explained_percent),
            "best_params": json.dumps(jsonable(best.params), sort_keys=True),
        }
    return row | {"seconds": time.perf_counter() - t0}
