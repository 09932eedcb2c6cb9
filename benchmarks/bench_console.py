"""Console speed: the engine loop's deadline misses with N console clients connected, and the console's update
rate as a client receives it.

A real `umm serve --console-port P` runs in a subprocess (free loopback ports, temp data dir, UMM_TOKEN). For
each measurement window (`--duration` s) one child process holds `--clients` viser clients: each opens the
console's WebSocket as the browser does (subprotocol viser-v<version>), sends the camera message a browser
sends first (so the console builds its per-browser controls), then decodes every frame it receives (zstd +
msgpack, viser's wire format) and counts, per client: frames carrying a platform pose (the 3D scene), frames
carrying plot data, bytes, and the frame age (receive time - the server's send stamp; both are CLOCK_MONOTONIC).
Meanwhile a pick-and-place job runs whenever the rig is idle (REST, the token), so the scene and the plots
move. The loop's tick and deadline-miss counters are read from GET /status before and after the window.
`--browsers B` adds B headless Chromium viewers (Debian's /usr/bin/chromium via Playwright) on the same machine.
Target (issue 5): deadline misses < 0.1 % with 10 clients.

Run: python benchmarks/bench_console.py [--duration S] [--repeat N] [--clients C] [--browsers B] [--json]
Prints the machine, each run and the median of the per-run figures. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from bench_service import Server

TARGET_MISS_RATIO = 1e-3
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]


# --------------------------------------------------------------------------------------------- children
def _decode(frame: bytes) -> tuple[list[dict], float]:
    """One viser frame: (messages, the server's send stamp). Layout: sizes, zstd(msgpack), binary buffers."""
    import msgspec
    import zstandard

    raw_size = int.from_bytes(frame[0:8], "little")
    comp_size = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + comp_size], max_output_size=raw_size)
    doc = msgspec.msgpack.decode(inner)
    return doc["messages"], float(doc["timestampSec"])


def _camera_message() -> bytes:
    import msgspec

    return msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage",
            "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [1.0, 0.5, 1.5],
            "fov": 0.9,
            "near": 0.01,
            "far": 100.0,
            "image_height": 900,
            "image_width": 1400,
            "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 1.0, 0.0],
        }
    )


def clients_main(url: str, clients: int, duration: float, ready: Any, start_at: Any, out: Any) -> None:
    """Child process: `clients` viser protocol clients in one asyncio loop, counting what each receives."""
    import viser
    from websockets.asyncio.client import connect

    async def client(i: int, counts: list[dict[str, Any]], started: asyncio.Event) -> None:
        c = counts[i]
        try:
            async with connect(
                url,
                subprotocols=[f"viser-v{viser.__version__}"],
                open_timeout=10,
                close_timeout=2,
                max_size=None,
                max_queue=None,
                compression=None,
                ping_interval=None,
                proxy=None,
            ) as ws:
                await ws.send(_camera_message())
                c["connected"] = True
                started.set()
                while True:
                    frame = await asyncio.wait_for(ws.recv(), 10.0)
                    now = time.monotonic()
                    t0 = start_at.value
                    if t0 == 0.0 or now < t0:
                        continue
                    if now > t0 + duration:
                        return
                    msgs, stamp = _decode(frame)
                    c["bytes"] += len(frame)
                    c["frames"] += 1
                    c["age_ms"].append(1e3 * (time.perf_counter() - stamp))
                    if any(m.get("name") == "/platform" for m in msgs):
                        c["pose_frames"] += 1
                    if any(m.get("type") == "GuiUpdateMessage" and "data" in m.get("updates", {}) for m in msgs):
                        c["plot_frames"] += 1
        except Exception as exc:  # counted, not raised: one failing client must not hide the others' figures
            c["error"] = f"{type(exc).__name__}: {exc}"

    async def run() -> list[dict[str, Any]]:
        counts = [
            {
                "connected": False,
                "frames": 0,
                "pose_frames": 0,
                "plot_frames": 0,
                "bytes": 0,
                "age_ms": [],
                "error": None,
            }
            for _ in range(clients)
        ]
        events = [asyncio.Event() for _ in range(clients)]
        tasks = [asyncio.create_task(client(i, counts, events[i])) for i in range(clients)]
        await asyncio.wait_for(asyncio.gather(*(e.wait() for e in events)), 60.0)
        ready.set()
        await asyncio.gather(*tasks)
        return counts

    counts = asyncio.run(run())
    out.put(
        (
            "clients",
            [
                {
                    **c,
                    "age_ms": [
                        float(np.percentile(c["age_ms"], 50)) if c["age_ms"] else None,
                        float(np.percentile(c["age_ms"], 99)) if c["age_ms"] else None,
                    ],
                }
                for c in counts
            ],
        )
    )


