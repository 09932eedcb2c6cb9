"""`umm scorecard`: every controller row on every scenario and robustness variant, as a table, a heat map and the
runs. The cases run in a pool of worker processes (`--jobs`); the engine (umm_engine.evaluate) stays free of them.

Writes DIR/scorecard.md, DIR/scorecard.json, DIR/heatmap.png and DIR/runs/<case key>.csv; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from umm_cli.plots import save_figure

#: The small grid of --quick (the test runs it): two rows, one step scenario and one job, two variants.
QUICK_CONTROLLERS = ("open-loop/ours", "mpc-pi/ours")
QUICK_SCENARIOS = ("paper-4.1", "pick-0.15")
QUICK_VARIANTS = ("nominal", "stiffness+20")
#: Above this many rows the heat map shows each (controller, scenario) by its worst variant.
HEATMAP_MAX_ROWS = 120

_worker: dict[str, object] = {}  #: per worker process: the output directory and its schedules by row key


def _init_worker(out_dir: str) -> None:
    _worker.clear()
    _worker["out"] = Path(out_dir)
    _worker["schedules"] = {}


def _run_one(case):
    """Run a case in this worker (schedules cached per row), write its run CSV; (result, csv path or None)."""
    from dataclasses import replace

    from umm_engine.evaluate.score import error_result, run_case, schedule_for

    t0 = time.perf_counter()
    cache: dict = _worker.setdefault("schedules", {})
    try:
        sched = cache.get(case.row.key)
        if sched is None:
            sched = cache[case.row.key] = schedule_for(case)
        result, run = run_case(case, sched)
    except Exception as exc:  # a bug in one case must not sink the grid: reported as status "error"
        result, run = error_result(case, f"{type(exc).__name__}: {exc}"), None
    path = None
    if run is not None:
        out: Path = _worker["out"]
        path = f"runs/{case.key}.csv"
        (out / path).write_text(run.to_csv())
    return replace(result, elapsed_s=time.perf_counter() - t0), path


def _names(text: str | None) -> tuple[str, ...] | None:
    """Comma-separated names, each once in the order given; None when the option was not given."""
    if text is None:
        return None
    return tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))


def _fail(message: str) -> int:
    print(f"umm: error: {message}", file=sys.stderr)
    return 2


def _command_line(args: argparse.Namespace) -> str:
    """The command as given (options in a fixed order), for the report's header."""
    parts = ["umm scorecard"]
    for flag in ("controllers", "scenarios", "variants"):
        if getattr(args, flag):
            parts.append(f"--{flag} {getattr(args, flag)}")
    if args.quick:
        parts.append("--quick")
    if args.jobs is not None:
        parts.append(f"--jobs {args.jobs}")
    parts.append(f"--out {args.out}")
    return " ".join(parts)


