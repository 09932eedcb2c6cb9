"""Retuning while the loop runs: deadline misses of the 100 Hz loop across PATCH /tuning calls, and their latency.

A real `umm serve` (bench_service.Server) runs a long pick-and-place job; `--calls` retunes (R scaled by 1.0 and
1.1 in turn, each a full 49-point design in the design worker) are sent one after another, with `--hogs`
busy-looping processes loading the machine (a browser, other servers). The loop's ticks and misses are read from
GET /status before and after. Target (issues 4, 5): misses < 0.1 %.

Run: python benchmarks/bench_retune.py [--calls N] [--repeat N] [--hogs H] [--json]
Prints the machine, each run and the median. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from bench_service import Server, machine

HOG = "while True: pass"


def one_run(calls: int, hogs: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="umm-bench-retune-") as tmp:
        srv = Server(Path(tmp))
        srv.start()
        procs: list[subprocess.Popen] = []
        try:
            time.sleep(3.0)  # the design worker warms up
            r0 = httpx.get(f"{srv.api}/tuning", timeout=10).json()["values"]["R"]
            httpx.post(
                f"{srv.api}/jobs",
                headers=srv.headers,
                timeout=10,
                json={"moves": [{"p_s_target": 0.2, "dwell_s": 60.0}]},
            )
            procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
            before = httpx.get(f"{srv.api}/status", timeout=10).json()["loop"]
            lat = []
            for i in range(calls):
                t = time.perf_counter()
                r = httpx.patch(
                    f"{srv.api}/tuning",
                    headers=srv.headers,
                    timeout=60,
                    json={"R": [v * (1.0 + 0.1 * (i % 2)) for v in r0]},
                )
                lat.append(time.perf_counter() - t)
                if r.status_code != 200:
                    raise RuntimeError(f"PATCH /tuning answered {r.status_code}: {r.text[:300]}")
            after = httpx.get(f"{srv.api}/status", timeout=10).json()["loop"]
        finally:
            for p in procs:
                p.kill()
                p.wait(5)
            srv.stop()
    ticks = after["ticks"] - before["ticks"]
    misses = after["deadline_misses"] - before["deadline_misses"]
    a = np.array(lat) * 1e3
    return {
        "calls": calls,
        "hogs": hogs,
        "ticks": ticks,
        "misses": misses,
        "miss_ratio": misses / max(ticks, 1),
        "retune_ms": {"p50": float(np.percentile(a, 50)), "max": float(a.max())},
        "scheduling": after.get("scheduling"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=10, help="retunes per run (default 10)")
    ap.add_argument("--repeat", type=int, default=3, help="runs; the median is reported (default 3)")
    ap.add_argument("--hogs", type=int, default=2, help="busy-looping processes during the retunes (default 2)")
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    args = ap.parse_args()
    runs = []
    for i in range(args.repeat):
        runs.append(one_run(args.calls, args.hogs))
        if not args.json:
            r = runs[-1]
            print(
                f"run {i + 1}: {r['misses']} misses in {r['ticks']} ticks ({100 * r['miss_ratio']:.3f} %), "
                f"retune p50 {r['retune_ms']['p50']:.0f} ms, max {r['retune_ms']['max']:.0f} ms "
                f"({r['scheduling']})",
                flush=True,
            )
    med = {
        "miss_ratio": statistics.median(r["miss_ratio"] for r in runs),
        "retune_p50_ms": statistics.median(r["retune_ms"]["p50"] for r in runs),
    }
    if args.json:
        print(json.dumps({"machine": machine(), "runs": runs, "median": med}, indent=2))
    else:
        print(f"machine: {machine()}")
        print(
            f"median of {len(runs)}: misses {100 * med['miss_ratio']:.3f} % (target < 0.1 %), "
            f"retune {med['retune_p50_ms']:.0f} ms, {args.calls} retunes with {args.hogs} CPU hogs"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
