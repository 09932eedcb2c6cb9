"""`umm sweep` throughput: runs per second with 1 and 2 Dask workers, the scaling efficiency, and a 10,000-run sweep.

The throughput spec is compiled closed loops only (mpc-pi, lqr-i and open-loop on the paper's Sec. 4.1 step; cable
stiffness, load, position and noise seed drawn): each worker count gets its own LocalCluster (processes, one
thread each), warmed by one chunk per worker (numba's cache loaded, the designs built and cached), then `--repeat`
timed sweeps of `--runs` runs (median and min). Also the cost a worker caches: a design (the gain schedule over
the travel and the step controller) against a run, in this process. `--big N` times one whole `umm sweep` of N runs
as a subprocess with `--workers 2` (cluster start-up, Parquet included).

Run: python benchmarks/bench_sweep.py [--runs 400] [--repeat 3] [--big 10000] [--json]
Prints the machine (and its load: the wall times include waiting for a busy machine). Not a test: nothing asserts.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

THREE = ("mpc-pi/ours", "lqr-i/ours", "open-loop/ours")


def spec_doc(samples: int, controllers: tuple[str, ...] = THREE) -> dict:
    """Compiled controllers on paper-4.1 over drawn plants (every run on the compiled loop)."""
    return {
        "samples": samples,
        "seed": 1,
        "controllers": list(controllers),
        "scenarios": ["paper-4.1"],
        "params": {
            "stiffness_scale": {"dist": "uniform", "low": 0.8, "high": 1.2},
            "load_mass": {"dist": "uniform", "low": 1.0, "high": 1.8},
            "p_mx": {"dist": "uniform", "low": -0.1, "high": 0.1},
            "noise_scale": 1.0,
            "noise_seed": {"dist": "uniform", "low": 0, "high": 9999},
        },
    }


def _toml(doc: dict) -> str:
    def val(v: object) -> str:
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        return json.dumps(v)

    lines = [f"{k} = {val(v)}" for k, v in doc.items() if k != "params"]
    return "\n".join([*lines, "[params]", *(f"{k} = {val(v)}" for k, v in doc["params"].items())]) + "\n"


def design_vs_run() -> dict:
    """Seconds of one design (schedule + step controller, what a worker caches) and of one cached run."""
    from umm_engine.evaluate.sweep import SweepSpec, run_chunk, sample_cases

    cases = sample_cases(SweepSpec.from_dict(spec_doc(21) | {"controllers": ["mpc-pi/ours"]}))
    run_chunk(cases[:1], {})  # numba's cache loaded, not timed
    firsts = []
    for _ in range(3):  # a fresh cache designs on its first run (median of 3)
        designs: dict = {}
        t0 = time.perf_counter()
        run_chunk(cases[:1], designs)
        firsts.append(time.perf_counter() - t0)
    first = statistics.median(firsts)
    times = []
    for c in cases[1:]:
        t = time.perf_counter()
        run_chunk([c], designs)
        times.append(time.perf_counter() - t)
    run = statistics.median(times)
    return {"design_s": first - run, "run_s": run, "runs_timed": len(times)}


def throughput(workers: int, runs: int, repeat: int) -> dict:
    from distributed import Client, LocalCluster

    from umm_cli.sweep import chunk_size, run_sweep
    from umm_engine.evaluate.sweep import SweepSpec, sample_cases

    cases = sample_cases(SweepSpec.from_dict(spec_doc(max(1, runs // 3))))
    t0 = time.perf_counter()
    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.CRITICAL,
        ) as cluster,
        Client(cluster) as client,
    ):
        start_s = time.perf_counter() - t0
        warm = sample_cases(SweepSpec.from_dict(spec_doc(2 * workers) | {"seed": 99}))
        t1 = time.perf_counter()
        run_sweep(client, warm, len(warm) // (3 * workers) or 1, progress=False)  # every worker designs every row
        warm_s = time.perf_counter() - t1
        rates = []
        for i in range(repeat):
            batch = sample_cases(SweepSpec.from_dict(spec_doc(max(1, runs // 3)) | {"seed": 1000 + i}))
            t = time.perf_counter()
            rows = run_sweep(client, batch, chunk_size(len(batch), workers), progress=False)
            rates.append(len(rows) / (time.perf_counter() - t))
    return {
        "workers": workers,
        "runs": len(cases),
        "cluster_start_s": start_s,
        "warm_up_s": warm_s,
        "runs_per_s_median": statistics.median(rates),
        "runs_per_s_max": max(rates),
        "runs_per_s_all": rates,
    }


def big_sweep(n: int) -> dict:
    """One `umm sweep` of n runs (mpc-pi and lqr-i, n/2 plants each), as a user runs it (subprocess, --workers 2):
    wall time and its summary."""
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    umm = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "big.toml"
        spec.write_text(_toml(spec_doc(max(1, n // 2), ("mpc-pi/ours", "lqr-i/ours"))))
        out = Path(tmp) / "big.parquet"
        t0 = time.perf_counter()
        res = subprocess.run(
            [*umm, "sweep", str(spec), "--workers", "2", "--out", str(out), "--json"],
            capture_output=True,
            text=True,
            check=True,
        )
        wall = time.perf_counter() - t0
        summary = json.loads(res.stdout)
    return {"runs": summary["rows"], "wall_s": wall, "summary": summary}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=400, help="runs per timed sweep (a multiple of 3)")
    parser.add_argument("--repeat", type=int, default=3, help="timed sweeps per worker count (median reported)")
    parser.add_argument("--big", type=int, default=0, help="also time one whole `umm sweep` of this many runs")
    parser.add_argument("--no-throughput", action="store_true", help="skip the 1- and 2-worker throughput part")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()
    machine = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_average_1_5_15": os.getloadavg(),
    }
    doc: dict = {"machine": machine, "design_vs_run": design_vs_run()}
    doc["throughput"] = [] if args.no_throughput else [throughput(w, args.runs, args.repeat) for w in (1, 2)]
    if doc["throughput"]:
        one, two = (t["runs_per_s_median"] for t in doc["throughput"])
        doc["scaling_efficiency"] = two / (2 * one)
    if args.big:
        doc["big"] = big_sweep(args.big)
    doc["machine"]["load_average_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(doc, indent=1))
        return
    print(
        f"machine: {machine['platform']}, Python {machine['python']}, {machine['cpus']} CPUs, "
        f"load {machine['load_average_1_5_15']}"
    )
    d = doc["design_vs_run"]
    print(
        f"design (schedule + controller, cached per worker): {d['design_s']:.3f} s; "
        f"a cached run: {1e3 * d['run_s']:.1f} ms"
    )
    for t in doc["throughput"]:
        print(
            f"{t['workers']} worker(s): {t['runs_per_s_median']:.1f} runs/s median of {len(t['runs_per_s_all'])} "
            f"sweeps "
            f"of {t['runs']} runs (max {t['runs_per_s_max']:.1f}); cluster start {t['cluster_start_s']:.1f} s, "
            f"warm-up {t['warm_up_s']:.1f} s"
        )
    if doc["throughput"]:
        print(f"scaling efficiency 1 -> 2 workers: {100 * doc['scaling_efficiency']:.0f} %")
    if args.big:
        b = doc["big"]
        print(
            f"umm sweep of {b['runs']} runs, --workers 2: {b['wall_s']:.1f} s wall "
            f"({b['summary']['runs_per_s']:.1f} runs/s in the sweep itself)"
        )
    print(f"load after: {doc['machine']['load_average_after']}")


if __name__ == "__main__":
    main()
