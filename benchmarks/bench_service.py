"""Service speed: REST latency of GET /state and POST /jobs at a bounded open-loop load while telemetry streams.

A real `umm serve` runs in a subprocess (free loopback port, temp data dir, UMM_TOKEN). For each measurement
window (`--duration` s): one process holds `--clients` WebSocket telemetry clients (/telemetry?rate=100) counting
frames; another sends an open-loop, paced `--rate` requests/s (89 % GET /state, 10 % POST /jobs with one small
move, 1 % POST /stop so the job queue stays short), timing each request with time.perf_counter. The loop's tick
and deadline-miss counters are read from GET /status before and after the window.
Target (issue 4): p99 < 20 ms, deadline misses < 0.1 %.

Run: python benchmarks/bench_service.py [--duration S] [--repeat N] [--rate R] [--clients C] [--json]
Prints the machine, each run and the median of the per-run figures. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import random
import secrets
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 90.0
REQUEST_TIMEOUT_S = 10.0
MAX_IN_FLIGHT = 200  #: open-loop requests outstanding at once; beyond it a request is counted as not sent
TELEMETRY_HZ = 100
TARGET_P99_MS = 20.0
TARGET_MISS_RATIO = 1e-3
ENDPOINTS = ("GET /state", "POST /jobs", "POST /stop")


# --------------------------------------------------------------------------------------------- the server
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`umm serve` in a subprocess, as users start it (the few lines of tests/procs.py's LiveServer); with
    `console` its browser console on a free port too (`console_url` once it answers). Shared by the benchmarks."""

    def __init__(self, root: Path, console: bool = False, extra: tuple[str, ...] = ()) -> None:
        self.extra = extra  #: more `umm serve` options (e.g. --controller mpc-c --slider stepper)
        self.token = secrets.token_urlsafe(16)
        self.port = _free_port()
        self.console_port = _free_port() if console else 0
        self.console_url: str | None = None
        self.url = f"http://127.0.0.1:{self.port}"
        self.api = f"{self.url}/api/v1"
        self.headers = {"Authorization": f"Bearer {self.token}"}
        self.data_dir = root / "data"
        self.log = root / f"serve-{self.port}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        exe = shutil.which("umm", path=str(Path(sys.executable).parent))
        cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
        env = {**os.environ, "UMM_TOKEN": self.token}
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [
                    *cmd,
                    "serve",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(self.port),
                    "--console-port",
                    str(self.console_port),
                    "--data-dir",
                    str(self.data_dir),
                    *self.extra,
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=REPO,
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"umm serve exited with {self.proc.returncode}: {self.log.read_text()[-3000:]}")
            try:
                r = httpx.get(f"{self.api}/status", timeout=1.0, trust_env=False)
                if r.status_code == 200 and (not self.console_port or r.json().get("console_url")):
                    self.console_url = r.json().get("console_url")
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"umm serve did not answer within {START_TIMEOUT_S} s: {self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 10 s."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10.0)


# --------------------------------------------------------------------------------------------- children
def _wait_start(start_at: Any, limit_s: float = 120.0) -> float:
    """The window's start (time.monotonic, shared by all processes on Linux), once the parent has set it."""
    deadline = time.monotonic() + limit_s
    while start_at.value == 0.0:
        if time.monotonic() > deadline:
            raise TimeoutError("the parent never started the window")
        time.sleep(0.005)
    return float(start_at.value)


