"""Fuzz the service's OpenAPI with schemathesis against a real `umm serve`: no request may get a 5xx.

Every operation of /openapi.json (the WebSocket /telemetry is not in it) is called with generated valid and
invalid inputs (schemathesis' examples, coverage and fuzzing phases), with the bearer token on every call so the
state-changing routes are exercised past the 401. Path ids are half the time real ones (a finished job and its
run, a queued job, a dataset made from that run's CSV, a lab task), so the routes get past their 404s too.

The server is this module's own (`shared_server`), so whatever the fuzzer does to it (stop, controller switches,
retuning, disturbances, a full job queue) cannot leak into other tests. The one thing that would wedge the fuzz
itself is the control lease: a lease the fuzzer takes would turn every later write into a 409, so it is released
at once; the routes naming a lease id run while a lease is held (else they only ever answer 404), every other
time with the real id. Bounded and reproducible: fixed seed, derandomized Hypothesis, `MAX_EXAMPLES` per
operation, no deadline.

Checked on every answer: no 5xx, and conformance to the document itself (issue 11): the status code is one the
operation documents, the content type is the documented one, and the body matches its documented schema (the
error answers are `ErrorOut`: `{"detail": {"field", "message", "errors"}}`).
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.config import SchemathesisConfig

pytestmark = pytest.mark.xdist_group("fuzz")  # one worker: the module shares one server (pytest -n)

MAX_EXAMPLES = 20
SEED = 20240514
REQUEST_TIMEOUT_S = 60.0  # a wait bound: one POST /jobs exceeded 30 s under a CPU hog at load average 9
REAL_ID_PROBABILITY = 0.5
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
_lease_turn = itertools.count()


def _wait_for(fetch, ok, timeout_s: float, what: str) -> Any:
    """Poll `fetch()` until `ok(value)` (bounded by count and time)."""
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / 0.1)):
        value = fetch()
        if ok(value):
            return value
        if time.monotonic() > deadline:
            break
        time.sleep(0.1)
    raise AssertionError(f"{what} did not happen within {timeout_s} s")


@pytest.fixture(scope="module")
def real_ids(shared_server) -> dict[str, list[str]]:
    """Real resources on the fuzzed server: path-parameter name -> ids (the dataset first, then a spare)."""
    with httpx.Client(base_url=shared_server.api, headers=shared_server.headers, timeout=REQUEST_TIMEOUT_S) as c:
        r = c.post("/jobs", json={"moves": [{"p_s_target": 0.02, "dwell_s": 0.0}], "name": "fuzz seed"})
        assert r.status_code == 201, r.text
        done = r.json()["id"]
        _wait_for(lambda: c.get(f"/jobs/{done}").json()["status"], lambda s: s == "done", 60.0, "the seed job")
        runs = _wait_for(lambda: c.get("/runs").json(), bool, 30.0, "the seed run")
        run = runs[0]["id"]
        queued = c.post("/jobs", json={"moves": [{"p_s_target": -0.02, "dwell_s": 600.0}]}).json()["id"]
        csv = c.get(f"/runs/{run}/data.csv")
        assert csv.status_code == 200, csv.text
        datasets = []
        for name in ("fuzz", "fuzz-spare"):
            r = c.post("/datasets", params={"name": name}, content=csv.content, headers={"Content-Type": "text/csv"})
            assert r.status_code == 201, r.text
            datasets.append(r.json()["id"])
        r = c.post(f"/datasets/{datasets[0]}/compare", json={})
        assert r.status_code == 202, r.text
        task = r.json()["task_id"]
    return {"job_id": [done, queued], "run_id": [run], "dataset_id": datasets, "task_id": [task]}


@pytest.fixture(scope="module")
def api_schema(shared_server, real_ids: dict[str, list[str]]) -> schemathesis.BaseSchema:
    """The live server's OpenAPI: the token on every call, path ids drawn from `real_ids` half the time."""
    config = SchemathesisConfig.from_dict(
        {
            "seed": SEED,
            "headers": shared_server.headers,
            "request-timeout": REQUEST_TIMEOUT_S,
            "generation": {"max-examples": MAX_EXAMPLES, "deterministic": True, "database": "none"},
            "dictionaries": {name: {"values": ids} for name, ids in real_ids.items()},
            "parameters": {
                f"path.{name}": {"dictionary": name, "probability": REAL_ID_PROBABILITY} for name in real_ids
            },
        }
    )
    return schemathesis.openapi.from_url(f"{shared_server.url}/openapi.json", config=config, timeout=REQUEST_TIMEOUT_S)


