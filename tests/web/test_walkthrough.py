"""Two stories told through the console in a real browser (headless Debian Chromium, tests/web/conftest.py).

1. The README's walk-through: a new user opens the console, takes control with the token, runs a
   pick-and-place (0 -> 0.15 -> 0 m, 4 s dwell) with the default MPC+PI and watches the platform settle;
   switches the controller to the open loop in the console and runs the same job: the out-of-plane vibration
   p_mz rings on for longer. Against `umm serve --noise 0` (deterministic); both runs are fetched over REST
   (GET /runs, /runs/{id}/data.csv) and compared after the first move's reference ends: how long p_mz
   (relative to its value at the end of the dwell) takes to stay within 5 % of its peak, and its RMS over
   1.5-3.5 s after the move's start. Screenshots with the 3D view full size during each settling phase.
2. The bridge alarm (issue 6): `umm serve --backend zenoh` with a `umm bridge` subprocess; the console's
   status shows the backend, the bridge connected and no alarm; kill -9 of the bridge -> the console shows
   the service's alarm ("bridge rc lost: ...", the one REST's /status shows) within seconds; the bridge
   restarted -> the alarm goes away.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from console_driver import (
    HIDE_3D,
    NEEDS_CHROMIUM,
    assert_not_blank,
    button,
    canvas_centre,
    choose,
    field,
    open_page,
    release,
    save_png,
    shoot,
    start_console,
    take_control,
)
from procs import BridgeProc, free_port

sync_api = pytest.importorskip("playwright.sync_api")

# one worker for all browser tests: two software-GL pages at once crawl (pytest -n)
pytestmark = [NEEDS_CHROMIUM, pytest.mark.xdist_group("browser")]

TARGETS = (0.15, 0.0)
DWELL_S = 4.0
BAND = 0.05  #: settled: |p_mz - final| stays within this share of its peak
RMS_WINDOW = (1.5, 3.5)  #: s after the first move's start
JOB_TIMEOUT_S = 60.0


@pytest.fixture
def console(tmp_path: Path):
    """This module's own service, without sensor noise (so the comparison is deterministic); one per test."""
    srv = start_console(tmp_path / "data", "--noise", "0")
    try:
        yield srv
    finally:
        srv.terminate()


# --------------------------------------------------------------------------------------------- 1. walk-through
def _read_run(srv, run_id: str) -> dict[str, np.ndarray]:
    text = httpx.get(f"{srv.api}/runs/{run_id}/data.csv", timeout=10).text
    lines = [ln for ln in text.splitlines() if ln]
    header = lines[0].split(",")
    for name in ("t", "p_mz", "p_s", "p_s_ref"):
        assert name in header, f"{run_id}.csv lacks {name}: {header}"
    data = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    return {n: data[:, i] for i, n in enumerate(header)}


def vibration(run: dict[str, np.ndarray], target: float = TARGETS[0]) -> dict[str, float]:
    """p_mz after the first move (to `target`): its reference's end, peak, 5 % settling time, RMS."""
    t, ref, z = run["t"], run["p_s_ref"], run["p_mz"]
    moving = np.flatnonzero(np.abs(ref - ref[0]) > 1e-9)
    assert len(moving), "the reference never moved"
    start = t[moving[0] - 1] if moving[0] else t[0]
    at = np.flatnonzero(np.abs(ref - target) < 1e-9)
    assert len(at), f"the reference never reached {target} m"
    i_end = at[0]
    left = np.flatnonzero((np.arange(len(t)) > i_end) & (np.abs(ref - target) > 1e-9))
    i_leave = left[0] if len(left) else len(t)
    hold = slice(i_end, i_leave)  #: the reference at the target: settling, then the dwell
    th, zh = t[hold], z[hold]
    final = float(zh[th >= th[-1] - 0.7].mean())  # over the last ~period (1.4 Hz) of the dwell
    dev = np.abs(zh - final)
    peak = float(dev.max())
    out = np.flatnonzero(dev > BAND * peak)
    settle = float(th[out[-1]] - th[0]) if len(out) else 0.0
    w = (t >= start + RMS_WINDOW[0]) & (t <= start + RMS_WINDOW[1])
    return {
        "move_start_s": float(start),
        "ref_end_s": float(th[0]),
        "hold_s": float(th[-1] - th[0]),
        "peak_mm": 1e3 * peak,
        "settle_s": settle,
        "rms_mm": 1e3 * float(np.sqrt(np.mean((z[w] - final) ** 2))),
        "final_mm": 1e3 * final,
    }