def browsers_main(url: str, browsers: int, duration: float, ready: Any, start_at: Any, out: Any) -> None:
    """Child process: `browsers` headless Chromium pages on the console (the real renderer's load)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
        pages = []
        for _ in range(browsers):
            page = b.new_context(viewport={"width": 1400, "height": 900}).new_page()
            page.goto(url)
            page.get_by_role("button", name="Take control", exact=True).wait_for(timeout=60_000)
            pages.append(page)
        ready.set()
        while start_at.value == 0.0:
            time.sleep(0.01)
        time.sleep(max(0.0, start_at.value + duration - time.monotonic()))
        b.close()
    out.put(("browsers", browsers))


def jobs_main(api: str, token: str, duration: float, ready: Any, start_at: Any, out: Any) -> None:
    """Child process: keep the rig busy (a two-move pick-and-place whenever it is idle), 4 status polls a second."""
    headers = {"Authorization": f"Bearer {token}"}
    jobs = 0
    with httpx.Client(base_url=api, headers=headers, timeout=10.0, trust_env=False) as c:
        ready.set()
        while start_at.value == 0.0:
            time.sleep(0.01)
        end = start_at.value + duration
        while time.monotonic() < end:
            st = c.get("/status").json()
            if st["job"] is None and not st["queued_jobs"]:
                r = c.post(
                    "/jobs",
                    json={
                        "name": "bench",
                        "moves": [{"p_s_target": 0.2, "dwell_s": 0.3}, {"p_s_target": -0.15, "dwell_s": 0.3}],
                    },
                )
                jobs += r.status_code == 201
            time.sleep(0.25)
    out.put(("jobs", jobs))


# --------------------------------------------------------------------------------------------- parent
def _status(srv: Server) -> dict[str, Any]:
    r = httpx.get(f"{srv.api}/status", timeout=10.0, trust_env=False)
    r.raise_for_status()
    return r.json()


def measure(srv: Server, duration: float, clients: int, browsers: int) -> dict[str, Any]:
    """One window: the children started, synchronised, joined; the figures of that window."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    start_at = ctx.Value("d", 0.0)
    ws_url = srv.console_url.replace("http://", "ws://")
    plan = [
        ("bench-clients", clients_main, (ws_url, clients, duration)),
        ("bench-jobs", jobs_main, (srv.api, srv.token, duration)),
    ]
    if browsers:
        plan.append(("bench-browsers", browsers_main, (srv.console_url, browsers, duration)))
    readies = [ctx.Event() for _ in plan]
    children = [
        ctx.Process(target=f, args=(*a, ev, start_at, out), name=n, daemon=True)
        for (n, f, a), ev in zip(plan, readies, strict=True)
    ]
    results: dict[str, Any] = {}
    try:
        for p in children:
            p.start()
        deadline = time.monotonic() + 120.0
        while not all(e.is_set() for e in readies):
            dead = [f"{p.name} (exit code {p.exitcode})" for p in children if p.exitcode is not None]
            if dead or time.monotonic() > deadline:
                raise RuntimeError(f"a child did not get ready within 120 s: {dead or 'hung'}")
            time.sleep(0.05)
        time.sleep(2.0)  # per-browser controls built, streaming steady
        before = _status(srv)
        t_start = time.monotonic()
        start_at.value = t_start
        time.sleep(max(0.0, t_start + duration - time.monotonic()))
        after = _status(srv)
        window_s = time.monotonic() - t_start
        for _ in children:
            kind, payload = out.get(timeout=duration + 120.0)
            results[kind] = payload
    finally:
        for p in children:
            p.join(15.0)
            if p.is_alive():
                p.terminate()
                p.join(5.0)
    return _figures(results["clients"], results["jobs"], before, after, window_s, duration, browsers)


