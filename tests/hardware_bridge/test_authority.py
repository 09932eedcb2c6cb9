"""Command authority over real Zenoh (issue 11, parts 3 and 7): a rogue peer cannot move the rig.

`umm bridge --truth` (the emulator) and `umm serve --backend zenoh` as two processes on loopback, and an
independent rogue Zenoh session in the test process that publishes well-formed command frames: answering
every sensor frame (torques +3/-3 N m, stepper 0.3 m/s, and enable-off frames), then blind ones (answers 0,
sensor_epoch 0) with the engine gone. The rig's motion is measured on the emulator's truth key (the true
state, not the engine's estimate); the bridge's status and the engine's /status must name the rogue.
"""

from __future__ import annotations

import threading
import time

import pytest
from bridge_procs import Watcher, zenoh_pair_of

from hardware_bridge import protocol as P

pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("authority")]

ROBOT = "r1"
ROGUE = 0x0BADF00D


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    yield from zenoh_pair_of(tmp_path_factory, "--truth", robot=ROBOT)


class Rogue:
    """A plain Zenoh peer: reads sensors and truth, puts command frames of its own epoch on the command key."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        from hardware_bridge.bridge import zenoh_config

        self.session = zenoh.open(zenoh_config(connect=(endpoint,)))
        self.pub = self.session.declare_publisher(P.key_commands(ROBOT))
        self.mode = "off"  # "answer": answer each frame (+3/-3 N m, 0.3 m/s, plus enable off); "blind"
        self.seq = self.sent = 0
        self.truth: list[tuple[float, ...]] = []
        self._lock = threading.Lock()
        self.token = None
        self.sub = self.session.declare_subscriber(P.key_sensors(ROBOT), self._on_frame)
        self.truth_sub = self.session.declare_subscriber(P.key_truth(ROBOT), self._on_truth)

    def claim(self) -> None:
        """Also declare a commanding engine liveliness token (a would-be second engine)."""
        self.token = self.session.liveliness().declare_token(P.key_alive(ROBOT, "engine", f"{ROGUE:08x}"))

    def _put(self, answers: int, sensor_epoch: int, flags: int = P.CMD_ENABLE) -> None:
        self.seq += 1
        self.pub.put(P.CommandFrame(self.seq, answers, 3.0, -3.0, 0.3, flags, ROGUE, sensor_epoch).encode())
        self.sent += 1

    def _on_frame(self, sample) -> None:
        f = P.decode_sensors(sample.payload.to_bytes())
        if self.mode == "answer":
            self._put(f.seq, f.epoch)
            self._put(f.seq, f.epoch, flags=0)  # asks for the safe state
        elif self.mode == "blind":
            self._put(0, 0)

    def _on_truth(self, sample) -> None:
        _, _, x = P.decode_truth(sample.payload.to_bytes())
        with self._lock:
            self.truth.append((time.monotonic(), x[10], x[6], x[8]))  # t, p_s, theta_p1, theta_p2

    def window(self, t0: float, t1: float) -> list[tuple[float, ...]]:
        with self._lock:
            return [s for s in self.truth if t0 <= s[0] <= t1]

    def close(self) -> None:
        for e in (self.token, self.sub, self.truth_sub, self.pub):
            if e is not None:
                e.undeclare()
        self.session.close()


def _spread(samples: list[tuple[float, ...]], i: int) -> float:
    vals = [s[i] for s in samples]
    return max(vals) - min(vals)


def test_a_rogue_answering_every_frame_moves_the_rig_by_nothing_and_is_named(pair):
    bridge, srv = pair
    srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 30, "engine connected")
    watcher = Watcher(bridge.endpoint, ROBOT)
    rogue = Rogue(bridge.endpoint)
    try:
        before = watcher.wait_status(lambda s: s["authority"]["bound"] is not None and not s["safe_state"], 10)
        engine = srv.status()["bridge"]["authority"]["engine"]
        assert before["authority"]["bound"] == engine  # the bridge obeys the engine's token
        time.sleep(0.5)
        t0 = time.monotonic()
        rogue.mode = "answer"
        time.sleep(1.5)
        rogue.claim()  # ... and now also claims the robot with an engine token
        time.sleep(0.5)
        rogue.mode = "off"
        t1 = time.monotonic()
        during = rogue.window(t0, t1)
        # the rig at rest under its engine: 2 s of +-3 N m and 0.3 m/s would have spun the pendulums by tens of
        # rad and run the slider to the end of the rail; at rest the truth stays within sensor-noise feedback
        assert len(during) > 100, len(during)
        assert _spread(during, 1) < 1e-3, ("p_s", _spread(during, 1))
        # pendulums: the engine's own regulation moved them by up to 29 mrad here (loaded machine); the attack
        # moves them by tens of rad, so 0.1 rad still separates the two by two orders of magnitude
        assert _spread(during, 2) < 0.1 and _spread(during, 3) < 0.1, (_spread(during, 2), _spread(during, 3))
        assert rogue.sent > 200
        st = watcher.wait_status(lambda s: s["authority"]["rivals"], 3)
        refused = st["commands"]["refused"]
        assert refused["epoch"] > 150, refused  # every rogue frame: refused for its epoch
        (r,) = [r for r in st["authority"]["rivals"] if r["engine"] == f"{ROGUE:08x}"]
        assert r["frames"] > 150 and r["token"] and r["first_seen_unix"] < r["last_seen_unix"]
        assert st["authority"]["bound"] == engine and not st["safe_state"]
        assert st["safe_entries"] == before["safe_entries"]  # the enable-off frames forced nothing
        # the engine: an alarm naming the rogue, and the frames it did not send counted by epoch
        status = srv.wait_status(
            lambda s: s["alarm"] and f"second commander engine {ROGUE:08x}" in s["alarm"], 5, "alarm naming the rogue"
        )
        foreign = status["bridge"]["authority"]["foreign_commands"]
        assert foreign[f"{ROGUE:08x}"]["frames"] > 150 and engine not in foreign, foreign
        assert status["bridge"]["connected"]
    finally:
        rogue.close()
        watcher.close()


def test_forged_sensor_frames_are_refused_by_the_engine_and_alarmed(pair):
    """A stranger publishing well-formed sensor frames of its own epoch restarted the engine's estimator (58
    times for 30 frames): now they are refused while the bridge the engine follows is alive, and alarmed."""
    import zenoh

    from hardware_bridge.bridge import zenoh_config

    _, srv = pair
    before = srv.wait_status(lambda s: s["bridge"]["connected"], 30, "engine connected")["bridge"]
    session = zenoh.open(zenoh_config(connect=(pair[0].endpoint,)))
    pub = session.declare_publisher(P.key_sensors(ROBOT))
    try:
        for k in range(30):  # plausible values (at rest, gravity on the accelerometer), another epoch
            pub.put(P.SensorFrame(k, 0.01 * k, 0.0, 0.0, 0.2, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0), 0, ROGUE).encode())
            time.sleep(0.01)
        st = srv.wait_status(
            lambda s: s["bridge"]["sensor_frames"]["refused"].get("epoch", 0) >= 30, 5, "forged frames refused"
        )
        assert st["bridge"]["connections"] == before["connections"], (before, st["bridge"])  # no restart
        assert (
            st["bridge"]["connected"] and st["bridge"]["sensor_frames"]["epochs"] == before["sensor_frames"]["epochs"]
        )
        assert st["alarm"] and "forged sensor frames" in st["alarm"] and f"{ROGUE:08x}" in st["alarm"], st["alarm"]
    finally:
        pub.undeclare()
        session.close()


def test_a_second_commander_cancels_the_running_job_and_jobs_wait_for_the_acknowledgement(pair):
    import httpx

    bridge, srv = pair
    h = srv.headers
    srv.wait_status(lambda s: s["bridge"]["connected"], 30, "engine connected")
    if srv.status()["alarm_unacknowledged"]:  # an earlier test's alarm, its cause gone by now
        srv.wait_status(
            lambda s: (
                httpx.post(f"{srv.api}/alarm/ack", headers=h, timeout=5).status_code == 200
                or s["alarm_unacknowledged"] is None
            ),
            10,
            "earlier alarm acknowledged",
        )
    job = httpx.post(
        f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.05, "dwell_s": 30.0}]}, headers=h, timeout=5
    ).json()
    srv.wait_status(lambda s: s["job"] is not None and s["job"]["id"] == job["id"], 10, "job running")
    rogue = Rogue(bridge.endpoint)
    try:
        rogue.claim()  # a second engine token on the robot
        st = srv.wait_status(lambda s: s["job"] is None, 5, "the job stopped")
        ended = httpx.get(f"{srv.api}/jobs/{job['id']}", timeout=5).json()
        assert ended["status"] == "cancelled" and "second commander" in (ended["error"] or ""), ended
        assert "second commander" in st["alarm_unacknowledged"], st
        refused = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.0}]}, headers=h, timeout=5)
        assert refused.status_code == 409, refused.text
        ack = httpx.post(f"{srv.api}/alarm/ack", headers=h, timeout=5)
        assert ack.status_code == 409 and "still present" in ack.json()["detail"]["message"], ack.text
    finally:
        rogue.close()
    # the rival gone (its token withdrawn; the alarm holds 3 s after its last sign): acknowledged, jobs again
    srv.wait_status(
        lambda s: httpx.post(f"{srv.api}/alarm/ack", headers=h, timeout=5).status_code == 200,
        15,
        "acknowledged once the rival is gone",
    )
    r = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.0}]}, headers=h, timeout=5)
    assert r.status_code == 201, r.text


def test_blind_commands_with_the_engine_gone_move_nothing(pair):
    bridge, srv = pair
    watcher = Watcher(bridge.endpoint, ROBOT)
    rogue = Rogue(bridge.endpoint)
    try:
        srv.terminate()  # the engine's token goes: the bridge unbinds and goes safe
        watcher.wait_status(lambda s: s["authority"]["bound"] is None and s["safe_state"], 5)
        n0 = watcher.wait_status(lambda s: True, 1)["commands"]["refused"]["no_commander"]
        time.sleep(0.3)
        t0 = time.monotonic()
        rogue.mode = "blind"
        time.sleep(1.0)
        rogue.mode = "off"
        t1 = time.monotonic()
        during = rogue.window(t0, t1)
        assert len(during) > 50 and rogue.sent > 50
        assert _spread(during, 1) < 1e-4, ("p_s", _spread(during, 1))  # 1 s at 0.3 m/s would be 0.3 m
        st = watcher.wait_status(lambda s: s["commands"]["refused"]["no_commander"] - n0 > 50, 3)
        assert st["safe_state"] and st["commands"]["accepted"] > 0  # (the engine's, before)
    finally:
        rogue.close()
        watcher.close()
