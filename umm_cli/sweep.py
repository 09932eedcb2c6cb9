"""`umm sweep SPEC.toml`: a sweep of closed-loop runs on a Dask cluster, its results as Parquet and a summary plot.

The embedded default is a `distributed.LocalCluster` of worker processes on loopback (`--workers N`, dashboard
off); `--scheduler tcp://HOST:8786` runs the same chunks on an existing cluster (its workers need this project
installed). Cases are chunked so a task does many runs (about 4 tasks per worker thread); each worker process
keeps its designs (`_DESIGNS`) between tasks. Tasks have stable keys and `retries=2`; rows are collected by case
key, so a task re-run after a lost worker never counts twice; a task that fails outright becomes failed rows. (Dask
re-runs a task whose worker died without counting it against `retries`, which are for exceptions; a task that
kills `distributed.scheduler.allowed-failures` (3) workers ends as KilledWorker: its runs are failed rows.)
The engine half (spec, sampling, runs) is umm_engine.evaluate.sweep.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import re
import sys
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from umm_cli.plots import save_figure

SCHEMA = "umm-sweep/1"
TASKS_PER_THREAD = 4
MAX_WORKERS = 256
MAX_CHUNK = 100_000
_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|ucx)://[A-Za-z0-9_.\-\[\]:]+$")
#: The metrics the plot shows per controller (those with any value), then the failure rates.
PLOT_METRICS = (
    "p_s_settling_s",
    "p_s_overshoot_mm",
    "p_mz_peak_mm",
    "p_mz_residual_mm",
    "tau_p1_peak_Nm",
    "f_s_peak_N",
    "saturation_pct",
)

_DESIGNS: dict = {}  #: per worker process: gain schedules and controllers by (controller, preset, nominal model)


def run_chunk_task(cases: Sequence) -> list[dict]:
    """The Dask task: run a chunk of cases with this process's design cache."""
    from umm_engine.evaluate.sweep import run_chunk

    return run_chunk(cases, _DESIGNS)


def chunk_size(n_cases: int, threads: int) -> int:
    """Runs per task so that there are about TASKS_PER_THREAD tasks per worker thread (at least 1 run)."""
    return max(1, math.ceil(n_cases / (TASKS_PER_THREAD * max(1, threads))))


def chunk_key(chunk: Sequence) -> str:
    """A stable task key from the chunk's content (its cases and their drawn values): the same chunk, the same key."""
    return "umm-sweep-" + hashlib.sha256(repr(tuple(chunk)).encode()).hexdigest()[:24]


@contextmanager
def open_client(scheduler: str | None, workers: int) -> Iterator:
    """A Dask client: on `scheduler` if given, else on an embedded LocalCluster of `workers` processes (loopback,
    one thread each, no dashboard); closed (with its cluster) on exit."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler, timeout="20s")
        try:
            client.wait_for_workers(1, timeout=60)
            yield client
        finally:
            client.close()
        return
    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            scheduler_port=0,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def worker_threads(client) -> int:
    """The cluster's worker threads (what the default chunk size divides by)."""
    return sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()) or 1


def run_sweep(
    client, cases: Sequence, chunk: int, *, progress: bool = True, on_result: Callable[[dict], None] | None = None
) -> dict[str, dict]:
    """Run `cases` in chunks of `chunk` on the client's cluster -> {case key: row}, each case exactly once.

    `on_result(rows)` is called after each finished task (the tests kill a worker from it)."""
    from distributed import as_completed
    from tqdm import tqdm

    from umm_engine.evaluate.sweep import failed_row

    parts = [list(cases[i : i + chunk]) for i in range(0, len(cases), chunk)]
    futures = client.map(run_chunk_task, parts, key=[chunk_key(p) for p in parts], retries=2, pure=True)
    part_of = {f.key: p for f, p in zip(futures, parts, strict=True)}
    rows: dict[str, dict] = {}
    failures = 0
    with tqdm(total=len(cases), file=sys.stderr, disable=not progress, unit="run", desc="umm sweep") as bar:
        for fut in as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:  # the task itself failed (e.g. KilledWorker): its cases are failed rows
                result = [failed_row(c, f"task failed: {type(exc).__name__}: {exc}") for c in part_of[fut.key]]
            fut.release()
            new = [r for r in result if r["key"] not in rows]
            rows.update((r["key"], r) for r in new)
            failures += sum(r["status"] != "stable" for r in new)
            bar.update(len(new))
            bar.set_postfix(not_stable=failures, refresh=False)
            if on_result is not None:
                on_result(rows)
    return rows


