"""Two real processes over Zenoh on loopback: `umm bridge` (the emulator) and `umm serve --backend zenoh`.

Peer mode, multicast scouting off, explicit tcp/127.0.0.1 endpoints on free ports (`zenoh_config`).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import LiveServer, free_port

REPO = Path(__file__).resolve().parents[2]
# the package is importable from the repository root whatever the install (pyproject lists hardware_bridge*)
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)


def umm_cmd() -> list[str]:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "umm_cli.main"]


class BridgeProc:
    """`umm bridge --robot ROBOT --listen tcp/127.0.0.1:PORT [extra]` as a subprocess."""

    def __init__(self, robot: str, port: int, log: Path, *extra: str) -> None:
        self.robot, self.port, self.log, self.extra = robot, port, log, extra
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None

    def start(self, *extra: str) -> BridgeProc:
        args = extra or self.extra
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen([*umm_cmd(), "bridge", "--robot", self.robot, "--listen", self.endpoint,
                                          *args], stdout=log, stderr=subprocess.STDOUT)
        return self

    def kill9(self) -> float:
        """kill -9; returns time.monotonic() of the kill."""
        assert self.proc is not None
        t = time.monotonic()
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)
        return t

    def terminate(self, timeout: float = 15.0) -> float:
        if self.proc is None or self.proc.poll() is not None:
            return 0.0
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            raise
        return time.monotonic() - t0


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


def zenoh_pair_of(tmp_path_factory: pytest.TempPathFactory):
    """Yields (bridge, server): the emulator bridge and `umm serve --backend zenoh` connected to it."""
    root = tmp_path_factory.mktemp("zenoh")
    robot = "r1"
    bridge = BridgeProc(robot, free_port(), root / "bridge.log").start()
    srv = LiveServer(root / "data", "--backend", "zenoh", "--robot", robot, "--connect", bridge.endpoint,
                     "--console-port", "0", "--noise", "0")
    try:
        srv.start()
        yield bridge, srv
    finally:
        if srv.proc is not None and srv.proc.poll() is None:
            srv.terminate()
        bridge.terminate()
