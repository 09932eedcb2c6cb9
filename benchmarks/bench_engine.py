"""Engine speed figures: RHS evaluation, controller step, the 10 s paper-4.1 closed loop per controller, and the
pick-place job offline (`live.offline.run_job`, the live tick sequence).

Run: python benchmarks/bench_engine.py [--repeat N] [--json]
Prints medians of repeated runs and the machine. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np


def _median_time(fn, repeat: int, inner: int = 1) -> float:
    fn()  # warm up (compilation, caches)
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        samples.append((time.perf_counter() - t0) / inner)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7, help="repetitions per figure (median reported)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()

    from umm_engine.control.design import make_controller
    from umm_engine.model import kernels as K
    from umm_engine.sim import scenarios
    from umm_engine.sim.settings import SimSettings
    from umm_engine.sim.simulate import run_closed_loop

    sc = scenarios.build("paper-4.1")
    model = sc.nominal_model()
    rng = np.random.default_rng(1)
    x = rng.normal(0, 0.1, 12)
    u = np.zeros(3)
    zeros6, K0 = np.zeros(6), np.zeros((6, 6))
    wm, wv, ddq, dx = np.empty((6, 6)), np.empty((5, 6)), np.empty(6), np.empty(12)
    n_inner = 20000

    import numba

    @numba.njit
    def _loop(n, x, u, zeros6, K0, p, k, wm, wv, ddq, dx):
        for _ in range(n):
            K.derivative(x, u, zeros6, K0, 0, 0.0, p, k, wm, wv, ddq, dx)

    def _rhs_loop(n):
        _loop(n, x, u, zeros6, K0, model.p, model.k, wm, wv, ddq, dx)

    figures: dict[str, object] = {
        "machine": f"{platform.node()} {platform.machine()} {platform.processor() or ''} cpus={os.cpu_count()}",
        "python": platform.python_version(),
    }
    figures["rhs_compiled_ns"] = _median_time(lambda: _rhs_loop(n_inner), args.repeat) / n_inner * 1e9
    figures["rhs_python_api_us"] = _median_time(lambda: model.rhs(0.0, x, u), args.repeat, 2000) * 1e6
    settings = SimSettings(duration=10.0)
    for name in ("open-loop", "mpc-i", "mpc-pi", "lqr-i"):
        ctrl = make_controller(name, model, 0.0)
        ctrl.set_target(-0.15)
        meas = ctrl.law.x_r.copy()
        figures[f"{name}_step_us"] = _median_time(lambda c=ctrl, m=meas: c.step(m), args.repeat, 2000) * 1e6
        wall = _median_time(lambda c=ctrl: run_closed_loop(model, model, c, sc.moves, sc.pulses, settings), args.repeat)
        figures[f"{name}_10s_wall_ms"] = wall * 1e3
        figures[f"{name}_realtime_factor"] = 10.0 / wall
        wall_generic = _median_time(
            lambda c=ctrl: run_closed_loop(model, model, c, sc.moves, sc.pulses, settings, fast=False),
            max(3, args.repeat // 2),
        )
        figures[f"{name}_10s_generic_wall_ms"] = wall_generic * 1e3
    # the pick-place job offline, tick for tick as umm serve runs it (Supervisor + SimPlant, live.offline)
    from umm_engine.control.schedule import build_schedule
    from umm_engine.live.jobs import Move
    from umm_engine.live.offline import run_job

    job = scenarios.build("pick-place")
    moves = tuple(Move(*m) for m in job.job)
    for name in ("mpc-pi", "lqr-i"):
        sched = build_schedule(name, model, "ours")
        run = run_job(model, model, sched, moves, settings, pulses=job.pulses)
        wall = _median_time(lambda s=sched: run_job(model, model, s, moves, settings, pulses=job.pulses), args.repeat)
        figures[f"{name}_pick_place_job_s"] = float(run.t[-1])
        figures[f"{name}_pick_place_job_wall_ms"] = wall * 1e3
        figures[f"{name}_pick_place_job_tick_us"] = wall / len(run.t) * 1e6
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    for key, value in figures.items():
        print(f"{key:32s} {value:.3f}" if isinstance(value, float) else f"{key:32s} {value}")


if __name__ == "__main__":
    main()
