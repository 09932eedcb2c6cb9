"""Robots through Zenoh routers (issue 14, part 1): `umm router` processes, bridges and engines that reach each
other only through them, on loopback.

One module fixture: router A; router B, which connects to A (a second site); bridge r1, a client of A (it only
connects: no listener); `umm serve --backend zenoh --robot r1 --connect A` (a peer of A); `umm serve --read-only
--robot r1 --connect B` (a client of B). In order: a job runs to
done through A with no frame lost either way; a read-only watcher on B follows the job the engine on A drives;
discovery lists exactly the bridges alive (r1 on A, r2 on B; kill -9 of r2 -> only r1); `umm robots --json`;
SIGTERM ends router B with exit 0.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from types import SimpleNamespace

import httpx
import pytest
from bridge_procs import follow_job  # (importing bridge_procs sets PYTHONPATH for the subprocesses)
from procs import BridgeProc, LiveServer, RouterProc, free_port, umm_cmd

from hardware_bridge import protocol as P
from hardware_bridge.discovery import discover_robots
from hardware_bridge.zenoh_config import listening_sockets, merged_config, open_session

pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("router")]


class Client:
    """A Zenoh client session of the test (no listener): the bridges' statuses by robot."""

    def __init__(self, endpoint: str) -> None:
        self.session, _ = open_session(merged_config(connect=(endpoint,)))
        self.status: dict[str, dict] = {}
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber("umm/*/status", self._on_status)

    def _on_status(self, sample) -> None:
        robot = str(sample.key_expr).split("/")[1]
        try:
            doc = P.decode_status(sample.payload.to_bytes())
        except P.FrameError:
            return
        with self.lock:
            self.status[robot] = doc

    def next_status(self, robot: str, timeout: float = 3.0) -> dict:
        """A status of `robot`'s bridge published after this call (2 Hz)."""
        with self.lock:
            self.status.pop(robot, None)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if robot in self.status:
                    return self.status[robot]
            time.sleep(0.02)
        raise AssertionError(f"no status of {robot} within {timeout} s")

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _wait_log(proc, text: str, timeout: float = 30.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        log = proc.log.read_text()
        if text in log:
            return log
        assert proc.proc.poll() is None, log[-3000:]
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {proc.log} within {timeout} s: {proc.log.read_text()[-3000:]}")


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    root = tmp_path_factory.mktemp("router")
    a = RouterProc(free_port(), root / "router-a.log").start()
    b = RouterProc(free_port(), root / "router-b.log", "--connect", a.endpoint, "--json").start()
    bridge = BridgeProc("r1", None, root / "bridge-r1.log", "--connect", a.endpoint).start()  # a client
    srv = LiveServer(
        root / "data", "--backend", "zenoh", "--robot", "r1", "--connect", a.endpoint, "--console-port", "0"
    )
    watcher = LiveServer(root / "watch", "--backend", "zenoh", "--robot", "r1", "--connect", b.endpoint, "--read-only")
    procs = [srv, watcher, bridge, b, a]
    try:
        # one after the other: each gets its whole start-up time (started together on a loaded machine, with
        # other suites' SCHED_FIFO loops, both missed 60 s)
        srv.start()
        watcher.start()
        yield SimpleNamespace(a=a, b=b, bridge=bridge, srv=srv, watcher=watcher, root=root)
    finally:
        for p in procs:
            if p.proc is not None and p.proc.poll() is None:
                p.terminate()


def test_a_job_runs_through_the_router_only_with_no_frame_lost(sites):
    srv, a = sites.srv, sites.a
    st = srv.wait_status(lambda s: s["bridge"]["connected"], 30, "bridge connected through router A")
    # nothing between them but the router: the bridge listens on nothing, the engine's one link is router A
    assert listening_sockets(sites.bridge.proc.pid) == [], listening_sockets(sites.bridge.proc.pid)
    assert {(x, p) for _, x, p in listening_sockets(srv.proc.pid)} == {("127.0.0.1", srv.port)}
    assert [link["dst"] for link in st["bridge"]["zenoh"]["links"]] == [a.endpoint], st["bridge"]["zenoh"]
    assert "Zenoh client" in _wait_log(sites.bridge, "listening on [], connecting to")
    w = Client(sites.a.endpoint)
    try:
        before = w.next_status("r1")
        job = srv.run_job([{"p_s_target": 0.15, "dwell_s": 0.3}, {"p_s_target": -0.1, "dwell_s": 0.3}])
        assert job["status"] == "done", (job.get("error"), [r.get("reason") for r in job["reports"]])
        assert all(r["final_error_mm"] < 2.0 for r in job["reports"]), [r["final_error_mm"] for r in job["reports"]]
        after = w.next_status("r1")
    finally:
        w.close()
    frames = srv.status()["bridge"]["sensor_frames"]
    # sensor frames, bridge -> router -> engine: every one arrived once, in order, none refused
    assert frames["accepted"] > 300 and frames["epochs"] == 0, frames  # one bridge epoch: no restart
    assert frames["lost"] == frames["duplicated"] == frames["reordered"] == 0, frames
    assert sum(frames["refused"].values()) == 0, frames
    # commands, engine -> router -> bridge: the bridge obeyed this engine and lost none
    c0, c1 = before["commands"], after["commands"]
    assert c1["accepted"] - c0["accepted"] > 300, (c0, c1)
    assert c1["lost"] == c0["lost"] and c1["duplicated"] == c1["reordered"] == 0, (c0, c1)
    assert sum(c1["refused"].values()) == sum(c0["refused"].values()), (c0, c1)
    assert after["authority"]["bound"] == st["bridge"]["authority"]["engine"], after["authority"]
    rtt = after["rtt_us"]
    print(f"through router A: round trip p50 {rtt['p50'] / 1e3:.2f} ms, p99 {rtt['p99'] / 1e3:.2f} ms (n {rtt['n']})")


def test_a_watcher_on_the_other_site_follows_the_job_the_engine_drives(sites):
    srv, watcher = sites.srv, sites.watcher
    srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 30, "connected")
    st = watcher.wait_status(lambda s: s["bridge"]["connected"], 30, "watcher connected through router B")
    assert [link["dst"] for link in st["bridge"]["zenoh"]["links"]] == [sites.b.endpoint]
    p0 = httpx.get(f"{srv.api}/state", timeout=5).json()["p_s"]
    target = 0.12 if p0 < 0.0 else -0.12
    seen, mine, theirs = follow_job(srv, watcher, target)
    # two routers away, the watcher saw the slider travel and the engine's torques, and agrees where it ended
    travelled = [s["p_s"] for s in seen]
    assert max(travelled) - min(travelled) > 0.1, [round(p, 3) for p in travelled[::10]]
    assert max(abs(s["tau_p1"]) for s in seen) > 1e-3
    assert abs(theirs["p_s"] - mine["p_s"]) < 1e-3, (theirs["p_s"], mine["p_s"])
    assert abs(theirs["p_mz"] - mine["p_mz"]) < 1e-3 and abs(theirs["alpha_m"] - mine["alpha_m"]) < 1e-3
    b = watcher.status()["bridge"]
    assert b["commands_sent"] == 0 and b["commands_seen"] > 100, b
    assert srv.status()["bridge"]["connected"]
    assert watcher.terminate() < 10.0


