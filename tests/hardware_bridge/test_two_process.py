"""The engine and the bridge as two processes over Zenoh on loopback (issue 6, item 5).

One `umm serve --backend zenoh` for the module; bridges are started, killed and restarted under it. In order:
a pick-and-place job through the bridge vs the same job on the in-process simulator; refused frames of a wrong
version and garbage; kill -9 of the engine -> the bridge's safe state within 50 ms; kill -9 of the bridge ->
alarm and jobs stopped within 100 ms, restart -> resume; 5 % injected sensor-frame loss; SIGTERM exits.
"""

from __future__ import annotations

import struct
import time

import httpx
import pytest
from bridge_procs import Watcher, follow_job, zenoh_pair_of
from procs import LiveServer

#: In the default suite; `pytest -m two_process` selects just these (~1 min).
# one worker: the module shares one bridge + engine pair (pytest -n)
pytestmark = [pytest.mark.two_process, pytest.mark.xdist_group("two_process")]


@pytest.fixture(scope="module")
def zenoh_pair(tmp_path_factory):
    yield from zenoh_pair_of(tmp_path_factory)


MOVES = [{"p_s_target": 0.15, "dwell_s": 0.3}, {"p_s_target": -0.1, "dwell_s": 0.3}]


def _sim_reference() -> tuple[float, float]:
    """The same job on the in-process simulator (no noise): final p_s and z_e, m."""
    from server.rigs.sim import SimRig
    from umm_engine.control.presets import get_preset
    from umm_engine.control.schedule import build_schedule
    from umm_engine.live.jobs import Move
    from umm_engine.live.supervisor import Supervisor
    from umm_engine.model.dynamics import Model
    from umm_engine.model.params import table1

    model = Model(table1())
    pre = get_preset("mpc-pi", "ours")
    sch = build_schedule("mpc-pi", model, pre, pre.policy)
    rig = SimRig(model, sch.law_at(0.0)["x_r"], noise_scale=0.0)
    sup = Supervisor(sch, model, 0.0)
    sup.start_job("ref", tuple(Move(m["p_s_target"], m["dwell_s"]) for m in MOVES), 0.0)
    k = 0
    while sup.busy and k < 6000:
        u = sup.step(k * 0.01, rig.measure())
        rig.step(u, 0.0, 0.0)
        sup.pop_events()
        k += 1
    assert sup.last_job.reports[-1].status == "done"
    return float(rig.x[10]), float(model.end_effector(rig.x)[2])


def _ack(srv) -> None:
    """The operator acknowledges the alarm once its cause is gone (POST /alarm/ack): jobs run again."""
    r = httpx.post(f"{srv.api}/alarm/ack", headers=srv.headers, timeout=5)
    assert r.status_code == 200, r.text
    assert srv.status()["alarm_unacknowledged"] is None


def test_pick_and_place_through_the_bridge_matches_the_simulator(zenoh_pair):
    _, srv = zenoh_pair
    st = srv.wait_status(lambda s: s["bridge"]["connected"], 20, "bridge connected")
    assert st["backend"] == "zenoh" and st["bridge"]["robot"] == "r1" and st["bridge"]["alarm"] is None
    job = srv.run_job(MOVES)
    assert job["status"] == "done", (job.get("error"), [r.get("reason") for r in job["reports"]])
    state = httpx.get(f"{srv.api}/state", timeout=5).json()
    p_s_ref, z_ref = _sim_reference()
    assert abs(state["p_s"] - p_s_ref) < 2e-3, (state["p_s"], p_s_ref)
    assert abs(state["z_e"] - z_ref) < 2e-3, (state["z_e"], z_ref)
    st = srv.status()
    frames = st["bridge"]["sensor_frames"]
    assert frames["accepted"] > 300 and sum(frames["refused"].values()) == 0
    # bench_bridge measures the real figure (0.01 % quiet); 5 % is ~5x what a loaded 2-core box showed on a
    # slow day (issue 17: 1.26 % in the service test), a margin for a machine 3x slower under the suite's load
    assert st["loop"]["miss_ratio"] < 0.05