def _figures(
    counts: list[dict], jobs: int, before: dict, after: dict, window_s: float, duration: float, browsers: int
) -> dict[str, Any]:
    ok = [c for c in counts if c["connected"] and not c["error"]]

    def per_s(key: str) -> list[float]:
        return [c[key] / duration for c in ok]

    lb, la = before["loop"], after["loop"]
    ticks = la["ticks"] - lb["ticks"]
    misses = la["deadline_misses"] - lb["deadline_misses"]
    ages50 = [c["age_ms"][0] for c in ok if c["age_ms"][0] is not None]
    ages99 = [c["age_ms"][1] for c in ok if c["age_ms"][1] is not None]
    return {
        "window_s": round(window_s, 3),
        "jobs_started": jobs,
        "browsers": browsers,
        "clients": {
            "n": len(counts),
            "ok": len(ok),
            "errors": [c["error"] for c in counts if c["error"]],
            "pose_hz_min": min(per_s("pose_frames"), default=None),
            "pose_hz_median": statistics.median(per_s("pose_frames")) if ok else None,
            "plot_hz_min": min(per_s("plot_frames"), default=None),
            "plot_hz_median": statistics.median(per_s("plot_frames")) if ok else None,
            "frames_per_s_median": statistics.median(per_s("frames")) if ok else None,
            "kB_per_s_median": statistics.median(per_s("bytes")) / 1e3 if ok else None,
            "frame_age_ms_p50_median": statistics.median(ages50) if ages50 else None,
            "frame_age_ms_p99_max": max(ages99) if ages99 else None,
        },
        "loop": {
            "ticks": ticks,
            "deadline_misses": misses,
            "miss_ratio": misses / ticks if ticks else None,
            "skipped_ticks": la["skipped_ticks"] - lb["skipped_ticks"],
            "step_us_p99": la["step_us"]["p99"],
            "wake_late_us_p99": la["wake_late_us"]["p99"],
            "wake_late_us_max": la["wake_late_us"]["max"],
            "stats_window_ticks": la["window_ticks"],
            "scheduling": la["scheduling"],
        },
    }


def median_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    def med(path: tuple[str, str]) -> float | None:
        vals = [r[path[0]][path[1]] for r in runs if r[path[0]][path[1]] is not None]
        return statistics.median(vals) if vals else None

    keys = [
        ("clients", k)
        for k in (
            "pose_hz_min",
            "pose_hz_median",
            "plot_hz_min",
            "plot_hz_median",
            "frames_per_s_median",
            "kB_per_s_median",
            "frame_age_ms_p50_median",
            "frame_age_ms_p99_max",
        )
    ]
    keys += [
        ("loop", k)
        for k in (
            "ticks",
            "deadline_misses",
            "miss_ratio",
            "skipped_ticks",
            "step_us_p99",
            "wake_late_us_p99",
            "wake_late_us_max",
        )
    ]
    out: dict[str, Any] = {"clients": {}, "loop": {}}
    for k in keys:
        out[k[0]][k[1]] = med(k)
    out["loop"]["deadline_misses_total_over_runs"] = sum(r["loop"]["deadline_misses"] for r in runs)
    out["loop"]["ticks_total_over_runs"] = sum(r["loop"]["ticks"] for r in runs)
    return out


def _fmt(v: Any, digits: int = 2) -> str:
    return "-" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))


