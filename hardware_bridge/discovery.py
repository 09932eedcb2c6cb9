"""Which robots are on the Zenoh network: every live bridge holds the liveliness token umm/<robot>/alive/bridge,
so one liveliness GET on umm/*/alive/bridge lists them (`discover_robots`), and each bridge's status
(umm/<robot>/status, twice a second) says how it is (`robot_reports`; `umm robots`).

A token goes when its bridge ends, is killed (its link closes) or is silent for the link lease (1 s): the list is
the bridges alive now, never a cache.
"""

from __future__ import annotations

import threading
import time

from hardware_bridge import protocol as P

#: Liveliness key expression of every robot's bridge token.
BRIDGES_KEY = "umm/*/alive/bridge"
MAX_TIMEOUT_S = 60.0


def _check_timeout(timeout_s: float) -> float:
    t = float(timeout_s)
    if not 0.0 < t <= MAX_TIMEOUT_S:
        raise ValueError(f"timeout_s = {timeout_s}: allowed (0, {MAX_TIMEOUT_S:g}] s")
    return t


def robot_of_token(key: str) -> str | None:
    """The robot id of a bridge token key umm/<robot>/alive/bridge (its 2nd chunk), or None if not one."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != "umm" or parts[2:] != ["alive", "bridge"]:
        return None
    try:
        return P.check_robot_id(parts[1])
    except ValueError:
        return None


def discover_robots(session, timeout_s: float = 1.0) -> list[str]:
    """The sorted robot ids with a live bridge token under umm/*/alive/bridge (a liveliness GET that waits up to
    `timeout_s` for the replies; every token present answers, wherever it is behind routers)."""
    t = _check_timeout(timeout_s)
    robots = set()
    for reply in session.liveliness().get(BRIDGES_KEY, timeout=t):
        try:
            sample = reply.ok
        except Exception:  # an error reply
            continue
        if sample is None:
            continue
        robot = robot_of_token(str(sample.key_expr))
        if robot is not None:
            robots.add(robot)
    return sorted(robots)


def summarize_status(doc: dict) -> dict[str, object]:
    """What `umm robots` shows of a bridge status (PROTOCOL.md, status): backend, epoch, safe state and why, the
    engine it obeys, the guard, frames sent, uptime and round trip."""
    auth = doc.get("authority") or {}
    guard = doc.get("guard") or {}
    epoch = doc.get("epoch")
    return {
        "backend": doc.get("backend"),
        "epoch": f"{epoch:08x}" if isinstance(epoch, int) else None,
        "safe_state": doc.get("safe_state"),
        "safe_reason": doc.get("safe_reason"),
        "commander": auth.get("bound"),
        "rivals": len(auth.get("rivals") or []),
        "guard_tripped": guard.get("tripped"),
        "sensor_frames_sent": doc.get("sensor_frames_sent"),
        "uptime_s": doc.get("uptime_s"),
        "rtt_p99_us": (doc.get("rtt_us") or {}).get("p99"),
    }


def robot_reports(session, timeout_s: float = 1.0, status_wait_s: float = 1.2) -> list[dict[str, object]]:
    """The robots alive (`discover_robots`) and what each bridge's newest status says: [{robot, status}], sorted
    by robot; `status` is None for a bridge that published none within `status_wait_s` (it publishes at 2 Hz)."""
    wait = _check_timeout(status_wait_s)
    seen: dict[str, dict] = {}
    lock = threading.Lock()

    def on_status(sample) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            doc = P.decode_status(sample.payload.to_bytes())
        except P.FrameError:
            return
        if len(parts) == 3:
            with lock:
                seen[parts[1]] = doc

    robots = discover_robots(session, timeout_s)
    # one subscriber per robot found (not umm/*/status: an access control of one robot's keys would refuse it)
    subs = [session.declare_subscriber(P.key_status(r), on_status) for r in robots]
    try:
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            with lock:
                if all(r in seen for r in robots):
                    break
            time.sleep(0.02)
        with lock:
            return [{"robot": r, "status": summarize_status(seen[r]) if r in seen else None} for r in robots]
    finally:
        for sub in subs:
            sub.undeclare()
