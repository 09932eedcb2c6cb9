"""A running `umm serve` against hostile and clumsy requests (issue 11): each gets its 4xx naming the field, the
value and what is allowed, and leaves the running system as it was: the loop still ticks, the controller and
tuning unchanged, nothing queued, and a valid job afterwards still runs to done.
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest

pytestmark = pytest.mark.xdist_group("hostile")  # one worker: the module shares one server (pytest -n)


def _post_raw(srv, path: str, raw: str, method: str = "POST", headers: dict | None = None) -> httpx.Response:
    """A request whose JSON body is sent byte for byte (lone surrogates stay JSON escapes)."""
    return httpx.request(
        method,
        f"{srv.api}{path}",
        content=raw.encode(),
        timeout=10,
        headers={**srv.headers, "Content-Type": "application/json", **(headers or {})},
    )


def _unchanged(srv, before: dict) -> None:
    """The loop runs and ticks on, no job queued or running, controller and tuning as before."""
    st = srv.status()
    assert st["loop"]["running"] and st["loop"]["ticks"] > before["status"]["loop"]["ticks"], st["loop"]
    assert st["queued_jobs"] == [] and st["job"] is None, st
    assert st["loop"]["failures"] == before["status"]["loop"]["failures"], st["loop"]
    assert httpx.get(f"{srv.api}/tuning").json()["values"] == before["tuning"]["values"]
    assert httpx.get(f"{srv.api}/controller").json()["name"] == before["controller"]["name"]


def _snapshot(srv) -> dict:
    return {
        "status": srv.status(),
        "tuning": httpx.get(f"{srv.api}/tuning").json(),
        "controller": httpx.get(f"{srv.api}/controller").json(),
    }


def _job_ends(srv, job_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{srv.api}/jobs/{job_id}").json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not end within {timeout} s: {job}")


@pytest.mark.parametrize(
    "move, field, allowed",
    [
        ({"p_s_target": 0.1, "max_speed": 1e-100}, "moves[0].max_speed", "0.001"),  # overflowed the planner: loop died
        ({"p_s_target": 0.1, "max_speed": 0.31}, "moves[0].max_speed", "0.3"),
        ({"p_s_target": 0.1, "dwell_s": -1}, "moves[0].dwell_s", "0"),
        ({"p_s_target": 0.1, "dwell_s": 1e9}, "moves[0].dwell_s", "3600"),
        ({"p_s_target": 0.4}, "moves[0].p_s_target", "0.295"),
        ({"p_s_target": "0.1"}, "moves[0].p_s_target", "number"),  # strict: no coercion from a string
        ({"p_s_target": True}, "moves[0].p_s_target", "number"),
        ({"p_s_target": None}, "moves[0].p_s_target", "number"),
    ],
)
def test_a_bad_move_gets_422_naming_field_value_and_bound(shared_server, move, field, allowed) -> None:
    srv = shared_server
    before = _snapshot(srv)
    r = httpx.post(f"{srv.api}/jobs", json={"moves": [move]}, headers=srv.headers, timeout=10)
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["field"] == field and allowed in d["message"], d
    assert repr(move[field.split(".")[-1]]) in d["message"] or str(move[field.split(".")[-1]]) in d["message"], d
    _unchanged(srv, before)


@pytest.mark.parametrize(
    "path, method, raw, field",
    [
        ("/jobs", "POST", '{"moves":[{"p_s_target":0}],"name":"\\ud800"}', "name"),
        ("/jobs", "POST", '{"moves":[{"p_s_target":0}],"name":"ok \\udfff end"}', "name"),
        ("/controller", "PUT", '{"name":"\\ud800"}', "name"),
        ("/lease", "POST", '{"holder":"\\ud800"}', "holder"),
        ("/disturbance", "POST", '{"pendulum":true,"torque":0.1}', "pendulum"),
        ("/tuning", "PATCH", '{"Np":3.0}', "Np"),
        ("/tuning", "PATCH", '{"R":["1","1","1"]}', "R[0]"),
        ("/datasets/nope/fit", "POST", '{"effects":["pendulum_coulomb_friction"],"model":"\\ud800"}', "model"),
    ],
)
def test_lone_surrogates_and_lax_types_get_a_4xx_never_a_500(shared_server, path, method, raw, field) -> None:
    srv = shared_server
    before = _snapshot(srv)
    r = _post_raw(srv, path, raw, method)
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    body = r.json()  # the answer is valid JSON, the offending text escaped
    if r.status_code == 422:
        assert body["detail"]["field"] == field, body
    _unchanged(srv, before)


def test_undecodable_path_ids_are_404(shared_server) -> None:
    srv = shared_server
    for path in ("/jobs/%ED%A0%80", "/runs/%FF%FE", "/jobs/%00"):
        r = httpx.get(f"{srv.api}{path}", timeout=10)
        assert r.status_code in (404, 422), (path, r.status_code, r.text)
        r.json()


def test_input_bounds_that_cannot_hold_the_rig_are_refused_like_unstable_gains(shared_server) -> None:
    srv = shared_server
    before = _snapshot(srv)
    for dry in ("true", "false"):
        r = httpx.patch(
            f"{srv.api}/tuning?dry_run={dry}", json={"u_max": [1e-9, 1e-9, 1e-9]}, headers=srv.headers, timeout=60
        )
        assert r.status_code == 409, r.text
        d = r.json()["detail"]
        assert d["field"] == "u_max" and "cannot hold" in d["message"], d
        assert {x["input"] for x in d["saturation"]} == {"tau_p1", "tau_p2", "f_s"}, d
    # just enough torque to hold the pendulums, but no headroom for the slider's fastest move
    r = httpx.patch(f"{srv.api}/tuning?dry_run=true", json={"u_max": [3.0, 3.0, 2.0]}, headers=srv.headers, timeout=60)
    assert r.status_code == 409 and [x["input"] for x in r.json()["detail"]["saturation"]] == ["f_s"], r.text
    _unchanged(srv, before)


def test_a_change_sent_before_someone_took_the_lease_is_not_applied_under_it(shared_server) -> None:
    """The lease is checked when the change is applied in the loop, not only on arrival."""
    srv = shared_server
    before = _snapshot(srv)
    new_r = [2 * v for v in before["tuning"]["values"]["R"]]
    out: dict = {}

    def retune() -> None:  # no lease held when it arrives: passes the arrival check, then designs for ~0.5 s
        out["r"] = httpx.patch(f"{srv.api}/tuning", json={"R": new_r}, headers=srv.headers, timeout=60)

    th = threading.Thread(target=retune)
    th.start()
    time.sleep(0.05)
    lease = httpx.post(f"{srv.api}/lease", json={"holder": "alice", "ttl_s": 30}, headers=srv.headers).json()
    try:
        th.join(60)
        r = out["r"]
        assert r.status_code == 409 and "alice" in r.json()["detail"]["message"], r.text
        assert r.json()["detail"]["field"] == "X-UMM-Lease", r.text
        assert httpx.get(f"{srv.api}/tuning").json()["values"]["R"] == before["tuning"]["values"]["R"]
    finally:
        httpx.delete(f"{srv.api}/lease/{lease['lease_id']}", headers=srv.headers)
    _unchanged(srv, before)


def test_stop_never_waits_behind_design_work_and_design_requests_are_bounded(shared_server) -> None:
    srv = shared_server
    before = _snapshot(srv)
    codes: list[int] = []
    lock = threading.Lock()

    def dry_run(k: int) -> None:
        r = httpx.patch(
            f"{srv.api}/tuning?dry_run=true", json={"R": [1.0 + k / 100] * 2}, headers=srv.headers, timeout=120
        )
        with lock:
            codes.append(r.status_code)

    threads = [threading.Thread(target=dry_run, args=(k,)) for k in range(40)]
    for th in threads:
        th.start()
    time.sleep(0.3)
    r = httpx.post(f"{srv.api}/stop", headers=srv.headers, timeout=10)
    with lock:
        answered_before_stop = len(codes)
    assert r.status_code == 200 and r.json()["stopped"], r.text
    for th in threads:
        th.join(120)
    # Order, not speed: at most one design (~0.5 s) can finish while the stop is handled; with the stop in the
    # shared pool it waited for ~40 of them (2.2 s). The four admitted designs end after the stop.
    assert answered_before_stop - codes.count(429) <= 1, (answered_before_stop, codes)
    assert codes.count(429) >= 30 and set(codes) <= {200, 409, 429}, codes
    _unchanged(srv, before)


def test_the_openapi_document_describes_the_error_answers(shared_server) -> None:
    doc = httpx.get(f"{shared_server.url}/openapi.json").json()
    detail = doc["components"]["schemas"]["ErrorOut"]
    assert detail["properties"]["detail"]["$ref"].endswith("/ErrorDetail")
    for path, method, codes in (
        ("/api/v1/jobs", "post", {"401", "409", "422", "429"}),
        ("/api/v1/tuning", "patch", {"401", "409", "422", "429"}),
        ("/api/v1/stop", "post", {"401", "409", "503"}),
        ("/api/v1/jobs/{job_id}", "get", {"404"}),
    ):
        responses = doc["paths"][path][method]["responses"]
        assert codes <= set(responses), (path, method, sorted(responses))
        for c in codes:
            ref = json.dumps(responses[c])
            assert "ErrorOut" in ref, (path, method, c, ref)


def test_health_answers_200_while_the_loop_runs(shared_server) -> None:
    r = httpx.get(f"{shared_server.api}/health")
    assert r.status_code == 200 and r.json()["ok"], r.text


def test_after_all_of_it_a_valid_job_still_runs_to_done(shared_server) -> None:
    srv = shared_server
    r = httpx.post(f"{srv.api}/jobs", json={"moves": [{"p_s_target": 0.05}]}, headers=srv.headers, timeout=10)
    assert r.status_code == 201, r.text
    assert _job_ends(srv, r.json()["id"])["status"] == "done"
