"""The scorecard as one table: a JSON document (schema `SCHEMA`) and its Markdown rendering.

Columns are the figures of `score.FIGURES` (the engine's quantity names with their units); the thresholds the
rows are judged by are written into both forms, so a reader can check every pass and fail.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from umm_engine.evaluate.cases import ScenarioSpec
from umm_engine.evaluate.score import FIGURES, STATUSES, THRESHOLDS, CaseResult
from umm_engine.evaluate.variants import VARIANTS
from umm_engine.jsonable import jsonable

SCHEMA = "umm-scorecard/1"
#: Keys of every row of the JSON table, in order.
ROW_KEYS = (
    "key",
    "controller",
    "preset",
    "scenario",
    "kind",
    "variant",
    "status",
    "message",
    "pass",
    "figures",
    "checks",
    "run_csv",
    "elapsed_s",
)


def result_row(r: CaseResult, run_csv: str | None = None) -> dict[str, object]:
    """One JSON row of the table."""
    return {
        "key": r.key,
        "controller": r.controller,
        "preset": r.preset,
        "scenario": r.scenario,
        "kind": r.kind,
        "variant": r.variant,
        "status": r.status,
        "message": r.message,
        "pass": r.passed,
        "figures": {f.name: r.figures.get(f.name) for f in FIGURES},
        "checks": r.checks,
        "run_csv": run_csv,
        "elapsed_s": r.elapsed_s,
    }


def scorecard_doc(
    results: Sequence[CaseResult],
    scenarios: Sequence[ScenarioSpec],
    *,
    run_files: dict[str, str] | None = None,
    elapsed_s: float | None = None,
    workers: int | None = None,
    cpus: int | None = None,
    command: str | None = None,
    outputs: dict[str, str] | None = None,
) -> dict[str, object]:
    """The whole scorecard as a JSON-ready dict (schema `SCHEMA`); outputs: the other files written beside it
    (what -> relative path, e.g. the heat map and the Appendix B plot)."""
    files = run_files or {}
    rows = [result_row(r, files.get(r.key)) for r in results]
    used = {r.variant for r in results}
    return jsonable(
        {
            "schema": SCHEMA,
            "command": command,
            "elapsed_s": elapsed_s,
            "workers": workers,
            "cpus": cpus,
            "outputs": dict(outputs or {}),
            "columns": [{"name": f.name, "unit": f.unit, "description": f.description} for f in FIGURES],
            "thresholds": [
                {"figure": t.figure, "op": t.op, "limit": t.limit, "kinds": list(t.kinds), "why": t.why}
                for t in THRESHOLDS
            ],
            "scenarios": [
                {"name": s.name, "kind": s.kind, "description": s.description}
                for s in scenarios
                if s.name in {r.scenario for r in results}
            ],
            "variants": [{"name": v.name, "description": v.description} for v in VARIANTS.values() if v.name in used],
            "summary": {
                "cases": len(rows),
                "passed": sum(1 for r in rows if r["pass"]),
                "by_status": {s: sum(1 for r in rows if r["status"] == s) for s in STATUSES},
            },
            "rows": rows,
        }
    )


def format_figure(name: str, value: float | None) -> str:
    """A figure as text: rho_max to 5 decimals, others to 2 (3 significant when small or large); "-" undefined."""
    if value is None:
        return "-"
    if name == "rho_max":
        return f"{value:.5f}"
    if value == 0.0:
        return "0"
    return f"{value:.3g}" if abs(value) < 0.01 or abs(value) >= 1000 else f"{value:.2f}"


def _cell(name: str, value: float | None, check: dict | None) -> str:
    text = format_figure(name, value)
    return f"**{text}**" if check is not None and not check["pass"] else text


def _by_row(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    out: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        out.setdefault((r["controller"], r["preset"]), []).append(r)
    return out


def to_markdown(doc: dict[str, object]) -> str:
    """The scorecard as Markdown: header, thresholds, variants, then one table (failing figures in bold)."""
    cols = doc["columns"]
    s = doc["summary"]
    lines = ["# UMM scorecard", ""]
    if doc.get("command"):
        lines.append(f"Made by `{doc['command']}`.")
    if doc.get("elapsed_s") is not None:
        lines.append(
            f"{s['cases']} cases in {doc['elapsed_s']:.1f} s wall time with {doc.get('workers')} worker processes "
            f"on {doc.get('cpus')} CPUs; "
            f"{s['passed']} pass every threshold. Status counts: "
            + ", ".join(f"{k} {v}" for k, v in s["by_status"].items() if v)
            + "."
        )
    if doc.get("outputs"):
        lines.append("Beside this table: " + ", ".join(f"{k} `{v}`" for k, v in doc["outputs"].items()) + ".")
    lines += ["", "## Thresholds", "", "| figure | pass if | on | why |", "|---|---|---|---|"]
    lines += [
        f"| {t['figure']} | {t['op']} {t['limit']:g} | {', '.join(t['kinds'])} | {t['why']} |"
        for t in doc["thresholds"]
    ]
    judged = {t["figure"] for t in doc["thresholds"]}
    lines += [
        "",
        "Reported, not judged: " + ", ".join(f"`{c['name']}`" for c in cols if c["name"] not in judged) + ". At rest "
        "`p_e_error_mm` is mostly the platform's static tilt under the slider's moment (the equilibrium policy's).",
        "A job that does not finish (a move not settled 30 s after its reference arrived) has status `failed`; a "
        "run whose slider leaves the travel `diverged`; a gain set refused by eqs 28-30 `unstable`.",
        "",
        "## Scenarios and variants",
        "",
    ]
    lines += [f"- `{sc['name']}` ({sc['kind']}): {sc['description']}" for sc in doc["scenarios"]]
    lines += [f"- variant `{v['name']}`: {v['description']}" for v in doc["variants"]]
    lines += ["", "## Columns", ""]
    lines += [f"- `{c['name']}` [{c['unit']}]: {c['description']}" for c in cols]
    lines += ["", "## Summary: cases passing every threshold, per controller row", ""]
    lines += ["| controller | preset | step scenarios | jobs | jobs, nominal plant |", "|---|---|---|---|---|"]
    for (ctrl, preset), rs in _by_row(doc["rows"]).items():

        def count(sel: list[dict]) -> str:
            return f"{sum(r['pass'] for r in sel)}/{len(sel)}" if sel else "-"

        step = [r for r in rs if r["kind"] == "step"]
        job = [r for r in rs if r["kind"] == "job"]
        nominal = [r for r in job if r["variant"] == "nominal"]
        lines.append(f"| {ctrl} | {preset} | {count(step)} | {count(job)} | {count(nominal)} |")
    head = ["controller", "preset", "scenario", "variant", "status", "pass", *[c["name"] for c in cols]]
    lines += ["", "## Table", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in doc["rows"]:
        cells = [r["controller"], r["preset"], r["scenario"], r["variant"], r["status"], "yes" if r["pass"] else "no"]
        cells += [_cell(c["name"], r["figures"][c["name"]], r["checks"].get(c["name"])) for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    notes = [r for r in doc["rows"] if r["message"]]
    if notes:
        lines += ["", "## Messages", ""]
        lines += [f"- `{r['key']}` ({r['status']}): {r['message']}" for r in notes]
    return "\n".join(lines) + "\n"


def margins(doc: dict[str, object]) -> tuple[list[str], list[str], list[list[float]]]:
    """(row keys, figure names, signed score per row and figure) for a heat map: a pass scores 0.25 + 0.75 m,
    a fail -(0.25 + 0.75 |m|) with m the check's margin (so a narrow pass and a narrow fail differ in colour);
    NaN where the figure has no threshold."""
    names = [c["name"] for c in doc["columns"]]
    keys, grid = [], []
    for r in doc["rows"]:
        keys.append(r["key"])
        row = []
        for n in names:
            c = r["checks"].get(n)
            if c is None:
                row.append(math.nan)
            else:
                row.append((0.25 + 0.75 * abs(float(c["margin"]))) * (1.0 if c["pass"] else -1.0))
        grid.append(row)
    return keys, names, grid