def report(fig: dict[str, Any], title: str) -> str:
    c, lp = fig["clients"], fig["loop"]
    lines = [title]
    if "n" in c:
        lines.append(
            f"  clients {c['ok']}/{c['n']} streaming"
            + (f" (errors: {c['errors']})" if c["errors"] else "")
            + (f", plus {fig['browsers']} Chromium viewer(s)" if fig.get("browsers") else "")
            + f"; {fig['jobs_started']} jobs started during the window"
        )
    lines.append(
        f"  received per client: scene poses {_fmt(c['pose_hz_median'], 1)} Hz "
        f"(min {_fmt(c['pose_hz_min'], 1)}), plot frames {_fmt(c['plot_hz_median'], 1)} Hz "
        f"(min {_fmt(c['plot_hz_min'], 1)}), {_fmt(c['frames_per_s_median'], 1)} frames/s, "
        f"{_fmt(c['kB_per_s_median'], 0)} kB/s; frame age p50 {_fmt(c['frame_age_ms_p50_median'])} ms, "
        f"p99 (worst client) {_fmt(c['frame_age_ms_p99_max'])} ms"
    )
    ratio = lp["miss_ratio"]
    lines.append(
        f"  loop: {_fmt(lp['ticks'], 0)} ticks, {_fmt(lp['deadline_misses'], 0)} deadline misses (ratio "
        f"{_fmt(ratio * 100 if ratio is not None else None, 3)} %), {_fmt(lp['skipped_ticks'], 0)} skipped; "
        f"step p99 {_fmt(lp['step_us_p99'], 0)} us, wake late p99 {_fmt(lp['wake_late_us_p99'], 0)} us, "
        f"max {_fmt(lp['wake_late_us_max'], 0)} us"
    )
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "loadavg_1m_at_start": round(os.getloadavg()[0], 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per measurement window (default 30)")
    parser.add_argument("--repeat", type=int, default=3, help="measurement windows (median reported; default 3)")
    parser.add_argument("--clients", type=int, default=10, help="console clients (default 10)")
    parser.add_argument("--browsers", type=int, default=0, help="extra headless Chromium viewers (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args()
    if not (
        0 < args.duration <= 600 and 1 <= args.repeat <= 20 and 1 <= args.clients <= 100 and 0 <= args.browsers <= 4
    ):
        parser.error("bounds: 0 < duration <= 600, 1 <= repeat <= 20, 1 <= clients <= 100, 0 <= browsers <= 4")
    host = machine()
    with tempfile.TemporaryDirectory(prefix="bench-console-") as tmp:
        srv = Server(Path(tmp), console=True)
        try:
            srv.start()
            time.sleep(2.0)
            runs = []
            for i in range(args.repeat):
                runs.append(measure(srv, args.duration, args.clients, args.browsers))
                httpx.post(f"{srv.api}/stop", headers=srv.headers, timeout=10.0, trust_env=False)
                if not args.json:
                    print(report(runs[-1], f"run {i + 1}/{args.repeat} ({runs[-1]['window_s']:.1f} s)"), flush=True)
            since_start = _status(srv)["loop"]
        finally:
            srv.stop()
    med = median_of(runs)
    result = {
        "machine": host,
        "config": {
            "duration_s": args.duration,
            "repeat": args.repeat,
            "clients": args.clients,
            "browsers": args.browsers,
        },
        "median": med,
        "since_start": {k: since_start[k] for k in ("ticks", "deadline_misses", "miss_ratio")},
        "target_miss_ratio": TARGET_MISS_RATIO,
        "misses_below_target": med["loop"]["miss_ratio"] is not None and med["loop"]["miss_ratio"] < TARGET_MISS_RATIO,
        "runs": runs,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    m = result["machine"]
    print(f"machine: {m['platform']}, {m['cpus']} CPUs, Python {m['python']}, load {m['loadavg_1m_at_start']}")
    print(
        report(
            {**med, "clients": med["clients"], "loop": med["loop"]},
            f"median of {args.repeat} runs of {args.duration:g} s, {args.clients} console clients"
            + (f" + {args.browsers} Chromium" if args.browsers else ""),
        )
    )
    lp = med["loop"]
    print(
        f"  over all runs: {lp['deadline_misses_total_over_runs']} misses in {lp['ticks_total_over_runs']} ticks; "
        f"since the server started: {since_start['deadline_misses']} in {since_start['ticks']}"
    )
    met = "met" if result["misses_below_target"] else "NOT met"
    print(f"  target: misses < {TARGET_MISS_RATIO * 100:.1f} % -> {met}")


if __name__ == "__main__":
    main()