def telemetry_main(url: str, clients: int, duration: float, ready: Any, start_at: Any, out: Any) -> None:
    """Child process: `clients` WebSocket clients in one asyncio loop; frames (and server-skipped samples) counted
    per client within the window."""
    from websockets.asyncio.client import connect

    async def client(i: int, started: asyncio.Event, counts: list[dict[str, Any]]) -> None:
        c = counts[i]
        try:
            async with connect(
                url, open_timeout=10, close_timeout=2, proxy=None, max_queue=None, compression=None, ping_interval=None
            ) as ws:
                json.loads(await asyncio.wait_for(ws.recv(), 10.0))  # the header: signal names, rate
                c["connected"] = True
                started.set()
                while True:
                    msg = await asyncio.wait_for(ws.recv(), 5.0)
                    now = time.monotonic()
                    t0 = start_at.value
                    if t0 == 0.0 or now < t0:
                        continue
                    if now > t0 + duration:
                        return
                    c["frames"] += 1
                    c["skipped"] += int(json.loads(msg).get("skipped", 0))
        except Exception as exc:  # counted, reported; the benchmark goes on
            c["error"] = f"{type(exc).__name__}: {exc}"[:200]

    async def run() -> list[dict[str, Any]]:
        counts = [{"frames": 0, "skipped": 0, "connected": False, "error": None} for _ in range(clients)]
        events = [asyncio.Event() for _ in range(clients)]
        tasks = [asyncio.create_task(client(i, events[i], counts)) for i in range(clients)]
        with_timeout = [asyncio.wait_for(e.wait(), 15.0) for e in events]
        await asyncio.gather(*with_timeout, return_exceptions=True)
        ready.set()
        await asyncio.wait(tasks, timeout=duration + 150.0)
        for t in tasks:
            t.cancel()
        return counts

    out.put(("telemetry", asyncio.run(run())))


def load_main(
    api: str, token: str, rate: float, duration: float, seed: int, ready: Any, start_at: Any, out: Any
) -> None:
    """Child process: open-loop paced requests (the schedule never waits for answers); per request its endpoint,
    status (or exception name), latency from send to answer, and how late it was sent."""
    rng = random.Random(seed)
    headers = {"Authorization": f"Bearer {token}"}

    async def one(client: httpx.AsyncClient, kind: str, lag: float, rows: list) -> None:
        t0 = time.perf_counter()
        try:
            if kind == "GET /state":
                r = await client.get("/state")
            elif kind == "POST /jobs":
                r = await client.post(
                    "/jobs", headers=headers, json={"moves": [{"p_s_target": rng.uniform(-0.2, 0.2), "dwell_s": 0}]}
                )
            else:
                r = await client.post("/stop", headers=headers)
            status: int | str = r.status_code
        except httpx.HTTPError as exc:
            status = type(exc).__name__
        rows.append((kind, status, time.perf_counter() - t0, lag))

    async def run() -> dict[str, Any]:
        limits = httpx.Limits(max_connections=MAX_IN_FLIGHT, max_keepalive_connections=MAX_IN_FLIGHT)
        rows: list[tuple[str, int | str, float, float]] = []
        not_sent = 0
        async with httpx.AsyncClient(base_url=api, timeout=REQUEST_TIMEOUT_S, limits=limits, trust_env=False) as client:
            for _ in range(3):  # open the keep-alive connection outside the window
                await client.get("/signals")
            ready.set()
            t0 = _wait_start(start_at)
            n = round(rate * duration)
            pending: set[asyncio.Task] = set()
            for i in range(n):
                due = t0 + i / rate
                delay = due - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                if len(pending) >= MAX_IN_FLIGHT:
                    not_sent += 1
                    continue
                kind = "POST /stop" if i % 100 == 99 else ("POST /jobs" if i % 10 == 4 else "GET /state")
                task = asyncio.create_task(one(client, kind, time.monotonic() - due, rows))
                pending.add(task)
                task.add_done_callback(pending.discard)
            sent_until = time.monotonic()
            if pending:
                await asyncio.wait(pending, timeout=REQUEST_TIMEOUT_S + 5.0)
        return {"rows": rows, "not_sent": not_sent, "send_span_s": sent_until - t0, "scheduled": n}

    out.put(("load", asyncio.run(run())))