def test_discovery_lists_exactly_the_bridges_alive(sites):
    r2 = BridgeProc("r2", None, sites.root / "bridge-r2.log", "--connect", sites.b.endpoint).start()
    c = Client(sites.b.endpoint)
    try:
        deadline = time.monotonic() + 30
        while (found := discover_robots(c.session, 0.5)) != ["r1", "r2"]:
            assert time.monotonic() < deadline and r2.proc.poll() is None, found
            time.sleep(0.1)
        out = subprocess.run(
            [*umm_cmd(), "robots", "--connect", sites.a.endpoint, "--json"], capture_output=True, text=True, timeout=30
        )
        assert out.returncode == 0, out.stderr
        listed = json.loads(out.stdout)
        assert [r["robot"] for r in listed] == ["r1", "r2"], listed
        by = {r["robot"]: r["status"] for r in listed}
        epoch_r2 = f"{c.next_status('r2')['epoch']:08x}"
        assert by["r2"]["epoch"] == epoch_r2 and by["r2"]["backend"] == "emulator", by
        # r1 obeys the engine on A; r2 has no engine: in its safe state, bound to nobody
        assert by["r1"]["commander"] is not None and by["r1"]["safe_state"] is False, by["r1"]
        assert by["r2"]["commander"] is None and by["r2"]["safe_state"] is True, by["r2"]
        t_kill = r2.kill9()
        while (found := discover_robots(c.session, 0.5)) != ["r1"]:
            assert time.monotonic() - t_kill < 5.0, found
        gone = time.monotonic() - t_kill
        assert gone < 5.0
        print(f"r2 gone from discovery {gone:.2f} s after kill -9")
    finally:
        c.close()
        if r2.proc.poll() is None:
            r2.terminate()


def test_sigterm_ends_a_router_with_exit_0(sites):
    b = sites.b  # the last test: site B's router goes
    line = json.loads(b.log.read_text().splitlines()[0])
    assert line["mode"] == "router" and line["listening"] == [b.endpoint] and line["connect"] == [sites.a.endpoint]
    assert {(x, p) for _, x, p in listening_sockets(b.proc.pid)} == {("127.0.0.1", b.port)}
    took = b.terminate()
    assert b.proc.returncode == 0 and took < 5.0, (b.proc.returncode, took, b.log.read_text())
