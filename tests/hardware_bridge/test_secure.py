"""The secure link as users set it up (issue 11, parts 1-2): `umm certs init`, then `umm bridge --zenoh-config
bridge.json5` and `umm serve --backend zenoh --zenoh-config engine.json5`, real processes over tls/ on loopback.

A job runs to done over mutual TLS; neither process listens on anything but what it was told (read from
/proc); a session without a client certificate gets no link and no frame; a watcher's certificate reads the
sensors but its command frames never reach the bridge (the bridge's own counters, with the engine's commands
still counted as a live control); an engine's certificate cannot put sensor frames (nobody receives them), while
its command frames do reach the bridge (the control that the session was really connected).
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

import httpx
import pytest
from bridge_procs import Tap
from procs import BridgeProc, LiveServer, free_port, umm_cmd

from hardware_bridge import protocol as P
from hardware_bridge.zenoh_config import listening_sockets

pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("secure")]

ROBOT = "r1"
WATCHER_EPOCH = 0x0BAD0001
FORGED_EPOCH = 0x0BAD0002


class SecureBridge(BridgeProc):
    """`umm bridge --robot r1 --zenoh-config FILE` (the file names the endpoint)."""

    def __init__(self, config: Path, port: int, log: Path) -> None:
        super().__init__(ROBOT, port, log)
        self.config = config
        self.endpoint = f"tls/127.0.0.1:{port}"

    def start(self, *extra: str) -> SecureBridge:
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [*umm_cmd(), "bridge", "--robot", ROBOT, "--zenoh-config", str(self.config), "--no-noise", *extra],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        return self


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    import json5

    from hardware_bridge.certs import init_certs

    root = tmp_path_factory.mktemp("secure")
    port = free_port()
    certs = root / "certs"
    init_certs(certs, ROBOT, endpoint=f"tls/127.0.0.1:{port}")
    # the engine's file without its "listen" key: our default (no listener) must fill it in
    doc = json5.loads((certs / "engine.json5").read_text())
    del doc["listen"]
    engine_cfg = root / "engine-no-listen.json5"
    engine_cfg.write_text(json.dumps(doc))
    bridge = SecureBridge(certs / "bridge.json5", port, root / "bridge.log").start()
    srv = LiveServer(
        root / "data", "--backend", "zenoh", "--robot", ROBOT, "--zenoh-config", str(engine_cfg), "--noise", "0"
    )
    try:
        srv.start()
        yield SimpleNamespace(bridge=bridge, srv=srv, certs=certs, port=port, engine_cfg=engine_cfg, root=root)
    finally:
        if srv.proc is not None and srv.proc.poll() is None:
            srv.terminate()
        bridge.terminate()


def _counts(st: dict) -> tuple[int, int]:
    """(accepted, refused in all) of the bridge's command counters."""
    c = st["commands"]
    return c["accepted"], sum(c["refused"].values())


def test_over_mutual_tls_a_job_runs_to_done_and_nothing_listens_unasked(secure):
    srv = secure.srv
    st = srv.wait_status(lambda s: s["bridge"]["connected"], 30, "bridge connected over tls")
    z = st["bridge"]["zenoh"]
    assert z["config_file"] == str(secure.engine_cfg) and z["mode"] == "peer", z
    assert z["listening"] == [] and z["listen"] == [] and "listen/endpoints" in z["defaults_applied"], z
    (link,) = z["links"]
    assert link["dst"] == f"tls/127.0.0.1:{secure.port}" and link["auth"] == "umm-r1-bridge", z
    job = httpx.post(
        f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.05, "dwell_s": 0.2}]}, headers=srv.headers, timeout=5
    ).json()
    deadline = time.monotonic() + 30
    while (j := httpx.get(f"{srv.api}/jobs/{job['id']}", timeout=5).json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, j
        time.sleep(0.2)
    assert j["status"] == "done", j
    assert abs(httpx.get(f"{srv.api}/state", timeout=5).json()["p_s"] - 0.05) < 2e-3
    # what each process listens on (its own sockets in /proc): the HTTP port; the bridge's one tls/ endpoint
    assert {(a, p) for _, a, p in listening_sockets(srv.proc.pid)} == {("127.0.0.1", srv.port)}
    assert {(a, p) for _, a, p in listening_sockets(secure.bridge.proc.pid)} == {("127.0.0.1", secure.port)}
    log = secure.bridge.log.read_text()
    assert f"listening on ['tls/127.0.0.1:{secure.port}']" in log and "connecting to []" in log, log[-2000:]


def test_a_session_without_a_client_certificate_gets_no_link_and_no_frame(secure, tmp_path):
    secure.srv.wait_status(lambda s: s["bridge"]["connected"], 30, "connected")
    no_cert = tmp_path / "no-cert.json5"  # trusts the CA, but has no certificate of its own
    no_cert.write_text(
        json.dumps(
            {"transport": {"link": {"tls": {"root_ca_certificate": str(secure.certs / "ca.crt"), "enable_mtls": True}}}}
        )
    )
    strangers = [
        Tap(no_cert, mode="peer", connect=(f"tls/127.0.0.1:{secure.port}",)),
        Tap(mode="peer", connect=(f"tcp/127.0.0.1:{secure.port}",)),
    ]  # plain TCP to the TLS port
    try:
        time.sleep(1.5)  # the bridge publishes 150 frames meanwhile
        for s in strangers:
            assert s.links() == [] and s.frames == [] and s.status is None
    finally:
        for s in strangers:
            s.close()


def test_a_watcher_certificate_reads_but_its_commands_never_reach_the_bridge(secure):
    srv = secure.srv
    srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 30, "connected")
    w = Tap(secure.certs / "watcher.json5")
    try:
        assert w.merged.mode == "client" and w.bound == ()
        w.wait(
            lambda s: len(s.frames) >= 20 and s.commands >= 20 and s.status is not None,
            10,
            "sensor frames, the engine's commands and the status read with the watcher's certificate",
        )
        assert w.links()[0].auth_identifier == "umm-r1-bridge"
        token = w.session.liveliness().declare_token(P.key_alive(ROBOT, "engine", f"{WATCHER_EPOCH:08x}"))
        before = w.next_status()
        sent = [0]

        def answer(f: P.SensorFrame) -> None:  # well-formed commands answering each frame: +3/-3 N m, 0.3 m/s
            sent[0] += 1
            w.session.put(
                P.key_commands(ROBOT),
                P.CommandFrame(sent[0], f.seq, 3.0, -3.0, 0.3, P.CMD_ENABLE, WATCHER_EPOCH, f.epoch).encode(),
            )

        w.on_frame = answer
        time.sleep(1.5)
        w.on_frame = None
        after = w.next_status()
        token.undeclare()
        assert sent[0] > 50
        acc0, ref0 = _counts(before)
        acc1, ref1 = _counts(after)
        # the engine's commands kept arriving (live counters); none of the watcher's reached the bridge
        assert acc1 > acc0 + 50 and ref1 == ref0, (before["commands"], after["commands"])
        auth = after.get("authority", {})
        assert f"{WATCHER_EPOCH:08x}" not in json.dumps(auth), auth  # neither its frames nor its engine token
        assert not after["safe_state"], after.get("safe_reason")
        st = srv.status()
        assert st["alarm"] is None and f"{WATCHER_EPOCH:08x}" not in json.dumps(st["bridge"]["authority"])
    finally:
        w.close()


