"""A fleet over Zenoh (issue 14, item 2), every part its own process on loopback: a `umm router`, three emulator
bridges (r1, r2, r3) connected to it, one `umm serve --backend zenoh --robots r1,r2,r3` driving all three through
the router, and a read-only watcher of the whole fleet on the same router (`umm serve --read-only --robots auto`:
the robots whose bridges are alive at its start).

In order: the fleet sees its three bridges; a job on each robot at once, every one done with no sensor frame lost
and each robot where it was sent, the watcher following r2; kill -9 of r3's bridge mid-job alarms r3 only (its job
cancelled) while r1's and r2's jobs finish.
"""

from __future__ import annotations

import time

import httpx
import pytest
from procs import BridgeProc, LiveServer, RouterProc, free_port

pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("fleet_zenoh")]

ROBOTS = ("r1", "r2", "r3")
TARGETS = {"r1": 0.18, "r2": -0.15, "r3": 0.1}


class Rig:
    """The processes of the module."""

    def __init__(self, router: RouterProc, bridges: dict[str, BridgeProc], fleet: LiveServer, watcher: LiveServer):
        self.router, self.bridges, self.fleet, self.watcher = router, bridges, fleet, watcher

    def robots(self) -> dict[str, dict]:
        return {r["robot"]: r for r in httpx.get(f"{self.fleet.api}/robots", timeout=5).json()}

    def status(self, robot: str) -> dict:
        return httpx.get(f"{self.fleet.api}/robots/{robot}/status", timeout=5).json()

    def wait(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            last = pred()
            if last:
                return last
            time.sleep(0.1)
        raise AssertionError(f"{what}: not within {timeout} s; robots {self.robots()}")

    def post_job(self, robot: str, moves: list[dict]) -> str:
        r = httpx.post(
            f"{self.fleet.api}/robots/{robot}/jobs", json={"moves": moves}, headers=self.fleet.headers, timeout=5
        )
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def job(self, robot: str, jid: str) -> dict:
        return httpx.get(f"{self.fleet.api}/robots/{robot}/jobs/{jid}", timeout=5).json()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet-zenoh")
    router = RouterProc(free_port(), root / "router.log").start()
    bridges = {
        # connect only: a bridge that also listened was not reached through the router (zenoh 1.10.2; PROTOCOL.md)
        r: BridgeProc(r, None, root / f"bridge-{r}.log", "--connect", router.endpoint, "--no-noise").start()
        for r in ROBOTS
    }
    zenoh = ("--backend", "zenoh", "--connect", router.endpoint, "--noise", "0")
    fleet = LiveServer(root / "fleet", *zenoh, "--robots", ",".join(ROBOTS))
    watcher = LiveServer(root / "watcher", *zenoh, "--robots", "auto", "--read-only")
    try:
        fleet.start()
        watcher.start()
        yield Rig(router, bridges, fleet, watcher)
    finally:
        for p in (watcher, fleet, *bridges.values(), router):
            try:
                p.terminate()
            except Exception:
                p.kill9()


def test_the_fleet_reaches_three_bridges_through_the_router(rig) -> None:
    def connected():
        sts = {r: rig.status(r) for r in ROBOTS}
        ok = all(s["bridge"] and s["bridge"]["connected"] and s["alarm"] is None for s in sts.values())
        return sts if ok else None

    sts = rig.wait(connected, 30, "all three bridges connected")
    assert {s["bridge"]["robot"] for s in sts.values()} == set(ROBOTS)
    assert all(s["bridge"]["sensor_frames"]["accepted"] > 0 for s in sts.values())
    # the watcher found the three bridges by their liveliness tokens and watches each, read-only
    watched = httpx.get(f"{rig.watcher.api}/robots", timeout=5).json()
    assert [w["robot"] for w in watched] == list(ROBOTS) and all(w["read_only"] for w in watched), watched
    refused = httpx.post(
        f"{rig.watcher.api}/robots/r1/jobs", json={"moves": [{"p_s_target": 0.1}]}, headers=rig.watcher.headers
    )
    assert refused.status_code == 409 and "only watches robot 'r1'" in refused.json()["detail"]["message"]


def test_a_job_on_each_robot_at_once(rig) -> None:
    before = {r: rig.status(r)["bridge"]["sensor_frames"] for r in ROBOTS}
    jobs = {r: rig.post_job(r, [{"p_s_target": TARGETS[r], "dwell_s": 0.5}]) for r in ROBOTS}

    def all_done():
        js = {r: rig.job(r, jid) for r, jid in jobs.items()}
        return js if all(j["status"] not in ("queued", "running") for j in js.values()) else None

    done = rig.wait(all_done, 45, "three jobs ended")
    assert all(j["status"] == "done" for j in done.values()), {r: j.get("error") for r, j in done.items()}
    for r in ROBOTS:
        st = rig.status(r)
        frames = st["bridge"]["sensor_frames"]
        assert frames["lost"] == before[r]["lost"], (r, before[r], frames)  # no sensor frame lost in the fleet
        state = httpx.get(f"{rig.fleet.api}/robots/{r}/state", timeout=5).json()
        assert abs(state["p_s"] - TARGETS[r]) < 3e-3, (r, state["p_s"])  # each robot went where it was sent
    # the watcher follows each robot (its estimate from that robot's own sensor frames)
    for r in ROBOTS:
        watched = httpx.get(f"{rig.watcher.api}/robots/{r}/state", timeout=5).json()
        assert abs(watched["p_s"] - TARGETS[r]) < 5e-3, (r, watched["p_s"])


def test_kill9_of_one_bridge_alarms_that_robot_only(rig) -> None:
    for r in ROBOTS:
        assert rig.status(r)["alarm"] is None
    jobs = {
        r: rig.post_job(r, [{"p_s_target": -TARGETS[r], "dwell_s": 1.5}, {"p_s_target": 0.0, "dwell_s": 0.3}])
        for r in ROBOTS
    }
    rig.wait(lambda: all(rig.status(r)["job"] is not None for r in ROBOTS), 10, "three jobs running")
    rig.bridges["r3"].kill9()
    robots = rig.wait(lambda: (x := rig.robots())["r3"]["alarm"] and x, 5, "r3 alarmed")
    assert "bridge r3 lost" in robots["r3"]["alarm"]
    assert robots["r1"]["alarm"] is None and robots["r2"]["alarm"] is None, robots
    js = rig.wait(
        lambda: (
            (d := {r: rig.job(r, j) for r, j in jobs.items()})
            and all(j["status"] not in ("queued", "running") for j in d.values())
            and d
        ),
        45,
        "jobs ended",
    )
    assert js["r3"]["status"] == "cancelled", js["r3"]
    assert js["r1"]["status"] == "done" and js["r2"]["status"] == "done", {r: js[r]["status"] for r in js}
    robots = rig.robots()
    assert robots["r1"]["alarm_unacknowledged"] is None and robots["r2"]["alarm_unacknowledged"] is None
    assert "bridge r3 lost" in robots["r3"]["alarm_unacknowledged"]
    watched = {w["robot"]: w for w in httpx.get(f"{rig.watcher.api}/robots", timeout=5).json()}
    assert watched["r3"]["alarm"] and watched["r1"]["alarm"] is None and watched["r2"]["alarm"] is None, watched