def test_a_read_only_engine_watches_the_robot_another_engine_drives(zenoh_pair, tmp_path):
    bridge, srv = zenoh_pair
    watcher = LiveServer(
        tmp_path / "watch",
        "--backend",
        "zenoh",
        "--robot",
        "r1",
        "--connect",
        bridge.endpoint,
        "--read-only",
        "--console-port",
        "0",
    )
    watcher.start()
    try:
        st = watcher.wait_status(lambda s: s["bridge"]["connected"], 20, "watcher connected")
        assert st["read_only"] and st["bridge"]["read_only"]
        refused = httpx.post(f"{watcher.api}/jobs", json={"moves": MOVES}, headers=watcher.headers, timeout=5)
        assert refused.status_code == 409 and "only watches robot 'r1'" in refused.json()["detail"]["message"]
        assert httpx.post(f"{watcher.api}/stop", headers=watcher.headers, timeout=5).status_code == 409
        seen, mine, theirs = follow_job(srv, watcher, 0.12)
        # the watcher saw the motion, with the driving engine's torques, and agrees on where the rig ended
        assert max(s["p_s"] for s in seen) > 0.11, [round(s["p_s"], 3) for s in seen[::10]]
        assert max(abs(s["tau_p1"]) for s in seen) > 1e-3
        assert abs(theirs["p_s"] - mine["p_s"]) < 1e-3, (theirs["p_s"], mine["p_s"])
        assert abs(theirs["p_mz"] - mine["p_mz"]) < 1e-3 and abs(theirs["alpha_m"] - mine["alpha_m"]) < 1e-3
        b = watcher.status()["bridge"]
        assert b["commands_sent"] == 0 and b["commands_seen"] > 100, b
        assert srv.status()["bridge"]["connected"]  # the driving engine never noticed the watcher
    finally:
        watcher.terminate()


def test_wrong_version_garbage_and_nan_frames_are_refused_and_counted(zenoh_pair):
    from hardware_bridge import protocol as P

    bridge, srv = zenoh_pair
    w = Watcher(bridge.endpoint, "r1")
    try:
        time.sleep(0.5)  # let the peers meet
        good = P.SensorFrame(0, 0.0, 0.0, 0.0, 0.0, (0.0, 9.81, 0.0), (0.0, 0.0, 0.0)).encode()
        bad_version = bytes([P.VERSION + 1]) + good[1:]
        nan = bytearray(good)
        struct.pack_into("<d", nan, 12 + 8 * 3, float("nan"))  # p_s (after the 12-byte header, t_rig, thetas)
        for _ in range(5):
            w.pub.put(bad_version)
            w.pub.put(b"\x01\x01garbage")
            w.pub.put(bytes(nan))
        refused = srv.wait_status(
            lambda s: (
                s["bridge"]["sensor_frames"]["refused"]["version"] >= 5
                and s["bridge"]["sensor_frames"]["refused"]["malformed"] >= 5
                and s["bridge"]["sensor_frames"]["refused"]["invalid"] >= 5
            ),
            5,
            "refusals counted",
        )
        assert refused["bridge"]["sensor_frames"]["accepted"] > 0
        # the refused frames never reached the controller: the loop keeps running on the bridge's frames
        srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 5, "still connected")
    finally:
        w.close()


def test_kill9_of_the_bridge_alarms_and_stops_jobs_then_resumes(zenoh_pair):
    bridge, srv = zenoh_pair
    srv.wait_status(lambda s: s["bridge"]["connected"], 20, "connected")
    job = httpx.post(
        f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.2, "dwell_s": 2.0}]}, headers=srv.headers, timeout=5
    ).json()
    srv.wait_status(lambda s: s["job"] is not None, 5, "job running")
    t_kill = bridge.kill9()
    st = srv.wait_status(lambda s: s["alarm"] is not None and not s["bridge"]["connected"], 2, "alarm")
    detect = st["bridge"]["lost_at_monotonic"] - t_kill
    # The 100 ms is the behaviour. kill -9 closes the socket, so the liveliness token goes at once; the
    # 80 ms frame silence is the fallback. The loop's own work per tick is ~1 ms at SCHED_FIFO (step p99
    # 0.9-1.4 ms in /status here), so a 3x slower machine adds ~3 ms: the margin is >= 15 ms either way.
    assert detect < 0.1, f"lost bridge noticed {detect * 1e3:.0f} ms after kill -9"
    assert "bridge r1 lost" in st["alarm"] and st["bridge"]["alarm"] == st["alarm"]
    j = httpx.get(f"{srv.api}/jobs/{job['id']}", timeout=5).json()
    deadline = time.monotonic() + 3
    while j["status"] in ("queued", "running") and time.monotonic() < deadline:
        time.sleep(0.05)
        j = httpx.get(f"{srv.api}/jobs/{job['id']}", timeout=5).json()
    assert j["status"] == "cancelled", j
    bridge.start()
    st = srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 20, "resumed")
    assert st["bridge"]["connections"] >= 2 and st["bridge"]["sensor_frames"]["epochs"] >= 1
    # nothing starts by itself after an alarm: a job is refused until the operator acknowledges
    assert st["alarm_unacknowledged"] is not None and "bridge r1 lost" in st["alarm_unacknowledged"], st
    refused = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.1}]}, headers=srv.headers, timeout=5)
    assert refused.status_code == 409 and "acknowledge" in refused.json()["detail"]["message"], refused.text
    _ack(srv)
    job = srv.run_job(MOVES)
    assert job["status"] == "done", (job.get("error"), [r.get("reason") for r in job["reports"]])