# --------------------------------------------------------------------------------------------- one window
def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _status(srv: Server) -> dict[str, Any]:
    r = httpx.get(f"{srv.api}/status", timeout=REQUEST_TIMEOUT_S, trust_env=False)
    r.raise_for_status()
    return r.json()


def measure(srv: Server, duration: float, rate: float, clients: int, seed: int) -> dict[str, Any]:
    """One window: telemetry and load children started, synchronised, joined; the figures of that window."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    start_at = ctx.Value("d", 0.0)
    tel_ready, load_ready = ctx.Event(), ctx.Event()
    ws_url = f"ws://127.0.0.1:{srv.port}/api/v1/telemetry?rate={TELEMETRY_HZ}"
    children = [
        ctx.Process(
            target=telemetry_main,
            args=(ws_url, clients, duration, tel_ready, start_at, out),
            name="bench-telemetry",
            daemon=True,
        ),
        ctx.Process(
            target=load_main,
            args=(srv.api, srv.token, rate, duration, seed, load_ready, start_at, out),
            name="bench-load",
            daemon=True,
        ),
    ]
    results: dict[str, Any] = {}
    try:
        for p in children:
            p.start()
        deadline = time.monotonic() + 60.0
        while not (tel_ready.is_set() and load_ready.is_set()):
            dead = [f"{p.name} (exit code {p.exitcode})" for p in children if p.exitcode is not None]
            if dead or time.monotonic() > deadline:
                raise RuntimeError(f"the telemetry or load process did not get ready within 60 s: {dead or 'hung'}")
            time.sleep(0.05)
        time.sleep(0.5)  # let the clients settle into streaming
        before = _status(srv)
        t_start = time.monotonic()
        start_at.value = t_start
        time.sleep(max(0.0, t_start + duration - time.monotonic()))
        after = _status(srv)
        window_s = time.monotonic() - t_start
        for _ in children:
            kind, payload = out.get(timeout=duration + REQUEST_TIMEOUT_S + 60.0)
            results[kind] = payload
    finally:
        for p in children:
            p.join(10.0)
            if p.is_alive():
                p.terminate()
                p.join(5.0)
    return _figures(results["load"], results["telemetry"], before, after, window_s, duration)


def _figures(
    load: dict, telemetry: list[dict], before: dict, after: dict, window_s: float, duration: float
) -> dict[str, Any]:
    rows = load["rows"]
    endpoints: dict[str, dict[str, Any]] = {}
    for ep in ENDPOINTS:
        lat = [r[2] * 1e3 for r in rows if r[0] == ep]
        ok = [r[2] * 1e3 for r in rows if r[0] == ep and isinstance(r[1], int) and r[1] < 400]
        endpoints[ep] = {
            "n": len(lat),
            "p50_ms": _pct(lat, 50),
            "p99_ms": _pct(lat, 99),
            "max_ms": max(lat) if lat else None,
            "ok_p99_ms": _pct(ok, 99),
        }
    failed = Counter(f"{r[0]} {r[1]}" for r in rows if not (isinstance(r[1], int) and 200 <= r[1] < 300))
    errors = dict(sorted(failed.items()))
    lags = [r[3] * 1e3 for r in rows]
    frames = [c["frames"] / duration for c in telemetry]
    lb, la = before["loop"], after["loop"]
    ticks = la["ticks"] - lb["ticks"]
    misses = la["deadline_misses"] - lb["deadline_misses"]
    return {
        "window_s": window_s,
        "requests": len(rows),
        "achieved_rate_rps": len(rows) / load["send_span_s"] if load["send_span_s"] > 0 else None,
        "not_sent": load["not_sent"],
        "send_lag_p99_ms": _pct(lags, 99),
        "send_lag_max_ms": max(lags) if lags else None,
        "endpoints": endpoints,
        "errors": errors,
        "telemetry": {
            "clients": len(telemetry),
            "connected": sum(bool(c["connected"]) for c in telemetry),
            "frames_per_s_min": min(frames) if frames else None,
            "frames_per_s_median": statistics.median(frames) if frames else None,
            "skipped_samples_total": sum(c["skipped"] for c in telemetry),
            "client_errors": [c["error"] for c in telemetry if c["error"]],
        },
        "loop": {
            "ticks": ticks,
            "deadline_misses": misses,
            "miss_ratio": misses / ticks if ticks else None,
            "skipped_ticks": la["skipped_ticks"] - lb["skipped_ticks"],
            "step_us_p50": la["step_us"]["p50"],
            "step_us_p99": la["step_us"]["p99"],
            "wake_late_us_p99": la["wake_late_us"]["p99"],
            "stats_window_ticks": la["window_ticks"],
        },
    }


# --------------------------------------------------------------------------------------------- summary
def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, float]:
    flat: dict[str, float] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k != "errors":
            flat.update(_flatten(v, key + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            flat[key] = float(v)
    return flat


def _unflatten(flat: dict[str, float]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, v in flat.items():
        node = out
        *parents, last = key.split(".")  # no figure name nor endpoint ("GET /state") has a dot
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    return out


def median_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The median over runs of every numeric figure; errors summed over runs."""
    flats = [_flatten(r) for r in runs]
    keys = [k for k in flats[0] if all(k in f for f in flats)]
    med = _unflatten({k: statistics.median(f[k] for f in flats) for k in keys})
    total: Counter = Counter()
    for r in runs:
        total.update(r["errors"])
    med["errors_total_over_runs"] = dict(sorted(total.items()))
    return med


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "loadavg_1m_at_start": round(os.getloadavg()[0], 2),
    }