def write_parquet(rows: Sequence[dict], columns: Sequence[tuple[str, str]], path: Path, meta: dict) -> Path:
    """One row per run, typed columns (str, int64, float64; missing values null), `meta` as JSON in the schema."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from umm_engine.evaluate.sweep import finite_or_none

    types = {"str": pa.string(), "int": pa.int64(), "float": pa.float64()}
    cast = {"str": str, "int": int, "float": float}
    arrays = {}
    for name, kind in columns:
        values = [finite_or_none(r.get(name)) for r in rows]
        arrays[name] = pa.array([None if v is None else cast[kind](v) for v in values], type=types[kind])
    table = pa.table(arrays).replace_schema_metadata({"umm-sweep": json.dumps(meta)})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def _label(r: dict) -> str:
    return f"{r['controller']}/{r['preset']}"


def summarize(rows: Sequence[dict]) -> dict[str, dict[str, int]]:
    """Per controller row: runs and how many were stable, diverged, failed."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        d = out.setdefault(_label(r), {"runs": 0, "stable": 0, "diverged": 0, "failed": 0})
        d["runs"] += 1
        d[r["status"]] += 1
    return out


def plot_sweep(rows: Sequence[dict], path: Path, title: str) -> Path:
    """Box plots of each metric per controller, one colour per scenario (stable runs), and the share of diverged
    (solid) and failed (hatched) runs; PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = list(dict.fromkeys(_label(r) for r in rows))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    width = 0.8 / len(scenarios)
    offsets = [(j - (len(scenarios) - 1) / 2) * width for j in range(len(scenarios))]
    metrics = [m for m in PLOT_METRICS if any(r.get(m) is not None and r["status"] == "stable" for r in rows)]
    n = len(metrics) + 1
    cols = min(4, n)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.4 * cols, 3.8 * nrows), squeeze=False)
    x = np.arange(len(labels))
    for ax, m in zip(axes.flat, metrics, strict=False):
        for j, scn in enumerate(scenarios):
            data = [
                [
                    r[m]
                    for r in rows
                    if (_label(r), r["scenario"], r["status"]) == (c, scn, "stable") and r[m] is not None
                ]
                for c in labels
            ]
            keep = [i for i, d in enumerate(data) if d]
            if keep:
                box = ax.boxplot(
                    [data[i] for i in keep], positions=x[keep] + offsets[j], widths=0.9 * width, patch_artist=True
                )
                for patch in box["boxes"]:
                    patch.set(facecolor=f"C{j}", alpha=0.5)
        ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=7)
        ax.set_title(m, fontsize=9)
        ax.grid(alpha=0.3)
    ax = axes.flat[len(metrics)]
    for j, scn in enumerate(scenarios):
        mine = [r for r in rows if r["scenario"] == scn]
        runs = np.array([max(1, sum(_label(r) == c for r in mine)) for c in labels])
        div = np.array([sum(_label(r) == c and r["status"] == "diverged" for r in mine) for c in labels]) / runs
        fail = np.array([sum(_label(r) == c and r["status"] == "failed" for r in mine) for c in labels]) / runs
        ax.bar(x + offsets[j], 100 * div, width, color=f"C{j}", label=scn)
        ax.bar(x + offsets[j], 100 * fail, width, bottom=100 * div, color=f"C{j}", alpha=0.4, hatch="//")
    ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_ylabel("% of runs")
    ax.set_title("not stable: diverged (solid), failed (hatched)", fontsize=9)
    ax.legend(fontsize=7, title="scenario", title_fontsize=7)
    for extra in list(axes.flat)[n:]:
        extra.set_visible(False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, plt)


def _fail(message: str) -> int:
    print(f"umm: error: {message}", file=sys.stderr)
    return 2


def load_doc(path: Path) -> dict:
    """The spec file as a TOML document; ValueError naming the file."""
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not TOML ({exc})") from None


def cmd_diagnose_sweep(args: argparse.Namespace, doc: dict, spec_path: Path) -> int:
    """A `[diagnose]` spec: diagnose every dataset on the cluster, one Parquet row per dataset."""
    from umm_cli.sweep_diagnose import resolve, run_diagnose
    from umm_engine.evaluate.diagnose_sweep import COLUMNS, DiagnoseSpec

    t0 = time.perf_counter()
    try:
        extra = sorted(set(doc) - {"diagnose"})
        if extra:
            raise ValueError(f"{extra[0]}: a [diagnose] spec has no other keys (run sweeps are separate specs)")
        spec = DiagnoseSpec.from_dict(doc["diagnose"])
        paths = resolve(spec.datasets, spec_path.parent)
    except ValueError as exc:
        return _fail(f"{spec_path}: {exc}")
    with open_client(args.scheduler, args.workers or os.cpu_count() or 1) as client:
        threads = worker_threads(client)
        got = run_diagnose(client, paths, spec.candidates, progress=not args.json)
    rows = [got[p] for p in paths]
    meta = {"schema": SCHEMA, "kind": "diagnose", "spec": str(spec_path), "candidates": spec.candidates}
    write_parquet(rows, COLUMNS, Path(args.out), meta)
    wall = time.perf_counter() - t0
    found: dict[str, int] = {}
    for r in rows:
        name = r.get("missing_effect") or ("failed" if r["status"] == "failed" else "none")
        found[name] = found.get(name, 0) + 1
    summary = {
        "schema": "umm-sweep-summary/1",
        "kind": "diagnose",
        "rows": len(rows),
        "by_status": {s: sum(r["status"] == s for r in rows) for s in ("ok", "failed")},
        "missing_effects": found,
        "workers": threads,
        "wall_s": wall,
        "out": args.out,
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{len(rows)} datasets diagnosed in {wall:.1f} s on {threads} workers -> {args.out}")
    for r in rows:
        print(f"  {r['dataset']}: {r['status']}, missing {r.get('missing_effect')}; {r.get('verdict') or r['message']}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from umm_engine.evaluate.sweep import SweepSpec, columns, sample_cases

    t0 = time.perf_counter()
    if args.workers is not None and not 1 <= args.workers <= MAX_WORKERS:
        return _fail(f"--workers = {args.workers}: allowed 1..{MAX_WORKERS}")
    if args.chunk is not None and not 1 <= args.chunk <= MAX_CHUNK:
        return _fail(f"--chunk = {args.chunk}: allowed 1..{MAX_CHUNK} runs per task")
    if args.scheduler is not None and not _ADDRESS.match(args.scheduler):
        return _fail(f"--scheduler = {args.scheduler!r}: allowed a Dask address such as tcp://HOST:8786")
    try:
        doc = load_doc(Path(args.spec))
        if "diagnose" in doc:
            return cmd_diagnose_sweep(args, doc, Path(args.spec))
        spec = SweepSpec.from_dict(doc)
    except ValueError as exc:
        return _fail(str(exc) if str(exc).startswith(str(args.spec)) else f"{args.spec}: {exc}")
    cases = sample_cases(spec)
    out = Path(args.out)
    workers = args.workers or os.cpu_count() or 1
    progress = not args.json
    with open_client(args.scheduler, workers) as client:
        threads = worker_threads(client)
        chunk = args.chunk or chunk_size(len(cases), threads)
        t_map = time.perf_counter()
        got = run_sweep(client, cases, chunk, progress=progress)
        sweep_s = time.perf_counter() - t_map
    rows = [got[c.key] for c in cases]
    meta = {
        "schema": SCHEMA,
        "spec": str(args.spec),
        "samples": spec.samples,
        "seed": spec.seed,
        "scheduler": args.scheduler or f"LocalCluster({workers} processes)",
        "chunk": chunk,
    }
    write_parquet(rows, columns(spec), out, meta)
    if args.plot:
        plot_sweep(rows, Path(args.plot), f"umm sweep {Path(args.spec).name}: {len(rows)} runs, seed {spec.seed}")
    by_status = {s: sum(r["status"] == s for r in rows) for s in ("stable", "diverged", "failed")}
    summary = {
        "schema": "umm-sweep-summary/1",
        "rows": len(rows),
        "by_status": by_status,
        "by_controller": summarize(rows),
        "workers": threads,
        "chunk": chunk,
        "tasks": math.ceil(len(cases) / chunk),
        "sweep_s": sweep_s,
        "runs_per_s": len(rows) / sweep_s if sweep_s > 0 else None,
        "run_s_total": sum(r["seconds"] or 0.0 for r in rows),
        "wall_s": time.perf_counter() - t0,
        "out": str(out),
        "plot": args.plot,
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(
        f"{len(rows)} runs in {sweep_s:.1f} s on {threads} workers ({summary['runs_per_s']:.1f} runs/s, wall "
        f"{summary['wall_s']:.1f} s): {by_status['stable']} stable, {by_status['diverged']} diverged, "
        f"{by_status['failed']} failed -> {out}"
    )
    for label, d in summary["by_controller"].items():
        print(f"  {label:28s} {d['runs']:6d} runs  {d['diverged']:5d} diverged  {d['failed']:5d} failed")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def add_parser(sub) -> None:
    """Register `umm sweep`."""
    sw = sub.add_parser(
        "sweep",
        help="controllers x scenarios x sampled plants (or diagnose over datasets) on a Dask cluster: Parquet",
        description="Run a sweep spec (TOML: controllers, scenarios, parameter distributions, samples, seed; see "
        "examples/sweep.toml) as chunks of compiled closed-loop runs on a Dask cluster: an embedded LocalCluster "
        "(--workers) or an existing scheduler (--scheduler). Writes one Parquet row per run (inputs, metrics, "
        'status stable/diverged/failed). A spec with only `[diagnose] datasets = ["runs/*.csv"]` (and optional '
        "candidates) runs the model lab's diagnose over every dataset instead: one row per dataset. Exit status 0 "
        "(failed runs are rows), 2 for a bad spec or option.",
    )
    sw.add_argument("spec", help="the sweep spec, TOML")
    where = sw.add_mutually_exclusive_group()
    where.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://HOST:8786")
    where.add_argument("--workers", type=int, help="embedded LocalCluster worker processes (default: CPU count)")
    sw.add_argument("--out", required=True, help="results Parquet file")
    sw.add_argument("--plot", help="PNG of the metric distributions per controller and the failure rates")
    sw.add_argument("--chunk", type=int, help="runs per Dask task (default: about 4 tasks per worker)")
    sw.add_argument("--json", action="store_true", help="print the summary as JSON (no progress bar)")
    sw.set_defaults(func=cmd_sweep)