def test_kill9_of_the_engine_puts_the_rig_in_its_safe_state_within_50_ms(zenoh_pair):
    bridge, srv = zenoh_pair
    srv.wait_status(lambda s: s["bridge"]["connected"], 20, "connected")
    w = Watcher(bridge.endpoint, "r1")
    try:
        w.wait_status(lambda s: not s["safe_state"], 5)
        srv.kill9()
        st = w.wait_status(lambda s: s["safe_state"], 3)
        assert st["safe_after_command_s"] <= 0.05 + 1e-3, st
        srv.start()  # resume: the engine returns and commands again
        srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 30, "engine back")
        w.wait_status(lambda s: not s["safe_state"], 5)
    finally:
        w.close()


def test_five_percent_frame_loss_keeps_the_loop_stable(zenoh_pair):
    bridge, srv = zenoh_pair
    bridge.terminate()
    bridge.start("--drop-rate", "0.05", "--seed", "3")
    srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 20, "bridge with loss")
    _ack(srv)
    job = srv.run_job(MOVES)
    assert job["status"] == "done", (job.get("error"), [r.get("reason") for r in job["reports"]])
    st = srv.status()
    frames = st["bridge"]["sensor_frames"]
    assert frames["lost"] > 0.02 * frames["accepted"] / 2, frames  # the loss was seen and counted
    # typically 0.2-0.4 mm; once in ~15 runs on a loaded machine a move ended past 1 mm: the 2 mm bound
    assert all(r["final_error_mm"] < 2.0 for r in job["reports"]), [r["final_error_mm"] for r in job["reports"]]
    assert st["alarm"] is None


def test_a_frozen_bridge_is_noticed_by_its_missing_frames_within_100_ms_and_resumes(zenoh_pair):
    bridge, srv = zenoh_pair
    before = srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 20, "connected")["bridge"][
        "connections"
    ]
    t_stop = bridge.freeze()  # liveliness would tell only after the 1 s link lease: the frames must
    try:
        st = srv.wait_status(lambda s: s["alarm"] is not None, 2, "alarm")
        detect = st["bridge"]["lost_at_monotonic"] - t_stop
        assert "no sensor frame for" in st["alarm"], st["alarm"]
        # 80 ms of silence + the tick that sees it (ticks every 10 ms, 5 ms grace): 75-90 ms after SIGSTOP
        # (the last frame left up to 10 ms before it). Wall-clock waiting, not computation: a 3x slower machine
        # adds ~3 ms of tick work (SCHED_FIFO), inside the 10 ms left to the 100 ms.
        assert detect < 0.1, f"frozen bridge noticed {detect * 1e3:.0f} ms after SIGSTOP"
    finally:
        bridge.thaw()
    st = srv.wait_status(lambda s: s["bridge"]["connected"] and s["alarm"] is None, 20, "resumed after SIGCONT")
    assert st["bridge"]["connections"] == before + 1  # the estimator restarted from the returning frames
    _ack(srv)


def test_sigterm_exits_promptly(zenoh_pair):
    bridge, srv = zenoh_pair
    assert bridge.terminate() < 5.0
    assert srv.terminate() < 10.0
