"""The TwinCAT backend against pyads' own ADS test server (AdsTestServer + AdvancedHandler) on loopback.

Each test runs its own "PLC" on a free 127.0.0.1 port, holding PLCVariables named as in the symbol map; the
backend connects with ip "127.0.0.1:PORT". One ADS connection per host at a time (pyads), so every test closes
its backend before the next opens one.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from pathlib import Path

import pytest

pyads = pytest.importorskip("pyads")
from procs import free_port  # noqa: E402
from pyads import constants as C  # noqa: E402
from pyads.testserver import AdsTestServer, AdvancedHandler, PLCVariable  # noqa: E402
from pyads.testserver.handler import AmsResponseData  # noqa: E402

from hardware_bridge import protocol as P  # noqa: E402
from hardware_bridge.twincat import (  # noqa: E402
    COMMANDS,
    DEFAULT_SYMBOLS,
    SENSORS,
    ADSLinkError,
    SymbolMap,
    SymbolMapError,
    TwinCATBackend,
    TwinCATSettings,
)

NET_ID = "127.0.0.1.1.1"
TYPES = {
    "LREAL": C.ADST_REAL64,
    "REAL": C.ADST_REAL32,
    "DINT": C.ADST_INT32,
    "BOOL": C.ADST_BIT,
    "UDINT": C.ADST_UINT32,
    "USINT": C.ADST_UINT8,
}
#: the PLC's values of the default map (SI units: scale 1)
PLC_SI = {
    "theta_p1": 0.12,
    "theta_p2": -0.34,
    "p_s": 0.05,
    "acc_x": 0.1,
    "acc_y": -0.2,
    "acc_z": 9.81,
    "gyro_x": 0.01,
    "gyro_y": -0.02,
    "gyro_z": 0.03,
}


class PlcHandler(AdvancedHandler):
    """AdvancedHandler answering an unknown symbol name with ADS error 1808 (symbol not found), as TwinCAT does
    (the stock handler raises KeyError in its thread and the client times out), and reporting `ads_state`
    (the stock one is always RUN) so a test can stop the PLC."""

    ads_state = C.ADSSTATE_RUN

    def handle_request(self, request):
        command = struct.unpack("<H", request.ams_header.command_id)[0]
        if command == C.ADSCOMMAND_READSTATE and self.ads_state != C.ADSSTATE_RUN:
            state = struct.pack("<H", struct.unpack("<H", request.ams_header.state_flags)[0] | 1)
            return AmsResponseData(state, request.ams_header.error_code, struct.pack("<IHH", 0, self.ads_state, 0))
        try:
            return super().handle_request(request)
        except KeyError:
            state = struct.pack("<H", struct.unpack("<H", request.ams_header.state_flags)[0] | 1)
            return AmsResponseData(state, request.ams_header.error_code, struct.pack("<II", 1808, 0))


class Plc:
    """A test "PLC": variables {name: (value, PLC type)} served on 127.0.0.1:<free port>."""

    def __init__(self, variables: dict[str, tuple[float, str]]) -> None:
        self.handler = PlcHandler()
        for name, (value, typ) in variables.items():
            self.handler.add_variable(PLCVariable(name, value, TYPES[typ], typ))
        self.server = AdsTestServer(handler=self.handler, ip_address="127.0.0.1", port=0, logging=False)
        self.port = self.server.server.getsockname()[1]
        self.server.server.listen(5)  # accept before the thread runs (run() listens again: harmless)
        self.server.start()

    def __getitem__(self, name: str):
        var = self.handler.get_variable_by_name(name)
        return struct.unpack(C.DATATYPE_MAP[C.ads_type_to_ctype[var.ads_type]], var.value)[0]

    def requests(self) -> int:
        return len(self.server.request_history)

    def close(self) -> None:
        self.server.close()


def default_variables(smap: SymbolMap | None = None) -> dict[str, tuple[float, str]]:
    smap = smap or SymbolMap.load()
    out = {s.symbol: (PLC_SI[s.name], "LREAL") for s in smap.sensors}
    out |= {s.symbol: (1.0, "LREAL") for s in smap.commands}  # stale torques from before the bridge
    out |= {smap.enable: (True, "BOOL"), smap.heartbeat: (0, "UDINT")}
    return out


def settings(plc: Plc, **kw) -> TwinCATSettings:
    return TwinCATSettings(NET_ID, 851, ip=f"127.0.0.1:{plc.port}", timeout_ms=kw.pop("timeout_ms", 300), **kw)


@pytest.fixture
def plc():
    p = Plc(default_variables())
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def backend(plc):
    b = TwinCATBackend(settings(plc))
    try:
        yield b
    finally:
        b.close()


# ------------------------------------------------------------------------------------------ cycles
def test_start_writes_the_safe_state_and_the_default_map_reads_si_values(plc, backend):
    smap = backend.map
    assert [plc[s.symbol] for s in smap.commands] == [0.0, 0.0, 0.0] and plc[smap.enable] is False
    f = backend.sample(7, 42)
    assert (f.seq, f.epoch) == (7, 42)
    assert (f.theta_p1, f.theta_p2, f.p_s) == (0.12, -0.34, 0.05)
    assert f.acc == (0.1, -0.2, 9.81) and f.gyro == (0.01, -0.02, 0.03)
    assert f.status & P.ST_SAFE and not f.status & P.ST_EMULATED
    assert P.decode_sensors(f.encode()).theta_p1 == 0.12  # a valid wire frame


@pytest.mark.parametrize("mode, calls", [("sum", 1), ("per_symbol", 10)])
def test_scale_and_offset_convert_counts_and_degrees_in_one_ads_call_per_cycle(tmp_path: Path, mode, calls):
    doc = (
        f'[sensors]\ntheta_p1 = {{ symbol = "MAIN.nEnc1", scale = {2 * math.pi / 2**17!r} }}\n'
        'theta_p2 = { symbol = "MAIN.fDeg2", scale = 0.017453292519943295, offset = -0.1 }\n'
        + "".join(f'{n} = "MAIN.{n}"\n' for n in SENSORS[2:])
        + 't_rig = { symbol = "MAIN.nMs", scale = 0.001 }\n'
        '[commands]\ntau_p1 = { symbol = "MAIN.fTau1mNm", scale = 0.001 }\ntau_p2 = "MAIN.fTau2"\n'
        'v_s_cmd = { symbol = "MAIN.fVmm", scale = 0.001, offset = 0.0 }\n'
    )
    (tmp_path / "m.toml").write_text(doc)
    smap = SymbolMap.load(tmp_path / "m.toml")
    assert smap.enable is None and smap.heartbeat is None
    plc = Plc(
        {
            "MAIN.nEnc1": (2**15, "DINT"),
            "MAIN.fDeg2": (90.0, "REAL"),
            "MAIN.nMs": (12_345, "UDINT"),
            **{f"MAIN.{n}": (PLC_SI[n], "LREAL") for n in SENSORS[2:]},
            **{s.symbol: (0.0, "REAL") for s in smap.commands},
        }
    )
    b = TwinCATBackend(settings(plc, read_mode=mode), smap)
    try:
        n0 = plc.requests()
        f = b.sample(1, 1)
        assert plc.requests() - n0 == calls
        assert f.theta_p1 == pytest.approx(math.pi / 2, abs=1e-12)  # a quarter of 2^17 counts
        assert f.theta_p2 == pytest.approx(math.pi / 2 - 0.1, abs=1e-6)
        assert f.t_rig == pytest.approx(12.345) and f.p_s == 0.05
        n0 = plc.requests()
        b.apply(1.5, -0.25, 0.2, None)
        assert plc.requests() - n0 == 1  # commands in one sum-write
        assert (plc["MAIN.fTau1mNm"], plc["MAIN.fTau2"], plc["MAIN.fVmm"]) == pytest.approx((1500.0, -0.25, 200.0))
    finally:
        b.close()
        plc.close()


def test_apply_writes_commands_enable_and_heartbeat_and_limits_with_status_bits(plc, backend):
    m = backend.map
    beat = plc[m.heartbeat]
    backend.apply(1.0, -2.0, 0.1, None)
    assert [plc[s.symbol] for s in m.commands] == [1.0, -2.0, 0.1] and plc[m.enable] is True
    assert plc[m.heartbeat] == beat + 1
    f = backend.sample(1, 1)
    assert f.status == 0
    backend.apply(5.0, -4.0, -0.5, None)
    assert [plc[s.symbol] for s in m.commands] == [3.0, -3.0, -0.3]
    assert backend.sample(2, 1).status == P.ST_TORQUE_LIMIT | P.ST_SPEED_LIMIT
    backend.apply(0.5, 3.5, 0.0, None)
    assert backend.sample(3, 1).status == P.ST_TORQUE_LIMIT
    backend.apply(0.5, 0.5, 0.31, None)
    assert backend.sample(4, 1).status == P.ST_SPEED_LIMIT
    assert plc[m.heartbeat] == beat + 4


@pytest.mark.parametrize("safe_after", [0.0, 0.004])
def test_the_watchdog_safe_state_writes_zeros_and_enable_false_from_this_cycle(plc, backend, safe_after):
    m = backend.map
    backend.apply(1.0, 1.0, 0.1, None)
    backend.apply(1.0, 1.0, 0.1, safe_after)
    assert [plc[s.symbol] for s in m.commands] == [0.0, 0.0, 0.0] and plc[m.enable] is False
    assert backend.sample(1, 1).status & P.ST_SAFE
    backend.apply(float("nan"), 0.0, 0.0, None)  # never reaches the PLC: safe instead
    assert plc[m.commands[0].symbol] == 0.0 and backend.safe


def test_close_writes_the_safe_state_is_idempotent_and_never_raises(plc):
    b = TwinCATBackend(settings(plc))
    b.apply(2.0, 2.0, 0.2, None)
    b.close()
    assert [plc[s.symbol] for s in b.map.commands] == [0.0, 0.0, 0.0] and plc[b.map.enable] is False
    b.close()
    b2 = TwinCATBackend(settings(plc, timeout_ms=100))
    plc.close()
    b2.close()  # the PLC is gone: still no exception


def test_the_heartbeat_wraps_at_its_plc_type():
    smap = SymbolMap.load()
    plc = Plc({**default_variables(smap), smap.heartbeat: (0, "USINT")})
    b = TwinCATBackend(settings(plc), smap)
    try:
        for _ in range(299):  # the start wrote 1
            b.apply(0.0, 0.0, 0.0, None)
        assert plc[smap.heartbeat] == 300 % 256
    finally:
        b.close()
        plc.close()


# ------------------------------------------------------------------------------------------ errors
def test_a_missing_plc_symbol_fails_at_start_naming_key_and_symbol():
    smap = SymbolMap.load()
    variables = default_variables(smap)
    del variables["GVL_UMM.fGyroY"]
    plc = Plc(variables)
    try:
        t0 = time.monotonic()
        with pytest.raises(SymbolMapError, match=r"\[sensors\] gyro_y = 'GVL_UMM.fGyroY': no such symbol"):
            TwinCATBackend(settings(plc), smap)
        # at start, not after an ADS timeout or retries (300 ms each here): 1 s holds on a machine 3x slower
        assert time.monotonic() - t0 < 1.0
    finally:
        plc.close()


def test_a_command_symbol_of_an_integer_type_is_refused_at_start():
    smap = SymbolMap.load()
    plc = Plc({**default_variables(smap), "GVL_UMM.fTauP2": (0, "DINT")})
    try:
        with pytest.raises(
            SymbolMapError,
            match=r"\[commands\] tau_p2 = 'GVL_UMM.fTauP2': PLC type DINT, "
            r"allowed LREAL, REAL",
        ):
            TwinCATBackend(settings(plc), smap)
    finally:
        plc.close()


def test_an_ads_failure_in_a_cycle_raises_ads_link_error_and_no_frame():
    plc = Plc(default_variables())
    b = TwinCATBackend(settings(plc, timeout_ms=100))
    try:
        b.sample(0, 0)
        plc.close()
        with pytest.raises(ADSLinkError, match=r"PLC 127.0.0.1.1.1:851: reading the sensors"):
            b.sample(1, 0)
        with pytest.raises(ADSLinkError, match="writing the commands"):
            b.apply(0.1, 0.1, 0.0, None)
    finally:
        b.close()


def test_a_plc_that_leaves_run_is_noticed_within_state_every_cycles():
    plc = Plc(default_variables())
    b = TwinCATBackend(settings(plc, state_every=5))
    try:
        for k in range(7):
            b.sample(k, 0)  # RUN: the state is read every 5th cycle and passes
        plc.handler.ads_state = C.ADSSTATE_STOP  # values still readable, but frozen
        with pytest.raises(ADSLinkError, match=r"ADS state 6, not RUN \(5\): the PLC left RUN"):
            for k in range(7, 7 + 5):
                b.sample(k, 0)
    finally:
        b.close()


def test_a_stopped_plc_is_refused_at_start():
    plc = Plc(default_variables())
    plc.handler.ads_state = C.ADSSTATE_CONFIG
    try:
        with pytest.raises(ADSLinkError, match=r"not RUN.*start the PLC"):
            TwinCATBackend(settings(plc))
    finally:
        plc.close()


def test_no_plc_at_the_address_is_an_ads_link_error_at_start():
    port = free_port()
    with pytest.raises(ADSLinkError, match=r"PLC 127\.0\.0\.1\.1\.1:851"):
        TwinCATBackend(TwinCATSettings(NET_ID, ip=f"127.0.0.1:{port}", timeout_ms=100))


# ------------------------------------------------------------------------------------------ the symbol map
def _doc(**changes) -> dict:
    doc = {
        "sensors": {n: f"S.{n}" for n in SENSORS},
        "commands": {n: f"C.{n}" for n in COMMANDS},
        "control": {"enable": "C.bEnable", "heartbeat": "C.nBeat"},
    }
    for path, v in changes.items():
        table, _, key = path.partition("__")
        if v is None:
            del doc[table][key]
        else:
            doc[table][key] = v
    return doc


def test_the_stepper_command_under_its_old_key_loads_for_one_release_and_warns():
    """[commands] v_s became v_s_cmd (README, Changelog): the same map, with a warning naming the new key."""
    doc = _doc()
    doc["commands"]["v_s"] = doc["commands"].pop("v_s_cmd")
    with pytest.warns(FutureWarning, match=r"\[commands\] v_s is deprecated; name it v_s_cmd"):
        old = SymbolMap.from_dict(doc)
    assert old == SymbolMap.from_dict(_doc())


def test_the_default_map_loads_with_every_signal():
    m = SymbolMap.load(DEFAULT_SYMBOLS)
    assert [s.name for s in m.sensors] == list(SENSORS) and [s.name for s in m.commands] == list(COMMANDS)
    assert m.enable and m.heartbeat and all(s.scale == 1.0 and s.offset == 0.0 for s in m.sensors)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"sensors__p_s": None}, r"\[sensors\] missing p_s \(required: theta_p1, "),
        ({"commands__v_s_cmd": None}, r"\[commands\] missing v_s_cmd"),
        ({"sensors__theta_p3": "X.y"}, r"\[sensors\]: unknown key 'theta_p3' \(= 'X.y'\); allowed: acc_x"),
        (
            {"sensors__p_s": {"symbol": "S.p", "gain": 2}},
            r"\[sensors\] p_s: unknown key 'gain' \(= 2\); allowed: "
            r"offset, scale, symbol",
        ),
        ({"sensors__p_s": {"symbol": "S.p", "scale": "1e-3"}}, r"\[sensors\] p_s.scale = '1e-3': must be a finite"),
        ({"sensors__p_s": {"symbol": "S.p", "scale": 0}}, r"p_s.scale = 0: must be a finite non-zero number"),
        ({"sensors__p_s": {"symbol": "S.p", "offset": True}}, r"p_s.offset = True: must be a finite number"),
        ({"sensors__p_s": {"symbol": "S.p", "scale": math.inf}}, r"p_s.scale = inf"),
        ({"sensors__p_s": 7}, r"\[sensors\] p_s = 7: must be a table"),
        ({"sensors__p_s": {"scale": 2.0}}, r"\[sensors\] p_s.symbol = None: must be a PLC symbol name"),
        ({"sensors__p_s": "has space"}, r"p_s.symbol = 'has space'"),
        ({"control__enable": 1}, r"\[control\] enable = 1: must be a PLC symbol name"),
        ({"control__safe": "C.b"}, r"\[control\]: unknown key 'safe'"),
        (
            {"commands__tau_p2": "C.tau_p1"},
            r"\[commands\] tau_p2 = 'C.tau_p1': the same PLC symbol as \[commands\] "
            r"tau_p1",
        ),
    ],
)
def test_symbol_map_errors_name_the_key_the_value_and_what_is_allowed(changes, message):
    with pytest.raises(SymbolMapError, match=message):
        SymbolMap.from_dict(_doc(**changes), "m.toml")


def test_unknown_top_level_tables_and_bad_toml_are_refused(tmp_path: Path):
    with pytest.raises(SymbolMapError, match=r"m.toml: top level: unknown key 'sensor' .*allowed: commands, control"):
        SymbolMap.from_dict({**_doc(), "sensor": {}}, "m.toml")
    with pytest.raises(SymbolMapError, match=r"\[sensors\] missing; required"):
        SymbolMap.from_dict({"commands": _doc()["commands"]}, "m.toml")
    (tmp_path / "bad.toml").write_text("[sensors\ntheta_p1 = ")
    with pytest.raises(SymbolMapError, match=r"bad\.toml: not valid TOML"):
        SymbolMap.load(tmp_path / "bad.toml")
    with pytest.raises(SymbolMapError, match=r"none\.toml: cannot read the symbol map: No such file"):
        SymbolMap.load(tmp_path / "none.toml")


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"ams_net_id": "5.12.34.56.1"}, "ams_net_id = '5.12.34.56.1'"),
        ({"ams_net_id": None}, "ams_net_id = None"),
        ({"ams_net_id": "5.12.34.256.1.1"}, "0-255"),
        ({"ams_port": 0}, "ams_port = 0"),
        ({"read_mode": "struct"}, "read_mode = 'struct': allowed sum, per_symbol"),
        ({"timeout_ms": 0}, "timeout_ms"),
    ],
)
def test_settings_are_checked(kw, message):
    with pytest.raises(ValueError, match=message):
        TwinCATSettings(**{"ams_net_id": "5.12.34.56.1.1", **kw})


# ------------------------------------------------------------------------------------------ the bridge loop
def test_the_bridge_loop_publishes_plc_frames_applies_commands_and_goes_safe_without_them():
    import zenoh

    from hardware_bridge.bridge import Bridge, BridgeConfig, make_backend, zenoh_config

    plc = Plc(default_variables())
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = BridgeConfig(
        robot="tc1",
        backend="twincat",
        listen=(ep,),
        extra={"ams_net_id": NET_ID, "ams_port": 851, "ip": f"127.0.0.1:{plc.port}", "symbols": None},
    )
    backend = make_backend(cfg)
    m = backend.map
    assert backend.name == "twincat" and plc[m.commands[0].symbol] == 0.0  # the stale 1.0 overwritten at start
    bridge = Bridge(cfg, backend)
    engine = zenoh.open(zenoh_config(connect=(ep,)))
    frames: list[P.SensorFrame] = []
    commanding = threading.Event()
    commanding.set()
    pub = engine.declare_publisher(P.key_commands("tc1"))
    # the commander the bridge binds to: the engine token of epoch 99 (command authority, PROTOCOL.md)
    token = engine.liveliness().declare_token(P.key_alive("tc1", "engine", f"{99:08x}"))

    def on_frame(sample) -> None:
        f = P.decode_sensors(sample.payload.to_bytes())  # raises (and the test fails) on garbage
        frames.append(f)
        if commanding.is_set():
            pub.put(P.CommandFrame(len(frames), f.seq, 0.5, -0.5, 0.05, P.CMD_ENABLE, 99, f.epoch).encode())

    sub = engine.declare_subscriber(P.key_sensors("tc1"), on_frame)
    stop = threading.Event()
    loop = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    try:
        beat0 = plc[m.heartbeat]
        loop.start()
        deadline = time.monotonic() + 3.0
        while plc[m.commands[0].symbol] != 0.5 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert [plc[s.symbol] for s in m.commands] == [0.5, -0.5, 0.05] and plc[m.enable] is True
        time.sleep(0.1)
        commanding.clear()
        t_off = time.monotonic()
        while plc[m.commands[0].symbol] != 0.0 and time.monotonic() < t_off + 1.0:
            time.sleep(0.002)
        went_safe = time.monotonic() - t_off
        assert [plc[s.symbol] for s in m.commands] == [0.0, 0.0, 0.0] and plc[m.enable] is False
        # the 50 ms watchdog on a 10 ms cycle: 50-60 ms of waiting and well under a millisecond of work per
        # cycle (benchmarks/bench_twincat.py measures it); the bound leaves 90 ms for scheduling on a loaded machine
        assert 0.03 < went_safe < 0.15, went_safe
        time.sleep(0.05)
    finally:
        stop.set()
        loop.join(2.0)
        sub.undeclare()
        pub.undeclare()
        token.undeclare()
        engine.close()
        bridge.close()
        plc.close()
    assert not loop.is_alive()
    assert len(frames) >= 15
    f = frames[-1]
    assert (f.theta_p1, f.theta_p2, f.p_s, f.acc, f.gyro) == (0.12, -0.34, 0.05, (0.1, -0.2, 9.81), (0.01, -0.02, 0.03))
    assert f.status == P.ST_SAFE and f.epoch == bridge.epoch
    assert any(fr.status == 0 for fr in frames)  # commanded, not safe, not emulated
    assert bridge.safe_entries >= 1 and bridge.status()["backend"] == "twincat"
    assert plc[m.heartbeat] - beat0 >= bridge.seq  # +1 per cycle (and one for the final safe write)


def test_a_lost_plc_ends_the_bridge_loop_with_ads_link_error_and_publishes_no_garbage():
    import zenoh

    from hardware_bridge.bridge import Bridge, BridgeConfig, zenoh_config

    plc = Plc(default_variables())
    ep = f"tcp/127.0.0.1:{free_port()}"
    bridge = Bridge(
        BridgeConfig(robot="tc2", backend="twincat", listen=(ep,)), TwinCATBackend(settings(plc, timeout_ms=100))
    )
    engine = zenoh.open(zenoh_config(connect=(ep,)))
    frames: list[bytes] = []
    sub = engine.declare_subscriber(P.key_sensors("tc2"), lambda s: frames.append(s.payload.to_bytes()))
    errors: list[BaseException] = []

    def run() -> None:
        try:
            bridge.run(stop)
        except BaseException as exc:
            errors.append(exc)

    stop = threading.Event()
    loop = threading.Thread(target=run, daemon=True)
    try:
        loop.start()
        deadline = time.monotonic() + 3.0
        while len(frames) < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        plc.close()
        loop.join(2.0)
        assert not loop.is_alive() and len(errors) == 1 and isinstance(errors[0], ADSLinkError), errors
        n = len(frames)
        time.sleep(0.05)
        assert len(frames) == n >= 5  # nothing after the failure
        assert all(P.decode_sensors(b).theta_p1 == 0.12 for b in frames)  # every published frame is PLC data
    finally:
        stop.set()
        loop.join(2.0)
        sub.undeclare()
        engine.close()
        bridge.close()
        plc.close()