schema = schemathesis.pytest.from_fixture("api_schema")


@pytest.fixture(autouse=True)
def _pytest9_nodeid_shim(request: pytest.FixtureRequest) -> None:
    """schemathesis 4.32's lazy schema reads and sets `node._nodeid`, which pytest 9 no longer has."""
    if not hasattr(request.node, "_nodeid"):
        request.node._nodeid = request.node.nodeid


def _take_lease(srv) -> str:
    r = httpx.post(f"{srv.api}/lease", json={"holder": "fuzz", "ttl_s": 60}, headers=srv.headers, timeout=10.0)
    assert r.status_code == 201, r.text
    return r.json()["lease_id"]


def _release(srv, lease_id: str) -> None:
    httpx.delete(f"{srv.api}/lease/{lease_id}", headers=srv.headers, timeout=10.0)


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
)
def test_every_answer_is_documented_and_never_a_5xx(
    case: schemathesis.Case, shared_server, real_ids: dict[str, list[str]]
) -> None:
    """Whatever the input, the answer is documented and never a 5xx (and no lease outlives the case)."""
    op = case.operation
    method = op.method.upper()
    held = None
    if "{lease_id}" in op.path:
        held = _take_lease(shared_server)
        if next(_lease_turn) % 2:
            case.path_parameters = {**(case.path_parameters or {}), "lease_id": held}
    if (
        method == "DELETE"
        and op.path.endswith("/datasets/{dataset_id}")
        and (case.path_parameters or {}).get("dataset_id") == real_ids["dataset_id"][0]
    ):
        case.path_parameters = {**case.path_parameters, "dataset_id": real_ids["dataset_id"][1]}  # keep the first
    try:
        response = case.call(headers=shared_server.headers, timeout=REQUEST_TIMEOUT_S)
        if method == "POST" and op.path.endswith("/lease") and response.status_code == 201:
            _release(shared_server, response.json()["lease_id"])
        case.validate_response(response, checks=CHECKS)
    finally:
        if held is not None:
            _release(shared_server, held)


def test_server_still_serves(shared_server) -> None:
    """After the fuzzing the loop still runs, no lease is left and a valid job is still accepted (once an alarm the
    fuzzing raised is acknowledged)."""
    api, headers = shared_server.api, shared_server.headers
    r = httpx.get(f"{api}/status", timeout=10.0)
    assert r.status_code == 200, r.text
    assert r.json()["loop"]["running"] is True
    assert httpx.get(f"{api}/lease", timeout=10.0).json()["lease"] is None
    assert httpx.post(f"{api}/stop", headers=headers, timeout=10.0).status_code == 200
    # the fuzzer's disturbances may have thrown the simulated slider off its rail (3 N m for up to 5 s): the loop
    # then reset the simulator and latched an alarm, as designed; once acknowledged, jobs run again
    if httpx.get(f"{api}/status", timeout=10.0).json()["alarm_unacknowledged"] is not None:
        ack = httpx.post(f"{api}/alarm/ack", headers=headers, timeout=10.0)
        assert ack.status_code == 200, ack.text
    r = httpx.post(f"{api}/jobs", json={"moves": [{"p_s_target": 0.05}]}, headers=headers, timeout=10.0)
    assert r.status_code == 201, r.text
