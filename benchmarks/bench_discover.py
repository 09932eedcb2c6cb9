"""Discovery speed: `discover` on a 30 s, 100 Hz record with a term outside the catalog, in replays of that record.

The record hides rig-sample-c's drag (-4.0 * dp_s on p_mz, a `terms.terms_effect`). Measured in one run: the
median of one `Replayer(meas).run(model)` of the nominal model (compiled path), of the same replay with the
discovered term's user effect in the model, and of `discover`; printed with the ratios (issue 12 item 5: at most
30 replays). Not a test: nothing here asserts.

Run: python benchmarks/bench_discover.py [--repeat N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="repetitions of discover (median reported)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()

    from umm_engine.lab.catalog import LabModel
    from umm_engine.lab.discover import discover
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.replay import Replayer
    from umm_engine.lab.synth import synthesize
    from umm_engine.lab.terms import Term, terms_effect

    drag = terms_effect([Term("p_mz", "dp_s", -4.0)])
    meas, _ = synthesize([drag.activate(c0=-4.0)], Excitation(duration=30.0), seed=1)
    rp = Replayer(meas)
    model = LabModel.for_measurement(meas)
    with_term = LabModel.for_measurement(meas, effects=(drag.activate(c0=-4.0),))
    rp.run(model)  # warm (compiles on a cold numba cache)
    rp.run(with_term)
    replays, replays_term = [], []
    for _ in range(7):
        t0 = time.perf_counter()
        rp.run(model)
        replays.append(time.perf_counter() - t0)
    for _ in range(3):
        t0 = time.perf_counter()
        rp.run(with_term)
        replays_term.append(time.perf_counter() - t0)
    walls, found = [], None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        found = discover(meas)
        walls.append(time.perf_counter() - t0)
    replay, wall = statistics.median(replays), statistics.median(walls)
    # One more run with Replayer.run timed: where discover's time goes (user-effect replays vs the rest).
    spent = {"user_s": 0.0, "user_records": 0.0, "compiled_s": 0.0, "compiled_records": 0.0}
    run = Replayer.run

    def timed(self, model, *a, **k):
        t0 = time.perf_counter()
        try:
            return run(self, model, *a, **k)
        finally:
            key = "compiled" if model.compiled else "user"
            spent[f"{key}_s"] += time.perf_counter() - t0
            spent[f"{key}_records"] += self.meas.n / meas.n

    Replayer.run = timed
    t0 = time.perf_counter()
    discover(meas)
    once = time.perf_counter() - t0
    Replayer.run = run
    outside = once - spent["user_s"] - spent["compiled_s"]
    figures = {
        "machine": f"{platform.node()} {platform.machine()} cpus={os.cpu_count()}",
        "python": platform.python_version(),
        "record_s": 30.0,
        "replay_30s_ms": replay * 1e3,  # nominal model, free run, x0 estimated from the record
        "replay_30s_user_term_ms": statistics.median(replays_term) * 1e3,  # with the term's user effect
        "discover_30s_wall_s": wall,
        "discover_in_replays": wall / replay,  # measured in this run
        "discover_model_replays": found.replays,  # replays (of the record or its fitting part) discover ran
        # the timed run: user-effect replays (Python path today) in records' worth, and the time outside replays
        "timed_run_wall_s": once,
        "timed_user_replays_records": spent["user_records"],
        "timed_user_replays_s": spent["user_s"],
        "timed_compiled_replays_s": spent["compiled_s"],
        "timed_outside_replays_s": outside,
        # projection, not a measurement: the user-effect replays at 2x a catalog replay (issue 12 item 5's target)
        "discover_in_replays_if_user_2x": (outside + spent["compiled_s"] + 2 * replay * spent["user_records"]) / replay,
        "discover_terms": [str(t) for t in found.terms],
        "discover_explained": found.explained,
    }
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    for key, value in figures.items():
        print(f"{key:26s} {value:.3f}" if isinstance(value, float) else f"{key:26s} {value}")


if __name__ == "__main__":
    main()
