"""A router on mutual TLS (PROTOCOL.md, Topologies c): `umm certs init`, `umm router --tls DIR --issue-cert`, then
`umm router --tls DIR` and `umm bridge` with its `bridge-via-router.json5` as processes on loopback; the engine
and the watchers are sessions of the test with their `*-via-router.json5` (a `umm serve` costs ~10 s to start;
test_router.py runs real jobs through a router).

The engine commands the bridge through the TLS router; a watcher's certificate reads the frames, the status and
the relayed commands and discovers the robot, but its command frames never reach the bridge (the router's access
control);
a session without a certificate, and plain TCP to the TLS port, get no link and no frame.
"""

from __future__ import annotations

import json
import subprocess
import time
from types import SimpleNamespace

import pytest
from bridge_procs import Tap  # (importing bridge_procs sets PYTHONPATH for the subprocesses)
from procs import BridgeProc, RouterProc, free_port, umm_cmd

from hardware_bridge import protocol as P
from hardware_bridge.discovery import discover_robots

pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("router")]

ROBOT = "r1"
WATCHER_EPOCH = 0x0BAD0003


class Engine(Tap):
    """An engine's session from `engine-via-router.json5` (its certificate and access control): declares an engine
    token and answers every sensor frame with an enabled zero command, as `umm serve` does (without its 10 s start)."""

    EPOCH = 0x0E0E0001

    def __init__(self, config) -> None:
        super().__init__(config)
        self.sent = 0
        self.token = self.session.liveliness().declare_token(P.key_alive(ROBOT, "engine", f"{self.EPOCH:08x}"))
        self.on_frame = self._answer

    def _answer(self, f: P.SensorFrame) -> None:
        self.sent += 1
        cmd = P.CommandFrame(self.sent, f.seq, 0.0, 0.0, 0.0, P.CMD_ENABLE, self.EPOCH, f.epoch)
        self.session.put(P.key_commands(ROBOT), cmd.encode())

    def close(self) -> None:
        self.token.undeclare()
        super().close()


@pytest.fixture(scope="module")
def tls_site(tmp_path_factory):
    from hardware_bridge.certs import init_certs

    root = tmp_path_factory.mktemp("router-tls")
    certs, port = root / "certs", free_port()
    init_certs(certs, ROBOT)
    out = subprocess.run(
        [*umm_cmd(), "router", "--tls", str(certs), "--issue-cert", "--listen", f"tls/127.0.0.1:{port}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "engine-via-router.json5" in out.stderr, out.stderr
    router = RouterProc(port, root / "router.log", "--tls", str(certs), scheme="tls").start()
    via = certs / "bridge-via-router.json5"
    bridge = BridgeProc(ROBOT, None, root / "bridge.log", "--zenoh-config", str(via), "--no-noise").start()
    engine = None
    try:
        engine = Engine(certs / "engine-via-router.json5")
        yield SimpleNamespace(router=router, bridge=bridge, engine=engine, certs=certs, port=port)
    finally:
        if engine is not None:
            engine.close()
        bridge.terminate()
        router.terminate()


def test_the_engine_commands_the_bridge_through_the_tls_router(tls_site):
    e = tls_site.engine
    e.wait(lambda s: len(s.frames) >= 50 and s.status is not None, 30, "frames at the engine through the router")
    (link,) = list(e.session.info.links())
    assert str(link.dst) == tls_site.router.endpoint and link.auth_identifier == f"umm-{ROBOT}-router"
    deadline = time.monotonic() + 20
    while (st := e.next_status())["commands"]["accepted"] <= 20:  # the test's thread, on a loaded machine
        assert time.monotonic() < deadline, st["commands"]
    # the bridge bound the engine's token and obeys its commands: the rig is driven, not safe
    assert st["authority"]["bound"] == f"{Engine.EPOCH:08x}", st["authority"]
    # (a test thread answers at normal priority: on a loaded machine a few answers come late, refused for "answers")
    refused = st["commands"]["refused"]
    assert st["commands"]["accepted"] > 20 and refused["epoch"] == refused["sensor_epoch"] == 0, st["commands"]
    assert not st["safe_state"], st["safe_reason"]
    assert st["zenoh"]["mode"] == "client" and st["zenoh"]["listening"] == [], st["zenoh"]


def test_a_watcher_certificate_reads_and_discovers_but_cannot_command(tls_site, tmp_path):
    import json5

    w = Tap(tls_site.certs / "watcher-via-router.json5")
    # a leaked watcher key in a session of its own, without our access control: only the router's judges it
    doc = json5.loads((tls_site.certs / "watcher-via-router.json5").read_text())
    del doc["access_control"]
    (tmp_path / "leaked.json5").write_text(json.dumps(doc))
    x = Tap(tmp_path / "leaked.json5")
    try:
        w.wait(lambda s: len(s.frames) >= 20 and s.commands >= 20 and s.status is not None, 10, "frames at watcher")
        x.wait(lambda s: len(s.frames) >= 20, 10, "frames at the leaked key's session")
        assert discover_robots(w.session, 1.0) == [ROBOT]
        out = subprocess.run(
            [*umm_cmd(), "robots", "--json", "--zenoh-config", str(tls_site.certs / "watcher-via-router.json5")],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stderr
        (listed,) = json.loads(out.stdout)
        assert listed["robot"] == ROBOT and listed["status"]["commander"] == f"{Engine.EPOCH:08x}", listed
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
        # frames of a foreign epoch would be refused for "epoch" (the bridge obeys the engine's); the test's own
        # engine, a normal-priority thread here, has some late answers refused for "answers": not counted
        ref0, ref1 = before["commands"]["refused"]["epoch"], after["commands"]["refused"]["epoch"]
        # the engine's commands kept arriving through the router; the watcher's were stopped there
        assert acc1 > acc0 + 50 and ref1 == ref0, (before["commands"], after["commands"])
        assert f"{WATCHER_EPOCH:08x}" not in str(after["authority"]), after["authority"]
    finally:
        x.close()
        w.close()


def test_without_a_certificate_nothing_gets_through(tls_site, tmp_path):
    tls_site.engine.wait(lambda s: len(s.frames) >= 10, 30, "frames at the engine")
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
        Tap(no_cert, mode="peer", connect=(tls_site.router.endpoint,)),  # a client would give up
        Tap(mode="peer", connect=(f"tcp/127.0.0.1:{tls_site.port}",)),  # plain TCP to the TLS port
    ]
    try:
        time.sleep(1.5)  # 150 frames pass meanwhile
        for s in strangers:
            assert list(s.session.info.links()) == [] and s.frames == [] and s.status is None
            assert discover_robots(s.session, 0.3) == []
    finally:
        for s in strangers:
            s.close()