def test_an_engine_certificate_cannot_put_sensor_frames(secure):
    srv = secure.srv
    srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 30, "connected")
    w = Tap(secure.certs / "watcher.json5")
    x = Tap(secure.certs / "engine.json5")  # a second session holding the engine's certificate
    try:
        w.wait(lambda s: len(s.frames) >= 10, 10, "sensor frames at the watcher")
        x.wait(lambda s: len(s.frames) >= 10, 10, "sensor frames at the engine-certificate session")
        frames0 = srv.status()["bridge"]["sensor_frames"]
        forged = P.SensorFrame(0, 0.0, 1.0, -1.0, 0.2, (0.0, 9.81, 0.0), (0.0, 0.0, 0.0), 0, FORGED_EPOCH).encode()
        for _ in range(100):
            x.session.put(P.key_sensors(ROBOT), forged)
            x.session.put(P.key_sensors(ROBOT), b"\x01\x01garbage")
            time.sleep(0.01)
        time.sleep(0.5)
        frames1 = srv.status()["bridge"]["sensor_frames"]
        with w.lock:
            assert w.frames and all(f.epoch != FORGED_EPOCH for f in w.frames)  # the watcher never got one
        # the engine neither: no new epoch (it would restart its estimator), no refusal (garbage would count)
        assert frames1["epochs"] == frames0["epochs"] and frames1["refused"] == frames0["refused"], (frames0, frames1)
        assert srv.status()["alarm"] is None
        # control: the same session's command frames do reach the bridge (refused there by command authority)
        before = w.next_status()
        for i in range(50):
            x.session.put(P.key_commands(ROBOT), P.CommandFrame(i + 1, 0, 0.0, 0.0, 0.0, 0, FORGED_EPOCH, 0).encode())
            time.sleep(0.01)
        after = w.next_status()
        assert _counts(after)[1] >= _counts(before)[1] + 40, (before["commands"], after["commands"])
    finally:
        x.close()
        w.close()


def test_umm_bridge_with_only_connect_listens_on_nothing(tmp_path):
    log = tmp_path / "bridge.log"
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = Tap(listen=(ep,))  # what it connects to (a router's place): a bridge that only connects is a client
    with log.open("ab") as f:
        proc = subprocess.Popen(
            [*umm_cmd(), "bridge", "--robot", ROBOT, "--connect", ep], stdout=f, stderr=subprocess.STDOUT
        )
    try:
        deadline = time.monotonic() + 30
        while "listening on" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        assert "listening on [], connecting to ['" + ep + "']" in log.read_text(), log.read_text()
        hub.wait(lambda s: len(s.frames) >= 10, 10, "the bridge's frames through its connection")
        assert "Zenoh client" in log.read_text(), log.read_text()
        assert listening_sockets(proc.pid) == [], listening_sockets(proc.pid)
    finally:
        proc.terminate()
        proc.wait(15)
        hub.close()
