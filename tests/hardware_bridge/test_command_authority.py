"""Command authority: whom the bridge obeys (pure `CommandAuthority`), and the bridge loop refusing stale or
foreign commands and guarding the rig (`Bridge` with a recording backend, a real Zenoh engine session on
loopback)."""

from __future__ import annotations

import threading
import time

import pytest
from procs import free_port

from hardware_bridge import protocol as P
from hardware_bridge.authority import CommandAuthority, parse_engine_token

E1, E2, E3, BRIDGE = 0x1A2B3C4D, 0x0BADF00D, 0x12345678, 0xCAFE0001


def key(epoch: int, ro: bool = False) -> str:
    return P.key_alive("r1", "engine", f"{epoch:08x}" + ("-ro" if ro else ""))


def cmd(epoch: int, answers: int = 10, sensor_epoch: int = BRIDGE, seq: int = 1) -> P.CommandFrame:
    return P.CommandFrame(seq, answers, 0.1, 0.1, 0.0, P.CMD_ENABLE, epoch, sensor_epoch)


def test_engine_tokens_are_parsed_and_malformed_ones_ignored():
    assert parse_engine_token(key(E1)) == (E1, False)
    assert parse_engine_token(key(E1, ro=True)) == (E1, True)
    assert parse_engine_token("umm/r1/alive/engine/xyz") is None
    assert parse_engine_token("umm/r1/alive/engine/1a2b3c4d-rw") is None


def test_binds_to_the_single_engine_token_and_refuses_everyone_else():
    a = CommandAuthority(answers_window=5)
    assert a.check(cmd(E1), BRIDGE, 10) == "no_commander"  # blind: nobody bound yet
    a.token_put(key(E2, ro=True))  # a read-only watcher never commands
    assert a.bound is None
    a.token_put(key(E1))
    assert a.bound == E1 and a.status()["rivals"] == []  # refused while unbound (a race), not a rival
    assert a.check(cmd(E1), BRIDGE, 10) is None
    assert a.check(cmd(E2), BRIDGE, 10) == "epoch"  # the watcher's epoch
    assert a.check(cmd(0, answers=0, sensor_epoch=0), BRIDGE, 10) == "epoch"  # blind rogue
    assert a.check(cmd(E1, sensor_epoch=BRIDGE + 1), BRIDGE, 10) == "sensor_epoch"
    assert a.check(cmd(E1, answers=4), BRIDGE, 10) == "answers"  # older than the window
    assert a.check(cmd(E1, answers=5), BRIDGE, 10) is None
    assert a.check(cmd(E1, answers=11), BRIDGE, 10) == "answers"  # a frame not sampled yet
    assert a.refused == {"no_commander": 1, "epoch": 2, "sensor_epoch": 1, "answers": 2}
    rivals = {r["engine"]: r for r in a.status()["rivals"]}
    assert rivals[f"{E2:08x}"]["frames"] == 1 and rivals["00000000"]["frames"] == 1
    assert not rivals["00000000"]["token"]


def test_a_second_token_is_a_rival_and_the_commander_changes_only_when_the_first_goes():
    a = CommandAuthority()
    a.token_put(key(E1))
    a.token_put(key(E2))
    st = a.status()
    assert st["bound"] == f"{E1:08x}" and [r["engine"] for r in st["rivals"]] == [f"{E2:08x}"]
    assert st["rivals"][0]["token"] and a.check(cmd(E2), BRIDGE, 10) == "epoch"
    a.token_put(key(E3))
    a.token_delete(key(E1))  # the commander is gone: two claim the rig, nobody is obeyed
    st = a.status()
    assert st["bound"] is None and st["contended"] and a.unbinds == 1
    assert a.check(cmd(E1), BRIDGE, 10) == "no_commander" and a.check(cmd(E2), BRIDGE, 10) == "no_commander"
    a.token_delete(key(E3))  # one left: it is bound
    assert a.bound == E2 and a.binds == 2 and a.check(cmd(E2), BRIDGE, 10) is None


# ------------------------------------------------------------------------------------ the bridge loop
class RecordingBackend:
    """A rig that reports what the test sets and records every apply (tau_p1, tau_p2, v_s_cmd, safe_after_s)."""

    name = "recording"

    def __init__(self) -> None:
        self.theta_p1, self.p_s = 0.0, 0.0
        self.applied: list[tuple[float, float, float, float | None]] = []

    def sample(self, seq: int, epoch: int) -> P.SensorFrame:
        return P.SensorFrame(seq, seq * 0.01, self.theta_p1, 0.0, self.p_s, (0.0, 9.81, 0.0), (0.0, 0.0, 0.0), 0, epoch)

    def apply(self, tau_p1: float, tau_p2: float, v_s_cmd: float, safe_after_s: float | None) -> None:
        self.applied.append((tau_p1, tau_p2, v_s_cmd, safe_after_s))

    def close(self) -> None:
        pass


