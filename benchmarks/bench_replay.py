"""Replay speed of a user effect against the equivalent catalog effect (issue 12: at most 2x), and its compile time.

A 30 s, 100 Hz record (synthesised with pendulum_coulomb_friction hidden) is replayed with the catalog effect
`pendulum_coulomb_friction` and with the same physics written by hand as a user effect in the documented style
(`F = np.zeros(6); F[3] = p["torque"] * np.tanh(x[7] / 0.01) ...`), compiled into the replay kernels; also on
the Python path once, for scale. Both free runs from one held x0 (the fitting case), and with x0 estimated.
The compile time is the one-off cost of a new user effect in a process whose kernels are loaded.

Run: python benchmarks/bench_replay.py [--repeat N] [--json]
Prints medians and the machine. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def _median(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15, help="replays per figure (median reported)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()

    import numpy as np

    from umm_engine.lab.catalog import CATALOG, ActiveEffect, LabModel, custom_effect
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.replay import Replayer
    from umm_engine.lab.synth import synthesize

    meas, _ = synthesize(
        [ActiveEffect("pendulum_coulomb_friction", {"torque": 0.01})], Excitation(duration=30.0), seed=1
    )
    rp = Replayer(meas)
    base = LabModel.for_measurement(meas)
    catalog = base.with_effect("pendulum_coulomb_friction", torque=0.01)
    x0 = rp.initial_state(catalog)
    rp.run(catalog)  # loads (or, on a cold cache, compiles) the kernels

    @custom_effect(params=CATALOG["pendulum_coulomb_friction"].params)
    def user_friction(t, x, u, p):
        F = np.zeros(6)
        F[3] = p["torque"] * np.tanh(x[7] / 0.01)
        F[4] = p["torque"] * np.tanh(x[9] / 0.01)
        return F

    t0 = time.perf_counter()
    user = base.with_effect(user_friction, torque=0.01)
    compiled = user.compiled  # compiles the effect and its cfunc, checks them at the probe states
    compile_s = time.perf_counter() - t0
    rep = rp.run(user, x0=x0)
    diff = float(np.abs(rep.x - rp.run(catalog, x0=x0).x).max())

    figures = {
        "machine": f"{platform.node()} {platform.machine()} cpus={os.cpu_count()}",
        "python": platform.python_version(),
        "record_s": 30.0,
        "samples": meas.n,
        "user_effect_compiled": compiled and rep.compiled,
        "user_effect_compile_s": compile_s,
        "catalog_replay_s": _median(lambda: rp.run(catalog, x0=x0), args.repeat),
        "user_replay_s": _median(lambda: rp.run(user, x0=x0), args.repeat),
        "catalog_replay_x0_fit_s": _median(lambda: rp.run(catalog), max(args.repeat // 3, 1)),
        "user_replay_x0_fit_s": _median(lambda: rp.run(user), max(args.repeat // 3, 1)),
        "python_path_replay_s": _median(lambda: rp.run(user, x0=x0, compiled=False), 1),
        "max_state_difference_user_vs_catalog": diff,
    }
    figures["ratio_user_to_catalog"] = figures["user_replay_s"] / figures["catalog_replay_s"]
    figures["ratio_user_to_catalog_x0_fit"] = figures["user_replay_x0_fit_s"] / figures["catalog_replay_x0_fit_s"]
    figures["ratio_python_path_to_catalog"] = figures["python_path_replay_s"] / figures["catalog_replay_s"]
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    print(f"machine {figures['machine']}, python {figures['python']}, {meas.n} samples (30 s at 100 Hz)")
    print(f"user effect compiled: {figures['user_effect_compiled']}, one-off compile {compile_s:.3f} s")
    print(
        f"replay, x0 held:      catalog {figures['catalog_replay_s'] * 1e3:.1f} ms, user "
        f"{figures['user_replay_s'] * 1e3:.1f} ms, ratio {figures['ratio_user_to_catalog']:.2f}"
    )
    print(
        f"replay, x0 estimated: catalog {figures['catalog_replay_x0_fit_s'] * 1e3:.1f} ms, user "
        f"{figures['user_replay_x0_fit_s'] * 1e3:.1f} ms, ratio {figures['ratio_user_to_catalog_x0_fit']:.2f}"
    )
    print(
        f"Python path (one run): {figures['python_path_replay_s']:.2f} s, "
        f"{figures['ratio_python_path_to_catalog']:.0f}x the catalog; max |x_user - x_catalog| = {diff:.1e}"
    )


if __name__ == "__main__":
    main()