def _fmt(v: Any, digits: int = 2) -> str:
    return "-" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))


def report(fig: dict[str, Any], title: str) -> str:
    lines = [title]
    for ep, e in fig["endpoints"].items():
        lines.append(
            f"  {ep:11s} n={_fmt(e['n'], 0):>5s}  p50 {_fmt(e['p50_ms'])} ms  p99 {_fmt(e['p99_ms'])} ms  "
            f"max {_fmt(e['max_ms'])} ms"
        )
    lines.append(
        f"  achieved rate {_fmt(fig['achieved_rate_rps'], 1)} req/s  ({_fmt(fig['requests'], 0)} requests, "
        f"{_fmt(fig['not_sent'], 0)} not sent; send lag p99 {_fmt(fig['send_lag_p99_ms'])} ms, "
        f"max {_fmt(fig['send_lag_max_ms'])} ms)"
    )
    errs = fig.get("errors_total_over_runs", fig.get("errors"))
    lines.append(f"  non-2xx / errors by status: {errs or 'none'}")
    t = fig["telemetry"]
    lines.append(
        f"  telemetry {_fmt(t['connected'], 0)}/{_fmt(t['clients'], 0)} clients: frames/s min "
        f"{_fmt(t['frames_per_s_min'], 1)}, median {_fmt(t['frames_per_s_median'], 1)}; samples skipped by "
        f"the server {_fmt(t['skipped_samples_total'], 0)}"
        + (f"; errors {t['client_errors']}" if t.get("client_errors") else "")
    )
    lp = fig["loop"]
    lines.append(
        f"  loop: {_fmt(lp['ticks'], 0)} ticks, {_fmt(lp['deadline_misses'], 0)} deadline misses "
        f"(ratio {_fmt(lp['miss_ratio'] * 100 if lp['miss_ratio'] is not None else None, 3)} %), "
        f"{_fmt(lp['skipped_ticks'], 0)} skipped; step_us p50 {_fmt(lp['step_us_p50'], 1)}, "
        f"p99 {_fmt(lp['step_us_p99'], 1)} (last {_fmt(lp['stats_window_ticks'], 0)} ticks); "
        f"wake late p99 {_fmt(lp['wake_late_us_p99'], 0)} us"
    )
    return "\n".join(lines)