class Engine:
    """A Zenoh session in the test answering each sensor frame with `answer(frame)` (None: silent)."""

    def __init__(self, endpoint: str, epoch: int, token: bool = True) -> None:
        import zenoh

        from hardware_bridge.bridge import zenoh_config

        self.epoch, self.seq = epoch, 0
        self.answer = lambda f: None
        self.session = zenoh.open(zenoh_config(connect=(endpoint,)))
        self.pub = self.session.declare_publisher(P.key_commands("r1"))
        self.sub = self.session.declare_subscriber(P.key_sensors("r1"), self._on_frame)
        self.token = self.session.liveliness().declare_token(key(epoch)) if token else None

    def _on_frame(self, sample) -> None:
        c = self.answer(P.decode_sensors(sample.payload.to_bytes()))
        if c is not None:
            self.seq += 1
            self.pub.put(P.CommandFrame(self.seq, *c[:4], P.CMD_ENABLE, self.epoch, c[4]).encode())

    def close(self) -> None:
        for e in (self.token, self.sub, self.pub):
            if e is not None:
                e.undeclare()
        self.session.close()


@pytest.fixture
def bridge_and_engine():
    from hardware_bridge.bridge import Bridge, BridgeConfig

    ep = f"tcp/127.0.0.1:{free_port()}"
    backend = RecordingBackend()
    bridge = Bridge(BridgeConfig(robot="r1", listen=(ep,), theta_envelope=2.5), backend)
    engine = Engine(ep, E1)
    stop = threading.Event()
    loop = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    loop.start()
    try:
        deadline = time.monotonic() + 5
        while bridge.authority.bound != E1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert bridge.authority.bound == E1, bridge.authority.status()
        yield bridge, backend, engine
    finally:
        stop.set()
        loop.join(2.0)
        engine.close()
        bridge.close()


def _phase(backend: RecordingBackend, seconds: float) -> list[tuple[float, float, float, float | None]]:
    n = len(backend.applied)
    time.sleep(seconds)
    return backend.applied[n:]


def test_the_bridge_refuses_stale_answers_and_other_sensor_epochs_and_guards_the_rest(bridge_and_engine):
    bridge, backend, engine = bridge_and_engine
    # the bound engine, but answering a frame 10 periods old: refused, the rig stays safe
    engine.answer = lambda f: (f.seq - 10, 1.0, 1.0, 0.2, f.epoch)
    applied = _phase(backend, 0.4)
    assert applied and all(a == (0.0, 0.0, 0.0, 0.0) for a in applied), applied[-3:]
    assert bridge.status()["commands"]["refused"]["answers"] > 10
    # ... or for another bridge epoch
    engine.answer = lambda f: (f.seq, 1.0, 1.0, 0.2, f.epoch ^ 1)
    applied = _phase(backend, 0.4)
    assert all(a == (0.0, 0.0, 0.0, 0.0) for a in applied[5:]), applied[-3:]
    assert bridge.status()["commands"]["refused"]["sensor_epoch"] > 10
    # a valid answer beyond the rig's limits: torques clamped to 3 N m; the speed limited near the end stop
    backend.p_s = 0.289
    engine.answer = lambda f: (f.seq, 5.0, -4.0, 0.3, f.epoch)
    applied = [a for a in _phase(backend, 0.4)[2:] if a[3] is None]  # [2:]: cycles sampled before p_s changed
    assert len(applied) > 10, backend.applied[-5:]
    assert all(a[0] == 3.0 and a[1] == -3.0 and 0.0 < a[2] < 0.03 for a in applied), applied[-3:]
    st = bridge.status()
    assert st["guard"]["clamps"]["torque"] >= len(applied) and st["guard"]["clamps"]["end_stop"] >= len(applied)
    assert not st["safe_state"] and st["safe_reason"] is None
    # an angle outside the envelope: the rig is held safe, with the reason
    backend.theta_p1 = 2.7
    applied = _phase(backend, 0.3)
    assert all(a == (0.0, 0.0, 0.0, 0.0) for a in applied[2:]), applied[:5]
    st = bridge.status()
    assert st["safe_state"] and st["guard"]["tripped"] == "theta_p1 = 2.700 rad outside +-2.5 rad"
    assert st["safe_reason"] == "guard: theta_p1 = 2.700 rad outside +-2.5 rad"


def test_a_rogue_session_is_refused_counted_and_reported_as_a_second_commander(bridge_and_engine):
    bridge, backend, engine = bridge_and_engine
    ep = bridge.cfg.listen[0]
    rogue = Engine(ep, E2, token=False)
    try:
        rogue.answer = lambda f: (f.seq, 3.0, -3.0, 0.3, f.epoch)  # well-formed, answering every frame
        applied = _phase(backend, 0.5)
        assert applied and all(a == (0.0, 0.0, 0.0, 0.0) for a in applied), applied[-3:]
        st = bridge.status()
        assert st["commands"]["refused"]["epoch"] > 20 and st["commands"]["accepted"] == 0
        (r,) = st["authority"]["rivals"]
        assert r["engine"] == f"{E2:08x}" and r["frames"] > 20 and not r["token"]
        assert r["first_seen_unix"] <= r["last_seen_unix"] <= time.time()
        # the bound engine still commands through it
        engine.answer = lambda f: (f.seq, 0.5, 0.0, 0.0, f.epoch)
        applied = _phase(backend, 0.3)
        assert any(a == (0.5, 0.0, 0.0, None) for a in applied) and not any(a[0] == 3.0 for a in applied)
    finally:
        rogue.close()
