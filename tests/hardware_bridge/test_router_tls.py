"""A router on mutual TLS (PROTOCOL.md, Topologies c): `umm certs init`, `umm router --tls DIR --issue-cert`, then
`umm router --tls DIR`, the bridge and the engine with their `*-via-router.json5`, real processes on loopback.

A job runs to done through the TLS router; a watcher's certificate reads the frames, the status and the relayed
commands and discovers the robot, but its command frames never reach the bridge (the router's access control);
a session without a certificate, and plain TCP to the TLS port, get no link and no frame.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from types import SimpleNamespace

import httpx
import pytest
from bridge_procs import REPO  # noqa: F401  (sets PYTHONPATH for the subprocesses)
from procs import BridgeProc, LiveServer, RouterProc, free_port, umm_cmd

from hardware_bridge import protocol as P
from hardware_bridge.discovery import discover_robots
from hardware_bridge.zenoh_config import merged_config, open_session

pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("router")]

ROBOT = "r1"
WATCHER_EPOCH = 0x0BAD0003


class Session:
    """A Zenoh session of the test: counts sensor frames and commands of r1, keeps the newest bridge status."""

    def __init__(self, config=None, **kw) -> None:
        self.session, _ = open_session(merged_config(config_file=config, **kw))
        self.frames: list[P.SensorFrame] = []
        self.commands = 0
        self.status: dict | None = None
        self.lock = threading.Lock()
        self.on_frame = None
        self.ents = [
            self.session.declare_subscriber(P.key_sensors(ROBOT), self._on_sensors),
            self.session.declare_subscriber(P.key_commands(ROBOT), self._on_command),
            self.session.declare_subscriber(P.key_status(ROBOT), self._on_status),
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

    def wait(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if pred(self):
                    return
            time.sleep(0.02)
        raise AssertionError(f"{what}: not within {timeout} s (frames {len(self.frames)}, commands {self.commands})")

    def next_status(self, timeout: float = 3.0) -> dict:
        with self.lock:
            self.status = None
        self.wait(lambda s: s.status is not None, timeout, "a bridge status")
        return self.status

    def close(self) -> None:
        for e in self.ents:
            e.undeclare()
        self.session.close()


class ConfigBridge(BridgeProc):
    """`umm bridge --robot r1 --zenoh-config FILE --no-noise`."""

    def __init__(self, config, log) -> None:
        super().__init__(ROBOT, 0, log)
        self.config = config

    def start(self, *extra: str) -> ConfigBridge:
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [*umm_cmd(), "bridge", "--robot", ROBOT, "--zenoh-config", str(self.config), "--no-noise"],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        return self


@pytest.fixture(scope="module")
def tls_site(tmp_path_factory):
    root = tmp_path_factory.mktemp("router-tls")
    certs, port = root / "certs", free_port()
    for cmd in (
        ["certs", "init", str(certs), "--robot", ROBOT],
        ["router", "--tls", str(certs), "--issue-cert", "--listen", f"tls/127.0.0.1:{port}"],
    ):
        out = subprocess.run([*umm_cmd(), *cmd], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
    router = RouterProc(port, root / "router.log", "--tls", str(certs), scheme="tls").start()
    bridge = ConfigBridge(certs / "bridge-via-router.json5", root / "bridge.log").start()
    srv = LiveServer(
        root / "data",
        "--backend",
        "zenoh",
        "--robot",
        ROBOT,
        "--zenoh-config",
        str(certs / "engine-via-router.json5"),
        "--noise",
        "0",
    )
    procs = [bridge, router]
    try:
        srv.start()
        procs.insert(0, srv)
        yield SimpleNamespace(router=router, bridge=bridge, srv=srv, certs=certs, port=port)
    finally:
        for p in procs:
            if p.proc is not None and p.proc.poll() is None:
                p.terminate()


def test_a_job_runs_through_the_tls_router(tls_site):
    srv = tls_site.srv
    st = srv.wait_status(lambda s: s["bridge"]["connected"], 30, "bridge connected through the TLS router")
    (link,) = st["bridge"]["zenoh"]["links"]
    assert link["dst"] == tls_site.router.endpoint and link["auth"] == f"umm-{ROBOT}-router", link
    r = httpx.post(
        f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.05, "dwell_s": 0.2}]}, headers=srv.headers, timeout=5
    )
    assert r.status_code in (200, 201), r.text
    deadline = time.monotonic() + 30
    while (j := httpx.get(f"{srv.api}/jobs/{r.json()['id']}", timeout=5).json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, j
        time.sleep(0.1)
    assert j["status"] == "done", j
    assert abs(httpx.get(f"{srv.api}/state", timeout=5).json()["p_s"] - 0.05) < 2e-3
    frames = srv.status()["bridge"]["sensor_frames"]
    assert frames["accepted"] > 100 and sum(frames["refused"].values()) == 0, frames


def test_a_watcher_certificate_reads_and_discovers_but_cannot_command(tls_site, tmp_path):
    tls_site.srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 30, "connected")
    import json5

    w = Session(tls_site.certs / "watcher-via-router.json5")
    # a leaked watcher key in a session of its own, without our access control: only the router's judges it
    doc = json5.loads((tls_site.certs / "watcher-via-router.json5").read_text())
    del doc["access_control"]
    (tmp_path / "leaked.json5").write_text(json.dumps(doc))
    x = Session(tmp_path / "leaked.json5")
    try:
        w.wait(lambda s: len(s.frames) >= 20 and s.commands >= 20 and s.status is not None, 10, "frames at watcher")
        x.wait(lambda s: len(s.frames) >= 20, 10, "frames at the leaked key's session")
        assert discover_robots(w.session, 1.0) == [ROBOT]
        before = w.next_status()
        sent = [0]

        def answer(f: P.SensorFrame) -> None:  # well-formed commands answering each frame
            sent[0] += 1
            x.session.put(
                P.key_commands(ROBOT),
                P.CommandFrame(sent[0], f.seq, 3.0, -3.0, 0.3, P.CMD_ENABLE, WATCHER_EPOCH, f.epoch).encode(),
            )

        x.on_frame = answer
        time.sleep(1.5)
        x.on_frame = None
        after = w.next_status()
        assert sent[0] > 50
        acc0, acc1 = before["commands"]["accepted"], after["commands"]["accepted"]
        ref0, ref1 = sum(before["commands"]["refused"].values()), sum(after["commands"]["refused"].values())
        # the engine's commands kept arriving through the router; the watcher's were stopped there
        assert acc1 > acc0 + 50 and ref1 == ref0, (before["commands"], after["commands"])
        assert f"{WATCHER_EPOCH:08x}" not in str(after["authority"]), after["authority"]
    finally:
        x.close()
        w.close()


def test_without_a_certificate_nothing_gets_through(tls_site, tmp_path):
    tls_site.srv.wait_status(lambda s: s["bridge"]["connected"], 30, "connected")
    no_cert = tmp_path / "no-cert.json5"  # trusts the CA, has no certificate of its own
    no_cert.write_text(
        json.dumps(
            {
                "transport": {
                    "link": {"tls": {"root_ca_certificate": str(tls_site.certs / "ca.crt"), "enable_mtls": True}}
                }
            }
        )
    )
    strangers = [
        Session(no_cert, mode="peer", connect=(tls_site.router.endpoint,)),  # a client would give up
        Session(mode="peer", connect=(f"tcp/127.0.0.1:{tls_site.port}",)),  # plain TCP to the TLS port
    ]
    try:
        time.sleep(1.5)  # 150 frames pass meanwhile
        for s in strangers:
            assert list(s.session.info.links()) == [] and s.frames == [] and s.status is None
            assert discover_robots(s.session, 0.3) == []
    finally:
        for s in strangers:
            s.close()