def _run_job_from_console(page, srv, artifacts: Path, tag: str) -> tuple[dict, dict[str, np.ndarray]]:
    """Press Go (targets and dwell typed already), watch the first move settle (screenshots with the 3D view
    full size), wait for the job's end; returns the job and its run's samples (over REST)."""
    button(page, "Go").click()
    note = page.get_by_text(re.compile(r"Job job-\d+ queued: 2 move"))
    sync_api.expect(note).to_be_visible()
    job_id = re.search(r"job-\d+", note.inner_text()).group(0)
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while time.monotonic() < deadline:  # the first move's reference has ended: the platform settles now
        st = httpx.get(f"{srv.api}/state", timeout=5).json()
        if abs(st["p_s_ref"] - TARGETS[0]) < 1e-6:
            t_ref = time.monotonic()
            break
        time.sleep(0.05)
    else:
        raise AssertionError(f"{tag}: the reference did not reach {TARGETS[0]} m within {JOB_TIMEOUT_S} s")
    page.evaluate(HIDE_3D, False)
    page.get_by_text("Control lease:").scroll_into_view_if_needed()  # the status panel (job, controller) in view
    try:
        for k, at in enumerate((0.5, 2.0)):  # s after the reference's end (the 3D view takes ~1 s to come back)
            time.sleep(max(0.0, t_ref + at - time.monotonic()))
            png = page.screenshot()
            save_png(png, f"walkthrough-{tag}-settling-{k + 1}.png", artifacts)
        assert_not_blank(page.screenshot(clip=canvas_centre(page)), f"the 3D view ({tag})", min_colours=64, min_std=8.0)
    finally:
        page.evaluate(HIDE_3D, True)
    while time.monotonic() < deadline:
        job = httpx.get(f"{srv.api}/jobs/{job_id}", timeout=5).json()
        if job["status"] not in ("queued", "running"):
            break
        time.sleep(0.25)
    else:
        raise AssertionError(f"{tag}: job {job_id} did not end within {JOB_TIMEOUT_S} s")
    assert job["status"] == "done", job
    assert [(m["p_s_target"], m["dwell_s"]) for m in job["moves"]] == [(t, DWELL_S) for t in TARGETS], job["moves"]
    runs = {r["id"]: r for r in httpx.get(f"{srv.api}/runs", timeout=5).json()}
    assert job["run_id"] in runs, f"run {job['run_id']} of {job_id} not listed: {list(runs)}"
    return job, _read_run(srv, job["run_id"])


def _switch(page, srv, name: str, preset: str = "ours") -> None:
    """Switch the controller in the console and check over REST that it runs."""
    choose(page, "controller", name)
    if field(page, "preset").input_value() != preset:
        choose(page, "preset", preset)
    button(page, "Switch controller").click()
    sync_api.expect(
        page.get_by_text(
            re.compile(
                rf"Running {re.escape(name)} / {re.escape(preset)}: max spectral "
                r"radius"
            )
        )
    ).to_be_visible(timeout=90_000)
    got = httpx.get(f"{srv.api}/controller", timeout=5).json()
    assert (got["name"], got["preset"]) == (name, preset), got


def test_walkthrough_mpc_settles_faster_than_the_open_loop(page, console, artifacts: Path) -> None:
    assert httpx.get(f"{console.api}/controller").json()["name"] == "mpc-pi"  # the default
    take_control(page, console, "new user")
    field(page, "targets p_s (m)").fill(", ".join(f"{t:g}" for t in TARGETS))
    field(page, "dwell (s)").fill(f"{DWELL_S:g}")
    mpc_job, mpc_run = _run_job_from_console(page, console, artifacts, "mpc-pi")
    assert mpc_job["controller"]["name"] == "mpc-pi", mpc_job["controller"]

    _switch(page, console, "open-loop")
    ol_job, ol_run = _run_job_from_console(page, console, artifacts, "open-loop")
    assert ol_job["controller"]["name"] == "open-loop", ol_job["controller"]
    _switch(page, console, "mpc-pi")  # back to the default (a reused server starts from it)
    release(page)

    mpc, ol = vibration(mpc_run), vibration(ol_run)
    figures = (
        f"p_mz after the move 0 -> {TARGETS[0]} m (reference ends at {mpc['ref_end_s']:.2f} s): "
        f"{BAND:.0%} settling mpc-pi {mpc['settle_s']:.2f} s vs open-loop {ol['settle_s']:.2f} s "
        f"(x{ol['settle_s'] / max(mpc['settle_s'], 1e-9):.2f}); RMS over {RMS_WINDOW[0]}-{RMS_WINDOW[1]} s "
        f"after the move's start {mpc['rms_mm']:.3f} mm vs {ol['rms_mm']:.3f} mm "
        f"(x{ol['rms_mm'] / max(mpc['rms_mm'], 1e-12):.2f}); peak {mpc['peak_mm']:.2f} mm vs "
        f"{ol['peak_mm']:.2f} mm"
    )
    print(figures)
    (artifacts / "walkthrough-figures.txt").write_text(f"{figures}\nmpc-pi: {mpc}\nopen-loop: {ol}\n")
    for name, v in (("mpc-pi", mpc), ("open-loop", ol)):
        assert v["peak_mm"] > 1.0, f"{name}: the move hardly excited the platform: {v}"
        assert v["hold_s"] >= DWELL_S, f"{name}: the run ends before the dwell does: {v}"
        assert v["settle_s"] < v["hold_s"] - 0.5, f"{name}: p_mz had not settled by the end of the dwell: {v}"
    assert ol["settle_s"] >= 1.5 * mpc["settle_s"], f"MPC does not settle clearly faster: {figures}"
    assert ol["rms_mm"] >= 1.5 * mpc["rms_mm"], f"MPC's residual vibration is not clearly smaller: {figures}"