def verdict(fig: dict[str, Any]) -> dict[str, Any]:
    p99 = {ep: fig["endpoints"][ep]["p99_ms"] for ep in ("GET /state", "POST /jobs")}
    ratio = fig["loop"]["miss_ratio"]
    return {
        "p99_below_20ms": all(v is not None and v < TARGET_P99_MS for v in p99.values()),
        "misses_below_0.1pct": ratio is not None and ratio < TARGET_MISS_RATIO,
    }


def _warm_up(srv: Server) -> None:
    """A few requests of each kind before the first window (first-call costs stay out of the figures)."""
    with httpx.Client(base_url=srv.api, headers=srv.headers, timeout=REQUEST_TIMEOUT_S, trust_env=False) as c:
        for i in range(20):
            c.get("/state")
            if i % 5 == 0:
                c.post("/jobs", json={"moves": [{"p_s_target": 0.01 * (i % 3), "dwell_s": 0}]})
        c.post("/stop")
    time.sleep(1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per measurement window (default 30)")
    parser.add_argument("--repeat", type=int, default=3, help="measurement windows (median reported; default 3)")
    parser.add_argument("--rate", type=float, default=100.0, help="REST requests per second, open loop (default 100)")
    parser.add_argument("--clients", type=int, default=10, help="telemetry WebSocket clients (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the job targets")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    parser.add_argument(
        "--serve", default="", help="more `umm serve` options, one string (e.g. '--controller mpc-c --slider stepper')"
    )
    args = parser.parse_args()
    if not (0 < args.duration <= 600 and 1 <= args.repeat <= 20 and 0 < args.rate <= 1000 and 0 <= args.clients <= 100):
        parser.error("bounds: 0 < duration <= 600, 1 <= repeat <= 20, 0 < rate <= 1000, 0 <= clients <= 100")

    host = machine()  # before our own processes load the machine
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        srv = Server(Path(tmp), extra=tuple(args.serve.split()))
        try:
            srv.start()
            _warm_up(srv)
            runs = []
            for i in range(args.repeat):
                runs.append(measure(srv, args.duration, args.rate, args.clients, args.seed + i))
                httpx.post(f"{srv.api}/stop", headers=srv.headers, timeout=REQUEST_TIMEOUT_S, trust_env=False)
                if not args.json:
                    print(report(runs[-1], f"run {i + 1}/{args.repeat} ({runs[-1]['window_s']:.1f} s)"), flush=True)
        finally:
            srv.stop()
    med = median_of(runs)
    result = {
        "machine": host,
        "config": {
            "duration_s": args.duration,
            "repeat": args.repeat,
            "rate_rps": args.rate,
            "telemetry_clients": args.clients,
            "telemetry_hz": TELEMETRY_HZ,
            "mix": {"GET /state": 0.89, "POST /jobs": 0.10, "POST /stop": 0.01},
            "serve": args.serve,
        },
        "median": med,
        "targets": {"p99_ms": TARGET_P99_MS, "miss_ratio": TARGET_MISS_RATIO, **verdict(med)},
        "runs": runs,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    m = result["machine"]
    print(
        f"machine: {m['platform']} ({m['processor'] or m['machine']}), {m['cpus']} CPUs, python {m['python']}, "
        f"load average {m['loadavg_1m_at_start']} at start"
    )
    print(
        report(
            med,
            f"median of {args.repeat} runs of {args.duration:g} s at {args.rate:g} req/s, "
            f"{args.clients} telemetry clients at {TELEMETRY_HZ} Hz",
        )
    )
    v = result["targets"]
    print(
        f"  targets: p99 < {TARGET_P99_MS:g} ms: {'met' if v['p99_below_20ms'] else 'NOT met'}; "
        f"deadline misses < {TARGET_MISS_RATIO * 100:g} %: {'met' if v['misses_below_0.1pct'] else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
