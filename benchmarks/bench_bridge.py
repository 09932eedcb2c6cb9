"""Sensor-to-command round trip over Zenoh and the 100 Hz loop's deadline misses over it (issue 6, item 7).

Two real processes on loopback, as deployed: `umm bridge --robot bench --backend emulator` and
`umm serve --backend zenoh --robot bench` (estimator, gain-scheduled MPC+PI, a pick-and-place job running).
The bridge times each cycle from publishing its sensor frame to receiving the command that answers it
(umm/<robot>/status "rtt_us" over the last 10,000 cycles); the engine counts ticks whose command left more
than 5 ms after its frame; the bridge counts cycles whose command was not in within its 6 ms wait.

    .venv/bin/python benchmarks/bench_bridge.py [--cycles 10000]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    import httpx
    import zenoh

    from hardware_bridge import protocol as P
    from hardware_bridge.bridge import zenoh_config

    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=10_000)
    args = ap.parse_args()
    umm = [str(Path(sys.executable).parent / "umm")]
    tmp = Path(tempfile.mkdtemp(prefix="bench-bridge-"))
    zport, hport, token = _port(), _port(), secrets.token_urlsafe(8)
    ep = f"tcp/127.0.0.1:{zport}"
    bridge = subprocess.Popen([*umm, "bridge", "--robot", "bench", "--listen", ep], stdout=subprocess.DEVNULL,
                              stderr=open(tmp / "bridge.log", "wb"))
    serve = subprocess.Popen([*umm, "serve", "--backend", "zenoh", "--robot", "bench", "--connect", ep, "--port",
                              str(hport), "--console-port", "0", "--data-dir", str(tmp / "data")],
                             stdout=subprocess.DEVNULL, stderr=open(tmp / "serve.log", "wb"),
                             env={**os.environ, "UMM_TOKEN": token})
    api = f"http://127.0.0.1:{hport}/api/v1"
    status: dict = {}
    lock = threading.Lock()

    def on_status(sample) -> None:
        with lock:
            status.update(P.decode_status(sample.payload.to_bytes()))

    session = zenoh.open(zenoh_config(connect=(ep,)))
    sub = session.declare_subscriber(P.key_status("bench"), on_status)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{api}/status", timeout=1).json()["bridge"]["connected"]:
                    break
            except (httpx.HTTPError, KeyError, TypeError, ValueError):
                pass
            time.sleep(0.2)
        with lock:
            start = dict(status)
        n0, late0 = start.get("rtt_us", {}).get("n", 0), start.get("late_commands", 0)
        s0 = httpx.get(f"{api}/status", timeout=2).json()["loop"]
        auth = {"Authorization": f"Bearer {token}"}
        t_end = time.monotonic() + args.cycles * 0.01 + 1.0
        targets = [0.2, -0.2]
        while time.monotonic() < t_end:
            st = httpx.get(f"{api}/status", timeout=2).json()
            if st["job"] is None and not st["queued_jobs"]:
                httpx.post(f"{api}/jobs", json={"moves": [{"target_ps": targets[0], "dwell_s": 0.5}]}, headers=auth,
                           timeout=2)
                targets.reverse()
            time.sleep(0.5)
        time.sleep(0.6)
        with lock:
            end = dict(status)
        s1 = httpx.get(f"{api}/status", timeout=2).json()
        loop = s1["loop"]
        cycles = end["seq"] - start.get("seq", 0)
        out = {
            "cycles": cycles,
            "round_trip_us": end["rtt_us"],
            "rig_late_commands": end["late_commands"] - late0,
            "rig_late_ratio": (end["late_commands"] - late0) / max(cycles, 1),
            "engine_ticks": loop["ticks"] - s0["ticks"],
            "engine_deadline_misses": loop["deadline_misses"] - s0["deadline_misses"],
            "engine_miss_ratio": (loop["deadline_misses"] - s0["deadline_misses"]) / max(loop["ticks"] - s0["ticks"],
                                                                                       1),
            "engine_step_us": loop["step_us"],
            "sensor_frames": s1["bridge"]["sensor_frames"],
            "round_trips_measured": end["rtt_us"]["n"] - n0 if end["rtt_us"]["n"] < 10_000 else 10_000,
            "scheduling": loop["scheduling"],
        }
        print(json.dumps(out, indent=2))
    finally:
        sub.undeclare()
        session.close()
        for p in (serve, bridge):
            p.send_signal(signal.SIGTERM)
        for p in (serve, bridge):
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