# --------------------------------------------------------------------------------------------- 2. bridge alarm
def test_the_bridge_alarm_is_visible_in_the_console(browser, tmp_path: Path, artifacts: Path) -> None:
    bridge = BridgeProc("rc", free_port(), tmp_path / "bridge.log", "--no-noise")
    srv = ctx = None
    try:
        bridge.start()
        srv = start_console(
            tmp_path / "data", "--backend", "zenoh", "--robot", "rc", "--connect", bridge.endpoint, "--noise", "0"
        )
        srv.wait_status(
            lambda s: (s["bridge"] or {}).get("connected") and s["alarm"] is None, 30, "the bridge connected"
        )
        ctx, page = open_page(browser, srv.console_url, render=False)
        connected = page.get_by_text(re.compile(r"Backend: zenoh, bridge rc connected"))
        alarm = page.get_by_text(re.compile(r"Alarm: "))
        sync_api.expect(connected).to_be_visible()
        sync_api.expect(
            page.get_by_text(re.compile(r"Bridge: last frame \d+ ms ago · \d+ lost · 0 refused"))
        ).to_be_visible()
        sync_api.expect(alarm).to_have_count(0)
        shoot(page, "bridge-connected.png", artifacts)

        t_kill = bridge.kill9()
        sync_api.expect(page.get_by_text(re.compile(r"Alarm: bridge rc lost: "))).to_be_visible(timeout=5_000)
        seen_after = time.monotonic() - t_kill
        shown = re.search(r"Alarm: (.*)", alarm.inner_text()).group(1).strip()
        st = srv.status()
        assert st["alarm"] == shown and st["alarm"].startswith("bridge rc lost"), (st["alarm"], shown)
        assert st["bridge"]["connected"] is False and st["bridge"]["alarm"] == st["alarm"], st["bridge"]
        sync_api.expect(page.get_by_text(re.compile(r"Backend: zenoh, bridge rc not connected"))).to_be_visible()
        shoot(page, "bridge-alarm.png", artifacts)
        print(f"bridge killed: the console showed {shown!r} {seen_after:.2f} s later")

        bridge.start()
        sync_api.expect(alarm).to_have_count(0, timeout=30_000)
        sync_api.expect(connected).to_be_visible()
        st = srv.status()
        assert st["alarm"] is None and st["bridge"]["connected"] and st["bridge"]["connections"] >= 2, st["bridge"]
        # nothing starts by itself: jobs wait until the operator acknowledges, here from the console
        assert st["alarm_unacknowledged"] and st["alarm_unacknowledged"].startswith("bridge rc lost"), st
        take_control(page, srv, "ops")
        button(page, "Acknowledge alarm").click()
        sync_api.expect(page.get_by_text(re.compile(r"Alarm acknowledged: bridge rc lost"))).to_be_visible()
        assert srv.status()["alarm_unacknowledged"] is None
        shoot(page, "bridge-back.png", artifacts)
        ctx.close()
        ctx = None

        # a read-only watcher of the same robot: its console shows the robot and offers no control
        watcher = start_console(
            tmp_path / "watch", "--backend", "zenoh", "--robot", "rc", "--connect", bridge.endpoint, "--read-only"
        )
        try:
            watcher.wait_status(lambda s: (s["bridge"] or {}).get("connected"), 30, "the watcher connected")
            ctx, page = open_page(browser, watcher.console_url, render=False)
            sync_api.expect(page.get_by_text(re.compile(r"Watching only:"))).to_be_visible()
            sync_api.expect(page.get_by_text(re.compile(r"bridge rc connected, read-only"))).to_be_visible()
            sync_api.expect(button(page, "Take control")).to_be_disabled()
            sync_api.expect(button(page, "Go")).to_be_disabled()
            shoot(page, "watcher.png", artifacts)
        finally:
            watcher.terminate()
    finally:
        if ctx is not None:
            ctx.close()
        if srv is not None:
            srv.terminate()
        bridge.terminate()
