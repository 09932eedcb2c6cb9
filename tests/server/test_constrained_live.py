"""mpc-c live: `umm serve --controller mpc-c` with the stepper slider and sensor noise runs shelf moves within the
issue's bounds, counts its QP solves and fallbacks in /status, and refuses a constrained tuning whose closed loop
fails its check (the running controller unchanged)."""

from __future__ import annotations

import time

import httpx
import pytest
from procs import LiveServer

#: 0.15 m and 0.35 m moves at 0.3 m/s, in both directions, from four start points.
TARGETS = (0.15, -0.2, 0.15, 0.0)
DESIGN_WAIT_S = 240.0

pytestmark = pytest.mark.xdist_group("constrained-live")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = LiveServer(tmp_path_factory.mktemp("mpcc") / "data", "--controller", "mpc-c", "--slider", "stepper")
    srv.start()
    yield srv
    srv.terminate()


def test_mpc_c_runs_shelf_moves_live_within_the_bounds(server) -> None:
    st = server.status()
    assert st["controller"]["name"] == "mpc-c" and st["slider"] == "stepper"
    body = {"moves": [{"p_s_target": p, "dwell_s": 1.0, "max_speed": 0.3} for p in TARGETS], "name": "shelf"}
    r = httpx.post(f"{server.api}/jobs", json=body, headers=server.headers)
    assert r.status_code == 201, r.text
    deadline = time.monotonic() + 120
    while (job := httpx.get(f"{server.api}/jobs/{r.json()['id']}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, job
        time.sleep(0.25)
    assert job["status"] == "done", job
    for rep in job["reports"]:
        assert rep["overshoot_mm"] <= 0.5, rep
        assert rep["arrival_time_s"] - rep["trajectory_s"] <= 0.5, rep  # 0.5 mm held 0.3 s, by 0.5 s after arrival
        assert rep["residual_p_mz_mm"] <= 0.5, rep
    qp = server.status()["qp"]
    assert qp["solves"] > 1000 and qp["fallbacks"] == qp["infeasible"] + qp["late"]
    assert qp["fallbacks"] <= 0.05 * qp["solves"], (
        qp
    )  # on a quiet machine none; a loaded CI box may be late a few times
    assert 0 < qp["p50_ms"] <= qp["p99_ms"] <= qp["max_ms"]


def test_a_constrained_tuning_that_fails_its_moves_is_refused_and_nothing_changes(server) -> None:
    before = httpx.get(f"{server.api}/tuning").json()
    assert "theta_max_deg" in before["fields"] and "v_max" in before["fields"]
    # a 2 cm/s speed bound: every check move takes far longer than its 2 s to settle
    r = httpx.patch(f"{server.api}/tuning", json={"v_max": 0.02}, headers=server.headers, timeout=DESIGN_WAIT_S)
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert detail["field"] == "tuning" and detail["constrained"], detail
    assert "closed-loop check" in detail["message"]
    assert httpx.get(f"{server.api}/tuning").json()["values"] == before["values"]
    bad = httpx.patch(f"{server.api}/tuning", json={"theta_max_deg": 120.0}, headers=server.headers)
    assert bad.status_code == 422 and bad.json()["detail"]["field"] == "theta_max_deg", bad.text
    ok = httpx.patch(
        f"{server.api}/tuning?dry_run=true", json={"theta_max_deg": 50.0}, headers=server.headers, timeout=DESIGN_WAIT_S
    )
    assert ok.status_code == 200, ok.text
    assert ok.json()["check"]["constrained_check"].startswith("passed")
