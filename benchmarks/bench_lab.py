"""Model-lab speed: one replay of a 30 s, 100 Hz record and `diagnose` with the full catalog on it.

The replay figures were a test's bound once (< 0.1 s); speed lives here now, as printed medians and the ratio
of diagnose to replay measured in one run (issue 17; issue 12 asks for <= 15), in wall and in CPU time, and
the replays and sensitivity passes diagnose counted itself.

Run: python benchmarks/bench_lab.py [--repeat N] [--workers W] [--json]
Prints medians of repeated runs and the machine. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from concurrent.futures import ThreadPoolExecutor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="repetitions of diagnose (median reported)")
    parser.add_argument("--workers", type=int, default=2, help="candidates fitted in parallel")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()

    from umm_engine.lab.catalog import ActiveEffect
    from umm_engine.lab.diagnose import diagnose
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.replay import Replayer
    from umm_engine.lab.synth import synthesize

    meas, _ = synthesize(
        [ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})], Excitation(duration=30.0), seed=1
    )
    rp = Replayer(meas)
    from umm_engine.lab.catalog import LabModel

    model = LabModel.for_measurement(meas)
    x0 = rp.initial_state(model)
    rp.run(model)  # warm (compiles on a cold numba cache)
    replays, replays_x0, replays_cpu = [], [], []
    for _ in range(15):
        t0, c0 = time.perf_counter(), time.process_time()
        rp.run(model)
        replays.append(time.perf_counter() - t0)
        replays_cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        rp.run(model, x0=x0)
        replays_x0.append(time.perf_counter() - t0)
    walls, cpus, verdict, cost = [], [], None, None
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        with ThreadPoolExecutor(max_workers=args.workers) as pool:
            result = diagnose(meas, map_fn=pool.map)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        verdict, cost = result.missing_effect, result.cost
    figures = {
        "machine": f"{platform.node()} {platform.machine()} cpus={os.cpu_count()}",
        "python": platform.python_version(),
        "record_s": 30.0,
        "replay_30s_ms": statistics.median(replays) * 1e3,  # free run, x0 estimated from the record
        "replay_30s_x0_given_ms": statistics.median(replays_x0) * 1e3,
        "diagnose_30s_wall_s": statistics.median(walls),
        # measured in this run: how many replays of the same record one diagnosis costs
        "diagnose_in_replays": statistics.median(walls) / statistics.median(replays),
        # the same in CPU time (all threads): less sensitive to other load on the machine
        "diagnose_in_replays_cpu": statistics.median(cpus) / statistics.median(replays_cpu),
        # what diagnose counted: whole-record replays and sensitivity passes (each ~0.5-2 replays' time)
        "diagnose_replays_used": cost["replays"] if cost else None,
        "diagnose_sensitivity_passes": cost["sensitivity_passes"] if cost else None,
        "diagnose_workers": args.workers,
        "diagnose_verdict": verdict,
    }
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    for key, value in figures.items():
        print(f"{key:24s} {value:.3f}" if isinstance(value, float) else f"{key:24s} {value}")


if __name__ == "__main__":
    main()
