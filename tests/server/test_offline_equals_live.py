"""What `umm simulate --moves` predicts is what `umm serve` runs: the same job live and offline, CSVs equal.

The live side is `umm serve` in a subprocess (embedded simulator, the stepper slider, sensor noise off), the job
posted over REST and its run CSV downloaded; the offline side is the `umm simulate --moves` command. Both run
the one supervisor, law kernel, rig drive and row writer, so every sample agrees to 1e-9 (the CSV keeps 10
significant digits).
"""

from __future__ import annotations

import json
import subprocess
import time

import httpx
import numpy as np
import pytest
from procs import LiveServer, umm_cmd

from umm_engine.sim.run import SIGNALS, read_csv_columns

MOVES = [(0.2, 1.0, 0.3), (-0.15, 0.5, 0.2)]
SPEC = ",".join(f"{p}:{d}:{v}" for p, d, v in MOVES)


def _wait_job(srv: LiveServer, jid: str, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{srv.api}/jobs/{jid}", headers=srv.headers).json()
        if job["status"] in ("done", "failed", "cancelled"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {jid} not ended within {timeout} s")


@pytest.mark.parametrize(
    ("slider", "controller", "shaper"),
    [("stepper", "mpc-pi", None), ("force", "mpc-pi", None), ("stepper", "open-loop", "zvd")],
)
def test_a_live_job_equals_umm_simulate_moves(tmp_path, slider: str, controller: str, shaper: str | None) -> None:
    shaping = () if shaper is None else ("--shaper", shaper)
    srv = LiveServer(tmp_path / "data", "--noise", "0", "--slider", slider, "--controller", controller, *shaping)
    srv.start()
    try:
        assert srv.status()["slider"] == slider
        assert httpx.get(f"{srv.api}/controller").json()["shaper"] == shaper
        body = {"moves": [{"p_s_target": p, "dwell_s": d, "max_speed": v} for p, d, v in MOVES], "name": "twin"}
        r = httpx.post(f"{srv.api}/jobs", json=body, headers=srv.headers)
        assert r.status_code == 201, r.text
        job = _wait_job(srv, r.json()["id"], 90.0)
        assert job["status"] == "done", job
        deadline = time.monotonic() + 10
        while httpx.get(f"{srv.api}/runs/{job['run_id']}").json()["status"] != "done":
            assert time.monotonic() < deadline, "the run was not closed"
            time.sleep(0.1)
        live = read_csv_columns(httpx.get(f"{srv.api}/runs/{job['run_id']}/data.csv").text)
    finally:
        srv.terminate()
    out = tmp_path / "offline.csv"
    cp = subprocess.run(
        [
            *umm_cmd(),
            *("simulate", "--moves", SPEC, "--controller", controller, "--preset", "ours", *shaping),
            *("--slider", slider, "--noise", "0", "--out", str(out), "--json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert cp.returncode == 0, cp.stderr
    doc = json.loads(cp.stdout)
    offline = read_csv_columns(out.read_text())
    assert list(offline) == list(live) == list(SIGNALS)
    assert len(offline["t"]) == len(live["t"]) > 300
    for name in SIGNALS:
        a, b = live[name], offline[name]
        both_nan = np.isnan(a) & np.isnan(b)
        assert np.all(both_nan | np.isclose(a, b, rtol=1e-9, atol=1e-9)), (
            f"{name}: live and offline differ by up to {np.nanmax(np.abs(a - b)):.3g} "
            f"(first at t = {live['t'][np.argmax(~both_nan & ~np.isclose(a, b, rtol=1e-9, atol=1e-9))]:.2f} s)"
        )
    # the job's own reports agree too (the same supervisor judged both)
    for rl, ro in zip(job["reports"], doc["job"]["moves"], strict=True):
        assert rl["status"] == ro["status"] == "done"
        for key in ("overshoot_mm", "residual_p_mz_mm", "max_p_mz_mm", "final_error_mm", "arrival_time_s"):
            assert rl[key] == pytest.approx(ro[key], rel=1e-6, abs=1e-9), key