def plot_heatmap(doc: dict, path: Path) -> Path:
    """Cases x figures, colour = pass/fail margin (green passes, red fails, grey: no threshold); PNG."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from umm_engine.evaluate.report import format_figure, margins

    keys, names, grid = margins(doc)
    labels: list[list[str]] = [[format_figure(n, r["figures"][n]) for n in names] for r in doc["rows"]]
    title = "scorecard: green passes, red fails (deeper = more margin (limit - value) / limit), grey: no threshold"
    if len(keys) > HEATMAP_MAX_ROWS:  # one row per (controller, preset, scenario): the share of its variants passing
        groups: dict[str, list[list[float]]] = {}
        for r, g in zip(doc["rows"], grid, strict=True):
            groups.setdefault(f"{r['controller']}/{r['preset']} {r['scenario']}", []).append(g)
        keys, grid, labels = list(groups), [], []
        for gs in groups.values():
            cols = [[v for v in col if not math.isnan(v)] for col in zip(*gs, strict=True)]
            grid.append([2.0 * sum(v > 0 for v in c) / len(c) - 1.0 if c else math.nan for c in cols])
            labels.append([f"{sum(v > 0 for v in c)}/{len(c)}" if c else "" for c in cols])
        title = "scorecard: share of the variants passing each figure (green all, red none), grey: no threshold"
    data = np.ma.masked_invalid(np.array(grid, dtype=float).reshape(len(keys), len(names)))
    fig, ax = plt.subplots(figsize=(2.5 + 0.6 * len(names), 1.8 + 0.19 * len(keys)))
    cmap = matplotlib.colormaps["RdYlGn"].copy()
    cmap.set_bad("#d0d0d0")
    im = ax.imshow(data, cmap=cmap, vmin=-1.0, vmax=1.0, aspect="auto", interpolation="nearest")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(keys)), keys, fontsize=7)
    for i, row in enumerate(labels):
        for j, text in enumerate(row):
            if text and text != "-":
                ax.text(j, i, text, ha="center", va="center", fontsize=6)
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.03, pad=0.02, label="fail  <  0  <  pass")
    fig.tight_layout()
    return save_figure(fig, path, plt)


def appendix_b(out: Path, points: int = 61) -> str | None:
    """Appendix B: J and kappa (eq B.4) of K_mest and K_md over the in-plane workspace, plotted like the paper's
    Fig. 14 into out/fig14.png (the grid of `umm indices`); None when the engine has no workspace_indices yet."""
    import importlib.util

    import numpy as np

    from umm_engine.model import stiffness

    if not hasattr(stiffness, "workspace_indices") or importlib.util.find_spec("umm_cli.fig14") is None:
        return None
    from umm_cli.fig14 import plot_fig14
    from umm_engine.model.params import table1

    params = table1()
    xs = np.linspace(-params.l_fl / 2, params.l_fl / 2, points)
    ys = np.linspace(-params.l_fh / 2, params.l_fh / 2, points)
    plot_fig14(stiffness.workspace_indices(params, xs, ys), out / "fig14.png")
    return "fig14.png"


def cmd_scorecard(args: argparse.Namespace) -> int:
    from umm_engine.evaluate.cases import build_grid, scenario_specs, select_rows
    from umm_engine.evaluate.report import scorecard_doc, to_markdown

    given = {"--controllers": _names(args.controllers), "--scenarios": _names(args.scenarios)}
    given["--variants"] = _names(args.variants)
    for flag, names in given.items():
        if names is not None and not names:
            return _fail(f"{flag}: no names given; give comma-separated names or leave the option out")
    controllers = given["--controllers"] or (QUICK_CONTROLLERS if args.quick else None)
    scen = given["--scenarios"] or (QUICK_SCENARIOS if args.quick else None)
    variants = given["--variants"] or (QUICK_VARIANTS if args.quick else None)
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1 or jobs > 256:
        return _fail(f"--jobs = {jobs}: must be in [1, 256]")
    try:
        rows = None if controllers is None else select_rows(controllers)
        cases = build_grid(rows, scen, variants)
    except ValueError as exc:
        flag = {"controller": "--controllers", "scenario": "--scenarios", "variant": "--variants"}
        name = str(exc).split(" ", 1)[0]
        return _fail(f"{flag.get(name, '')}: {exc}".lstrip(": "))
    if not cases:
        return _fail(
            "the selection has no cases (a variant that cannot change a scenario, e.g. slider-friction "
            "under the stepper or noise on a noisy job, is left out)"
        )
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results, files = [None] * len(cases), {}

    def done(i: int, res, path) -> None:
        results[i] = res
        if path:
            files[res.key] = path
        n = sum(r is not None for r in results)
        verdict = "pass" if res.passed else "FAIL"
        print(
            f"[{n}/{len(cases)}] {res.key}: {res.status} {verdict} ({res.elapsed_s:.1f} s)", file=sys.stderr, flush=True
        )

    workers = min(jobs, len(cases))  # no idle processes for a small grid
    if workers == 1:
        _init_worker(str(out))
        for i, case in enumerate(cases):
            done(i, *_run_one(case))
    else:
        with ProcessPoolExecutor(
            workers, mp_context=get_context("spawn"), initializer=_init_worker, initargs=(str(out),)
        ) as pool:
            futures = {pool.submit(_run_one, c): i for i, c in enumerate(cases)}
            for fut in as_completed(futures):
                done(futures[fut], *fut.result())
    elapsed = time.perf_counter() - t0
    outputs = {"heat map": "heatmap.png", "runs": "runs/"}
    fig14 = appendix_b(out)
    if fig14:
        outputs["Appendix B (J, kappa of K_mest and K_md, eq B.4; cf. Fig. 14)"] = fig14
    command = _command_line(args)
    doc = scorecard_doc(
        results,
        scenario_specs(),
        run_files=files,
        elapsed_s=elapsed,
        workers=workers,
        cpus=os.cpu_count(),
        command=command,
        outputs=outputs,
    )
    (out / "scorecard.json").write_text(json.dumps(doc, indent=1, allow_nan=False))
    (out / "scorecard.md").write_text(to_markdown(doc))
    plot_heatmap(doc, out / "heatmap.png")
    s = doc["summary"]
    print(
        f"{s['cases']} cases in {elapsed:.1f} s ({workers} workers): {s['passed']} pass; {out}/scorecard.md",
        file=sys.stderr,
    )
    if args.json:
        print(json.dumps(doc, indent=1, allow_nan=False))
    return 1 if s["by_status"].get("error") else 0


def add_parser(sub) -> None:
    """Register `umm scorecard`."""
    from umm_engine.evaluate.variants import VARIANTS

    sc = sub.add_parser(
        "scorecard",
        help="every controller on every scenario and robustness variant: table, heat map, runs",
        description="Run the scorecard grid (controller rows x scenarios x variants) and write DIR/scorecard.md, "
        "DIR/scorecard.json, DIR/heatmap.png and DIR/runs/*.csv. Rows: a controller name (every preset) or "
        "name/preset, e.g. mpc-pi or mpc-i/paper-sim; scenarios: paper-4.1, paper-4.3-*, pick-0.15, pick-0.35; "
        f"variants: {', '.join(VARIANTS)}. Exit status 0, 2 for a bad option, 1 if a case raised an error (its "
        "row has status error).",
    )
    sc.add_argument("--controllers", help="comma-separated rows (default: every available row)")
    sc.add_argument("--scenarios", help="comma-separated scenarios (default: all)")
    sc.add_argument("--variants", help="comma-separated robustness variants (default: all)")
    sc.add_argument("--out", required=True, help="output directory")
    sc.add_argument("--json", action="store_true", help="print the table as JSON on stdout")
    sc.add_argument("--jobs", type=int, help="worker processes (default: the CPU count)")
    sc.add_argument(
        "--quick",
        action="store_true",
        help=f"a small grid: {', '.join(QUICK_CONTROLLERS)} on "
        f"{', '.join(QUICK_SCENARIOS)}, variants {', '.join(QUICK_VARIANTS)}",
    )
    sc.set_defaults(func=cmd_scorecard)
