"""The operator service as users run it: `umm serve` in a subprocess, httpx and a WebSocket client over loopback."""

from __future__ import annotations

import asyncio
import json
import math
import time

import httpx
import numpy as np
import pytest
import websockets

from umm_engine.sim.run import CSV_COLUMNS, read_csv_columns

#: A controller change or retune designs over the whole travel in a worker process: seconds on a quiet machine,
#: seen past httpx's default 5 s with the machine loaded (load 8-13 on 2 cores). What it waits for is a verdict.
DESIGN_WAIT_S = 120.0

pytestmark = pytest.mark.xdist_group("service")  # one worker: the module shares one server (pytest -n)


def _wait(predicate, timeout: float, step: float = 0.1):
    """Poll until predicate() is truthy (returns it) or fail after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(step)
    raise AssertionError(f"condition not met within {timeout} s")


def _job_ended(srv, jid: str):
    job = httpx.get(f"{srv.api}/jobs/{jid}").json()
    return job if job["status"] in ("done", "failed", "cancelled") else None


def test_pick_and_place_job_reaches_each_target_and_is_recorded(shared_server) -> None:
    srv = shared_server
    targets = [0.12, -0.18, 0.05]
    body = {"moves": [{"p_s_target": p, "dwell_s": 0.5, "max_speed": 0.3} for p in targets], "name": "three"}
    r = httpx.post(f"{srv.api}/jobs", json=body, headers=srv.headers)
    assert r.status_code == 201, r.text
    jid = r.json()["id"]
    assert r.json()["status"] in ("queued", "running")
    job = _wait(lambda: _job_ended(srv, jid), 60.0, 0.25)
    assert job["status"] == "done", job
    for rep, p in zip(job["reports"], targets, strict=True):
        assert rep["status"] == "done" and rep["p_s_target"] == p
        assert rep["final_error_mm"] < 1.0, rep
        assert 0 < rep["arrival_time_s"] < 15.0
    run = _wait(
        lambda: (lambda x: x if x["status"] == "done" else None)(httpx.get(f"{srv.api}/runs/{job['run_id']}").json()),
        10.0,
    )
    assert run["job_id"] == jid and run["metrics"]["run"]["samples"] == run["samples"] > 100
    csv = httpx.get(f"{srv.api}/runs/{job['run_id']}/data.csv")
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    cols = read_csv_columns(csv.text)
    assert list(cols)[: len(CSV_COLUMNS)] == list(CSV_COLUMNS)
    assert len(cols["t"]) == run["samples"] and cols["t"][0] == 0.0
    assert np.allclose(np.diff(cols["t"]), 0.01, atol=1e-6)
    # In the recorded samples: the slider is within 1 mm of each target in turn, at the end of each move.
    for rep in job["reports"]:
        t_done = rep["t_start"] + rep["duration_s"] - job["reports"][0]["t_start"]
        i = int(np.argmin(np.abs(cols["t"] - t_done)))
        assert abs(cols["p_s"][i] - rep["p_s_target"]) < 1e-3
    assert abs(httpx.get(f"{srv.api}/state").json()["p_s"] - targets[-1]) < 1e-3


def test_the_moves_can_be_input_shaped_and_the_shaper_kept_over_a_retune(shared_server) -> None:
    srv = shared_server
    put = lambda body: httpx.put(f"{srv.api}/controller", json=body, headers=srv.headers, timeout=DESIGN_WAIT_S)  # noqa: E731
    r = put({"name": "mpc-pi", "preset": "ours", "shaper": "zvd"})
    assert r.status_code == 200, r.text
    assert r.json()["shaper"] == "zvd" and httpx.get(f"{srv.api}/controller").json()["shaper"] == "zvd"
    r = httpx.patch(f"{srv.api}/tuning", json={"K_pi": [0.0, 30.0]}, headers=srv.headers, timeout=DESIGN_WAIT_S)
    assert r.status_code == 200, r.text
    assert httpx.get(f"{srv.api}/controller").json()["shaper"] == "zvd"  # a retune keeps the shaper
    bad = put({"name": "mpc-pi", "preset": "ours", "shaper": "zz"})
    assert bad.status_code == 422 and bad.json()["detail"]["field"] == "shaper", bad.text
    assert httpx.get(f"{srv.api}/controller").json()["shaper"] == "zvd"  # a refusal changes nothing
    r = put({"name": "mpc-pi", "preset": "ours"})
    assert r.status_code == 200 and r.json()["shaper"] is None


def test_bad_jobs_are_refused_with_the_field_named_and_nothing_queued(shared_server) -> None:
    srv = shared_server
    before = len(httpx.get(f"{srv.api}/jobs").json())
    cases = [
        ({"moves": [{"p_s_target": 0.5}]}, "moves[0].p_s_target"),
        ({"moves": [{"p_s_target": 0.1}, {"p_s_target": 0.1, "dwell_s": -1}]}, "moves[1].dwell_s"),
        ({"moves": [{"p_s_target": 0.1, "max_speed": 0}]}, "moves[0].max_speed"),
        ({"moves": []}, "moves"),
        ({"moves": [{"p_s_target": 0.1, "speed": 1}]}, "moves[0].speed"),
    ]
    for body, field in cases:
        r = httpx.post(f"{srv.api}/jobs", json=body, headers=srv.headers)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["detail"]["field"] == field, r.text
        assert field.split(".")[-1].split("[")[0] in r.json()["detail"]["message"]
    # NaN is not JSON, but Python clients send it: refused, not parsed into the queue.
    r = httpx.post(
        f"{srv.api}/jobs",
        content='{"moves": [{"p_s_target": NaN}]}',
        headers={**srv.headers, "content-type": "application/json"},
    )
    assert r.status_code == 422, r.text
    r = httpx.post(f"{srv.api}/jobs", content="not json", headers={**srv.headers, "content-type": "application/json"})
    assert r.status_code == 422
    assert len(httpx.get(f"{srv.api}/jobs").json()) == before
    assert httpx.get(f"{srv.api}/jobs/job-99999").status_code == 404
    assert httpx.get(f"{srv.api}/runs/run-99999").status_code == 404
    r = httpx.put(f"{srv.api}/controller", json={"name": "pid"}, headers=srv.headers)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "name"


def test_state_changes_need_the_token_reads_do_not(shared_server) -> None:
    srv = shared_server
    job = {"moves": [{"p_s_target": 0.0}]}
    assert httpx.post(f"{srv.api}/jobs", json=job).status_code == 401
    r = httpx.post(f"{srv.api}/jobs", json=job, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert "Authorization" in r.json()["detail"]["message"]
    for method, path in [
        ("patch", "/tuning"),
        ("put", "/controller"),
        ("post", "/stop"),
        ("post", "/disturbance"),
        ("delete", "/jobs/job-00001"),
        ("post", "/lease"),
    ]:
        assert httpx.request(method.upper(), f"{srv.api}{path}", json={}).status_code == 401, path
    for path in ("/status", "/state", "/jobs", "/runs", "/controller", "/tuning", "/lease"):
        assert httpx.get(f"{srv.api}{path}").status_code == 200, path
    assert httpx.get(f"{srv.url}/openapi.json").json()["info"]["title"] == "UMM Operator"


def test_control_lease_one_holder_at_a_time(shared_server) -> None:
    srv = shared_server
    h = srv.headers
    r = httpx.post(f"{srv.api}/lease", json={"holder": "alice", "ttl_s": 30}, headers=h)
    assert r.status_code == 201, r.text
    lease = r.json()["lease_id"]
    try:
        assert httpx.get(f"{srv.api}/status").json()["lease"]["holder"] == "alice"
        # Another operator with the token but without the lease: 409 naming the holder.
        r = httpx.post(f"{srv.api}/disturbance", json={"pendulum": 1, "torque": 0.1}, headers=h)
        assert r.status_code == 409 and r.json()["detail"]["holder"] == "alice"
        assert "alice" in r.json()["detail"]["message"]
        r = httpx.post(f"{srv.api}/lease", json={"holder": "bob"}, headers=h)
        assert r.status_code == 409 and r.json()["detail"]["holder"] == "alice"
        r = httpx.post(
            f"{srv.api}/disturbance", json={"pendulum": 1, "torque": 0.1}, headers={**h, "X-UMM-Lease": "forged"}
        )
        assert r.status_code == 409
        r = httpx.post(
            f"{srv.api}/disturbance", json={"pendulum": 1, "torque": 0.1}, headers={**h, "X-UMM-Lease": lease}
        )
        assert r.status_code == 200, r.text
        assert httpx.post(f"{srv.api}/lease/{lease}/renew", json={"ttl_s": 1}, headers=h).status_code == 200
        time.sleep(1.3)  # expired: the token alone suffices again
        assert httpx.get(f"{srv.api}/lease").json()["lease"] is None
        assert httpx.post(f"{srv.api}/lease/{lease}/renew", json={"ttl_s": 5}, headers=h).status_code == 404
        lease = httpx.post(f"{srv.api}/lease", json={"holder": "bob", "ttl_s": 30}, headers=h).json()["lease_id"]
        assert httpx.delete(f"{srv.api}/lease/{lease}", headers=h).status_code == 200
        lease = None
        assert httpx.post(f"{srv.api}/disturbance", json={"pendulum": 2, "torque": 0.1}, headers=h).status_code == 200
    finally:
        if lease:
            httpx.delete(f"{srv.api}/lease/{lease}", headers=h)


def test_unstable_tuning_is_refused_and_the_loop_keeps_running(shared_server) -> None:
    srv = shared_server
    h = srv.headers
    assert (
        httpx.put(
            f"{srv.api}/controller", json={"name": "mpc-pi", "preset": "ours"}, headers=h, timeout=DESIGN_WAIT_S
        ).status_code
        == 200
    )
    before = httpx.get(f"{srv.api}/tuning").json()
    ticks0 = httpx.get(f"{srv.api}/status").json()["loop"]["ticks"]
    # A slider PI far too stiff for Ts = 0.01 s: the closed loop is unstable everywhere.
    r = httpx.patch(f"{srv.api}/tuning", json={"K_pi": [40.0, 20000.0]}, headers=h, timeout=DESIGN_WAIT_S)
    assert r.status_code == 409, r.text
    d = r.json()["detail"]
    assert d["field"] == "tuning" and d["max_spectral_radius"] >= 1.0
    assert d["unstable"] and all(p["spectral_radius"] >= 1.0 for p in d["unstable"])
    assert all(m["abs"] >= 1.0 for p in d["unstable"] for m in p["modes"]) and d["unstable"][0]["modes"]
    assert httpx.get(f"{srv.api}/tuning").json() == before
    time.sleep(0.3)
    st = httpx.get(f"{srv.api}/status").json()
    assert st["loop"]["running"] and st["loop"]["ticks"] > ticks0 + 10
    # Ill-formed values: 422 naming the field.
    for body, field in [
        ({"R": [1.0]}, "R"),
        ({"Q": [1.0] * 9 + [-1.0]}, "Q"),
        ({"Np": 3, "Nc": 4}, "Nc"),
        ({"Qz": [1, 1, 1]}, "Qz"),
        ({}, "body"),
    ]:
        r = httpx.patch(f"{srv.api}/tuning", json=body, headers=h, timeout=DESIGN_WAIT_S)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["detail"]["field"] == field, r.text
    # A sound change: dry run reports without applying, then it is applied.
    r = httpx.patch(f"{srv.api}/tuning?dry_run=true", json={"K_pi": [30.0, 50.0]}, headers=h, timeout=DESIGN_WAIT_S)
    assert r.status_code == 200 and r.json()["applied"] is False and r.json()["check"]["stable"]
    assert httpx.get(f"{srv.api}/tuning").json() == before
    r = httpx.patch(f"{srv.api}/tuning", json={"K_pi": [30.0, 50.0]}, headers=h, timeout=DESIGN_WAIT_S)
    assert r.status_code == 200 and r.json()["applied"] is True
    now = httpx.get(f"{srv.api}/tuning").json()
    assert now["values"]["K_pi"] == [30.0, 50.0] and now["preset"] == "ours+tuned"
    assert httpx.get(f"{srv.api}/status").json()["controller"]["preset"] == "ours+tuned"


def test_retuning_mid_job_is_bumpless(shared_server) -> None:
    srv = shared_server
    h = srv.headers
    r = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": -0.1, "dwell_s": 2.0}]}, headers=h)
    jid = r.json()["id"]
    time.sleep(1.0)
    t_switch = httpx.get(f"{srv.api}/state").json()["t"]
    assert (
        httpx.put(
            f"{srv.api}/controller", json={"name": "lqr-i", "preset": "ours"}, headers=h, timeout=DESIGN_WAIT_S
        ).status_code
        == 200
    )
    job = _wait(lambda: _job_ended(srv, jid), 40.0, 0.25)
    assert job["status"] == "done", job
    run = _wait(
        lambda: (lambda x: x if x["status"] == "done" else None)(httpx.get(f"{srv.api}/runs/{job['run_id']}").json()),
        10.0,
    )
    cols = read_csv_columns(httpx.get(f"{srv.api}/runs/{run['id']}/data.csv").text)
    du = np.abs(np.diff(cols["f_s"]))
    # The largest sample-to-sample change of the slider force near the switch is no bigger than elsewhere.
    t0 = t_switch - (job["reports"][0]["t_start"])
    near = (cols["t"][1:] > t0 - 0.2) & (cols["t"][1:] < t0 + 0.6)
    assert near.any()
    assert du[near].max() <= max(1.5 * du[~near].max(), 0.5), (du[near].max(), du[~near].max())


def test_disturbance_stop_and_cancel(shared_server) -> None:
    srv = shared_server
    h = srv.headers
    r = httpx.post(f"{srv.api}/disturbance", json={"pendulum": 2, "torque": 0.5, "duration_s": 0.5}, headers=h)
    assert r.status_code == 200
    seen = _wait(lambda: httpx.get(f"{srv.api}/state").json()["tau_d2"] == 0.5, 2.0, 0.02)
    assert seen
    assert httpx.post(f"{srv.api}/disturbance", json={"pendulum": 3, "torque": 0.5}, headers=h).status_code == 422
    a = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.25, "max_speed": 0.05}]}, headers=h).json()
    b = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": -0.25}]}, headers=h).json()
    c = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.0}]}, headers=h).json()
    _wait(lambda: httpx.get(f"{srv.api}/jobs/{a['id']}").json()["status"] == "running", 30.0)
    r = httpx.delete(f"{srv.api}/jobs/{c['id']}", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert httpx.delete(f"{srv.api}/jobs/{c['id']}", headers=h).status_code == 409
    time.sleep(1.0)
    r = httpx.post(f"{srv.api}/stop", headers=h)
    assert r.status_code == 200, r.text
    assert _job_ended(srv, a["id"])["status"] == "cancelled"
    assert _wait(lambda: _job_ended(srv, b["id"]), 3.0)["status"] == "cancelled"
    time.sleep(1.5)
    p1 = httpx.get(f"{srv.api}/state").json()["p_s"]
    time.sleep(1.0)
    st = httpx.get(f"{srv.api}/state").json()
    assert abs(st["p_s"] - p1) < 1e-3 and abs(st["dp_s"]) < 0.01  # held
    assert httpx.get(f"{srv.api}/status").json()["job"] is None


def test_telemetry_decimates_per_client_and_a_stalled_client_slows_nobody(shared_server) -> None:
    srv = shared_server
    ws_url = srv.api.replace("http://", "ws://") + "/telemetry"

    async def scenario() -> tuple[list[dict], list[dict]]:
        # close_timeout: a client that stops reading sees the server's close frame only behind its unread
        # frames, so its close waited the default 10 s each (30 s of this test); the server closes at once.
        async with (
            websockets.connect(f"{ws_url}?rate=100", max_size=None, close_timeout=1) as fast,
            websockets.connect(f"{ws_url}?rate=10", close_timeout=1) as slow,
            websockets.connect(f"{ws_url}?rate=100", max_size=2**20, close_timeout=1) as stalled,
        ):
            head = json.loads(await fast.recv())
            assert head["signals"][: len(CSV_COLUMNS)] == list(CSV_COLUMNS)
            await slow.recv()
            await stalled.recv()
            fast_frames, slow_frames = [], []

            async def read(ws, out, seconds):
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    out.append(json.loads(await asyncio.wait_for(ws.recv(), 2.0)))

            # `stalled` is never read during these 3 s: its frames pile up in its own buffers only.
            await asyncio.gather(read(fast, fast_frames, 3.0), read(slow, slow_frames, 3.0))
            return fast_frames, slow_frames

    # The reference: this server's own miss rate on this machine right now, over as long a window, no clients.
    ref0 = httpx.get(f"{srv.api}/status").json()["loop"]
    time.sleep(3.0)
    ticks0 = httpx.get(f"{srv.api}/status").json()["loop"]
    fast, slow = asyncio.run(scenario())
    ticks1 = httpx.get(f"{srv.api}/status").json()["loop"]
    assert 150 <= len(fast) <= 320, len(fast)  # ~100 Hz asked; sleep granularity costs some
    assert 20 <= len(slow) <= 35, len(slow)
    seqs = [f["seq"] for f in fast]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(math.isfinite(f["p_s"]) for f in fast)
    ref_ratio = _miss_ratio(ref0, ticks0)
    ratio = _miss_ratio(ticks0, ticks1)
    # A client that slowed the loop (a blocking send, buffers filling under the GIL) costs whole runs of ticks
    # (a blocked loop misses every tick it skips). A busy or slow machine raises both windows alike: on a day
    # 2.5x slower with the rest of the suite running, 1.26 % was seen where a quiet machine gives 0. The bound,
    # three times the reference plus 2 %, holds that day with margin and still fails a loop stalled ~0.1 s.
    assert ratio <= 3 * ref_ratio + 0.02, (ratio, ref_ratio, ticks1)
    with pytest.raises(
        websockets.exceptions.InvalidStatus if hasattr(websockets.exceptions, "InvalidStatus") else Exception
    ):
        asyncio.run(_connect_once(f"{ws_url}?rate=1000"))


def _miss_ratio(before: dict, after: dict) -> float:
    """Deadline misses per tick between two /status loop blocks (skipped ticks count as misses)."""
    ticks = after["ticks"] - before["ticks"]
    return (after["deadline_misses"] - before["deadline_misses"]) / max(ticks, 1)


async def _connect_once(url: str) -> None:
    async with websockets.connect(url) as ws:
        await ws.recv()
        await ws.recv()


def test_kill9_keeps_runs_and_restarts_safe(live_server) -> None:
    srv = live_server
    h = srv.headers
    first = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.05}]}, headers=h).json()
    done = _wait(lambda: _job_ended(srv, first["id"]), 30.0)
    assert done["status"] == "done"
    _wait(lambda: httpx.get(f"{srv.api}/runs/{done['run_id']}").json()["status"] == "done", 5.0)
    second = httpx.post(
        f"{srv.api}/jobs", json={"moves": [{"p_s_target": -0.25, "max_speed": 0.05, "dwell_s": 5}]}, headers=h
    ).json()
    _wait(lambda: httpx.get(f"{srv.api}/jobs/{second['id']}").json()["status"] == "running", 10.0)
    time.sleep(3.0)
    t_kill = httpx.get(f"{srv.api}/state").json()["t"]
    started = httpx.get(f"{srv.api}/jobs/{second['id']}").json()["reports"][0]["t_start"]
    srv.restart()
    runs = {r["job_id"]: r for r in httpx.get(f"{srv.api}/runs").json()}
    assert runs[first["id"]]["status"] == "done" and runs[first["id"]]["samples"] > 50
    r2 = runs[second["id"]]
    assert r2["status"] == "interrupted"
    recorded = r2["samples"] * 0.01
    assert recorded >= (t_kill - started) - 1.0, (recorded, t_kill - started)  # at most ~1 s lost
    cols = read_csv_columns(httpx.get(f"{srv.api}/runs/{r2['id']}/data.csv").text)
    assert len(cols["t"]) >= r2["samples"] - 1
    job2 = httpx.get(f"{srv.api}/jobs/{second['id']}").json()
    assert job2["status"] == "failed" and "restart" in job2["error"]
    st = httpx.get(f"{srv.api}/status").json()
    assert st["job"] is None and st["recovered_after_restart"] == {"jobs": 1, "runs": 1}
    assert abs(httpx.get(f"{srv.api}/state").json()["p_s"]) < 1e-3  # the rig restarts at rest, at home
    exit_s = srv.terminate()
    assert exit_s < 10.0
