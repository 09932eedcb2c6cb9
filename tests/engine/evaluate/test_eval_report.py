"""The scorecard table's JSON schema and its Markdown form, on real cases."""

from __future__ import annotations

import json

import pytest

from umm_engine.evaluate.cases import build_grid, scenario_specs, select_rows
from umm_engine.evaluate.report import ROW_KEYS, SCHEMA, margins, scorecard_doc, to_markdown
from umm_engine.evaluate.score import FIGURES, STATUSES, THRESHOLDS, error_result, run_case


@pytest.fixture(scope="module")
def doc() -> dict:
    cases = build_grid(select_rows(("open-loop/ours",)), ("paper-4.1", "paper-4.3-load2"), ("nominal", "noise"))
    results = [run_case(c)[0] for c in cases]
    results.append(error_result(cases[0], "RuntimeError: a bug"))  # a crashed case is a row too
    return scorecard_doc(results, scenario_specs(), run_files={cases[0].key: "runs/x.csv"}, elapsed_s=1.5, workers=2)


def test_json_schema(doc: dict) -> None:
    text = json.dumps(doc, allow_nan=False)  # strict JSON: no NaN, no numpy
    assert json.loads(text) == doc
    assert doc["schema"] == SCHEMA
    assert [c["name"] for c in doc["columns"]] == [f.name for f in FIGURES]
    assert all(c["unit"] and c["description"] for c in doc["columns"])
    assert len(doc["thresholds"]) == len(THRESHOLDS)
    assert {s["name"] for s in doc["scenarios"]} == {"paper-4.1", "paper-4.3-load2"}
    assert {v["name"] for v in doc["variants"]} == {"nominal", "noise"}
    assert len(doc["rows"]) == 5
    for r in doc["rows"]:
        assert tuple(r) == ROW_KEYS
        assert r["status"] in STATUSES
        assert list(r["figures"]) == [f.name for f in FIGURES]
        assert all(v is None or isinstance(v, float) for v in r["figures"].values())
        for name, c in r["checks"].items():
            assert set(c) == {"op", "limit", "value", "pass", "margin"} and name in r["figures"]
            assert c["value"] == r["figures"][name]
        assert r["pass"] == (r["status"] == "ok" and all(c["pass"] for c in r["checks"].values()))
    assert doc["rows"][0]["run_csv"] == "runs/x.csv" and doc["rows"][1]["run_csv"] is None
    s = doc["summary"]
    assert s["cases"] == 5 and s["by_status"]["error"] == 1 and s["by_status"]["ok"] == 4
    assert s["passed"] == sum(r["pass"] for r in doc["rows"])


def test_markdown_has_the_thresholds_and_one_line_per_row(doc: dict) -> None:
    md = to_markdown(doc)
    for t in THRESHOLDS:
        assert f"| {t.figure} | {t.op} {t.limit:g} |" in md
    table = [line for line in md.splitlines() if line.startswith("| open-loop | ours | paper-4")]
    assert len(table) == 5
    passed = sum(r["pass"] for r in doc["rows"])
    assert f"| open-loop | ours | {passed}/5 | - | - |" in md  # the summary per controller row
    assert "RuntimeError: a bug" in md
    assert "5 cases in 1.5 s" in md


def test_heat_map_scores_pass_positive_and_fail_negative(doc: dict) -> None:
    keys, names, grid = margins(doc)
    assert keys == [r["key"] for r in doc["rows"]] and names == [f.name for f in FIGURES]
    for r, row in zip(doc["rows"], grid, strict=True):
        for n, v in zip(names, row, strict=True):
            c = r["checks"].get(n)
            if c is None:
                assert v != v  # NaN: no threshold
            else:
                assert (v > 0) == c["pass"] and 0.25 <= abs(v) <= 1.0
