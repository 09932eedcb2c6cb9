"""Two real processes over Zenoh on loopback: `umm bridge` (the emulator) and `umm serve --backend zenoh`.

Peer mode, multicast scouting off, explicit tcp/127.0.0.1 endpoints on free ports (`zenoh_config`).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import httpx
import pytest
from procs import BridgeProc, LiveServer, free_port

from hardware_bridge import protocol as P
from hardware_bridge.zenoh_config import merged_config, open_session

REPO = Path(__file__).resolve().parents[2]
# the package is importable from the repository root whatever the install (pyproject lists hardware_bridge*)
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)


def follow_job(srv: LiveServer, watcher: LiveServer, target: float) -> tuple[list[dict], dict, dict]:
    """A one-move job to `target` on the driving engine `srv` while a read-only `watcher` is sampled:
    (the watcher's states during the job, the engine's final state, the watcher's final state 0.3 s later)."""
    move = {"moves": [{"p_s_target": target, "dwell_s": 0.5}]}
    job = httpx.post(f"{srv.api}/jobs", json=move, headers=srv.headers, timeout=5).json()
    seen, deadline = [], time.monotonic() + 30
    while time.monotonic() < deadline:
        seen.append(httpx.get(f"{watcher.api}/state", timeout=5).json())
        if httpx.get(f"{srv.api}/jobs/{job['id']}", timeout=5).json()["status"] not in ("queued", "running"):
            break
        time.sleep(0.05)
    mine = httpx.get(f"{srv.api}/state", timeout=5).json()
    time.sleep(0.3)
    return seen, mine, httpx.get(f"{watcher.api}/state", timeout=5).json()


class Watcher:
    """A third Zenoh peer in the test process: reads the bridge's status, publishes raw frames."""

    def __init__(self, endpoint: str, robot: str) -> None:
        import zenoh

        from hardware_bridge import protocol as P
        from hardware_bridge.bridge import zenoh_config

        self.P = P
        self.robot = robot
        self.session = zenoh.open(zenoh_config(connect=(endpoint,)))
        self.status: dict | None = None
        self._lock = threading.Lock()
        self.sub = self.session.declare_subscriber(P.key_status(robot), self._on_status)
        self.pub = self.session.declare_publisher(P.key_sensors(robot))

    def _on_status(self, sample) -> None:
        try:
            doc = self.P.decode_status(sample.payload.to_bytes())
        except self.P.FrameError:
            return
        with self._lock:
            self.status = doc

    def wait_status(self, pred, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                st = self.status
            if st is not None and pred(st):
                return st
            time.sleep(0.02)
        raise AssertionError(f"bridge status never matched within {timeout} s: {self.status}")

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()


def zenoh_pair_of(tmp_path_factory: pytest.TempPathFactory, *bridge_args: str, robot: str = "r1"):
    """Yields (bridge, server): the emulator bridge (`umm bridge ... bridge_args`) and `umm serve --backend
    zenoh` connected to it."""
    root = tmp_path_factory.mktemp("zenoh")
    bridge = BridgeProc(robot, free_port(), root / "bridge.log", *bridge_args).start()
    srv = LiveServer(
        root / "data",
        "--backend",
        "zenoh",
        "--robot",
        robot,
        "--connect",
        bridge.endpoint,
        "--console-port",
        "0",
        "--noise",
        "0",
    )
    try:
        srv.start()
        yield bridge, srv
    finally:
        if srv.proc is not None and srv.proc.poll() is None:
            srv.terminate()
        bridge.terminate()


class Tap:
    """A Zenoh session of a test (from a config file or endpoints): records one robot's sensor frames, counts its
    commands, keeps its bridge's newest status."""

    def __init__(self, config: Path | None = None, mode: str | None = None, robot: str = "r1", **kw) -> None:
        self.merged = merged_config(config_file=config, mode=mode, **kw)
        self.session, self.bound = open_session(self.merged)
        self.frames: list[P.SensorFrame] = []
        self.commands = 0
        self.status: dict | None = None
        self.lock = threading.Lock()
        self.on_frame = None
        self.ents = [
            self.session.declare_subscriber(P.key_sensors(robot), self._on_sensors),
            self.session.declare_subscriber(P.key_commands(robot), self._on_command),
            self.session.declare_subscriber(P.key_status(robot), self._on_status),
        ]

    def _on_sensors(self, sample) -> None:
        try:
            f = P.decode_sensors(sample.payload.to_bytes())
        except P.FrameError:
            return
        with self.lock:
            self.frames.append(f)
        if self.on_frame is not None:
            self.on_frame(f)

    def _on_command(self, sample) -> None:
        with self.lock:
            self.commands += 1

    def _on_status(self, sample) -> None:
        try:
            doc = P.decode_status(sample.payload.to_bytes())
        except P.FrameError:
            return
        with self.lock:
            self.status = doc

    def links(self) -> list:
        return list(self.session.info.links())

    def wait(self, pred, timeout: float, what: str) -> None:
        """Until `pred(self)` (under the lock), else AssertionError naming `what`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if pred(self):
                    return
            time.sleep(0.02)
        raise AssertionError(
            f"{what}: not within {timeout} s (frames {len(self.frames)}, commands "
            f"{self.commands}, links {self.links()})"
        )

    def next_status(self, timeout: float = 3.0) -> dict:
        """A bridge status published after this call (it comes twice a second)."""
        with self.lock:
            self.status = None
        self.wait(lambda s: s.status is not None, timeout, "a bridge status")
        return self.status

    def close(self) -> None:
        for e in self.ents:
            e.undeclare()
        self.session.close()
