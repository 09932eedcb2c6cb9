"""QP solver figures for controller mpc-c: the real condensed QP of eqs 21-22, recorded tick by tick from closed-loop
moves (stepper slider, sensor noise: realistic warm starts), replayed on each candidate solver, warm and cold.

Run: python benchmarks/bench_qp.py [--repeat N] [--json] [--solvers daqp,proxsuite,osqp,piqp] [--horizons 10,20]
Prints the machine, then per horizon and solver the solve time p50/p99/max (ms, the median over repeats of each
percentile) and the largest |u(0)| departure from DAQP's optimum. Solvers missing from the environment are skipped.
Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import numpy as np

BIG = 1e20  #: the QP's "no bound" (DAQP's convention); the other solvers get +-inf


def _inf(b: np.ndarray) -> np.ndarray:
    return np.where(b >= BIG, np.inf, np.where(b <= -BIG, -np.inf, b))


def _record(Np: int) -> list:
    """The QPs mpc-c solves over a job of moves 0.15 m and 0.35 m (stepper slider, sensor noise), Np steps."""
    from umm_engine.control.presets import get_preset
    from umm_engine.control.schedule import build_schedule
    from umm_engine.live.jobs import Move
    from umm_engine.live.supervisor import Supervisor, SupervisorSettings
    from umm_engine.model.dynamics import Model
    from umm_engine.model.params import table1
    from umm_engine.sim.plant import SimPlant
    from umm_engine.sim.settings import SimSettings, SliderDrive, stepper_velocity

    model = Model(table1())
    pre = dataclasses.replace(get_preset("mpc-c", "ours"), Np=Np, Nc=Np)
    sched = build_schedule("mpc-c", model, pre)
    sup = Supervisor(sched, model, -0.1, SupervisorSettings(qp_budget_s=1.0))
    plant = SimPlant(model, sched.law_at(-0.1)["x_r"], SimSettings(noise_scale=1.0, slider=SliderDrive(mode="stepper")))
    problems: list = []
    sup.qp.recorder = problems.append
    sup.start_job("bench", (Move(0.05, 0.5), Move(-0.3 + 0.005, 0.5), Move(0.05, 0.5)), 0.0)
    k = 0
    while sup.busy and k < 3000:
        meas = plant.measure()
        u = sup.step(k * 0.01, meas)
        plant.step(u, 0, 0, stepper_velocity(u[2], meas[11], model, 0.01, 0.3))
        k += 1
    return problems


def _daqp(problems, warm: bool):
    import daqp

    lam, out, times = None, [], []
    for q in problems:
        sense = np.zeros(len(q.bu), dtype=np.int32)
        kw = {"dual_start": lam} if warm and lam is not None else {}
        t0 = time.perf_counter()
        y, _, flag, info = daqp.solve(q.H, q.f, q.A, q.bu, q.bl, sense, primal_tol=1e-9, **kw)
        times.append(time.perf_counter() - t0)
        lam = np.array(info["lam"]) if flag > 0 else None
        out.append(y[:3] if flag > 0 else np.full(3, np.nan))
    return times, out


def _proxsuite(problems, warm: bool):
    import proxsuite

    n, m = len(problems[0].f), problems[0].A.shape[0]
    qp = proxsuite.proxqp.dense.QP(n, 0, m, True)
    qp.settings.eps_abs = 1e-9
    out, times = [], []
    for i, q in enumerate(problems):
        bl, bu = _inf(q.bl), _inf(q.bu)
        args = (q.H, q.f, None, None, q.A, bl[n:], bu[n:], bl[:n], bu[:n])
        t0 = time.perf_counter()
        if i == 0 or not warm:
            qp = proxsuite.proxqp.dense.QP(n, 0, m, True)
            qp.settings.eps_abs = 1e-9
            qp.init(*args)
        else:
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            qp.update(*args)
        qp.solve()
        times.append(time.perf_counter() - t0)
        out.append(np.array(qp.results.x[:3]))
    return times, out


def _osqp(problems, warm: bool):
    import osqp
    import scipy.sparse as sp

    n = len(problems[0].f)
    out, times = [], []
    solver = None
    for q in problems:
        A = np.vstack([np.eye(n), q.A])
        lo, hi = _inf(q.bl), _inf(q.bu)
        t0 = time.perf_counter()
        if solver is None or not warm:
            solver = osqp.OSQP()
            P = sp.triu(sp.csc_matrix(q.H), format="csc")
            solver.setup(P, q.f, sp.csc_matrix(A), lo, hi, verbose=False, eps_abs=1e-7, eps_rel=1e-7, polishing=True)
        else:
            solver.update(
                Px=sp.triu(sp.csc_matrix(q.H), format="csc").data, q=q.f, Ax=sp.csc_matrix(A).data, l=lo, u=hi
            )
        res = solver.solve()
        times.append(time.perf_counter() - t0)
        out.append(np.array(res.x[:3]) if res.x is not None else np.full(3, np.nan))
    return times, out


def _piqp(problems, warm: bool):
    import piqp

    n = len(problems[0].f)
    out, times = [], []
    solver = None
    for q in problems:
        H, G = np.asfortranarray(q.H), np.asfortranarray(q.A)
        bl, bu = _inf(q.bl), _inf(q.bu)
        args = dict(P=H, c=q.f, G=G, h_l=bl[n:], h_u=bu[n:], x_l=bl[:n], x_u=bu[:n])
        t0 = time.perf_counter()
        if solver is None or not warm:
            solver = piqp.DenseSolver()
            solver.settings.eps_abs = 1e-9
            solver.setup(**args)
        else:
            solver.update(**args)
        solver.solve()
        times.append(time.perf_counter() - t0)
        out.append(np.array(solver.result.x[:3]))
    return times, out


SOLVERS = {"daqp": _daqp, "proxsuite": _proxsuite, "osqp": _osqp, "piqp": _piqp}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="replays per figure (median of each percentile)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--solvers", default=",".join(SOLVERS), help="comma-separated subset of " + ",".join(SOLVERS))
    parser.add_argument("--horizons", default="10,20", help="prediction horizons Np (Nc = Np)")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat = {args.repeat}: must be >= 1")
    unknown = set(args.solvers.split(",")) - set(SOLVERS)
    if unknown:
        parser.error(f"--solvers: unknown {sorted(unknown)}; allowed {list(SOLVERS)}")
    machine = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_1min": os.getloadavg()[0],
    }
    figures: dict[str, object] = {"machine": machine, "horizons": {}}
    for Np in (int(h) for h in args.horizons.split(",")):
        problems = _record(Np)
        ref = _daqp(problems, warm=False)[1]
        rows = {}
        for name in args.solvers.split(","):
            try:
                __import__(name)
            except ImportError:
                continue
            for warm in (True, False):
                per = []
                for _ in range(args.repeat):
                    times, out = SOLVERS[name](problems, warm)
                    per.append(np.asarray(times) * 1e3)
                err = max(float(np.max(np.abs(a - b))) for a, b in zip(out, ref, strict=True))
                rows[f"{name} {'warm' if warm else 'cold'}"] = {
                    "p50_ms": statistics.median(float(np.percentile(t, 50)) for t in per),
                    "p99_ms": statistics.median(float(np.percentile(t, 99)) for t in per),
                    "max_ms": statistics.median(float(np.max(t)) for t in per),
                    "max_du0": err,
                }
        figures["horizons"][str(Np)] = {
            "problems": len(problems),
            "variables": len(problems[0].f),
            "rows": int(problems[0].A.shape[0]),
            "solvers": rows,
        }
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    print(f"machine: {machine}")
    for Np, h in figures["horizons"].items():
        print(f"\nNp = {Np}: {h['problems']} QPs from a closed-loop job, {h['variables']} variables, {h['rows']} rows")
        print(f"  {'solver':<16} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'max |du0|':>10}")
        for k, r in h["solvers"].items():
            print(f"  {k:<16} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['max_ms']:8.3f} {r['max_du0']:10.2e}")


if __name__ == "__main__":
    main()
