"""The TwinCAT backend of `umm bridge`: the rig's PLC (Beckhoff CX2040) over ADS (pyads), by a TOML symbol map.

Per cycle `sample()` makes ONE ADS sum-read of the sensor symbols and `apply()` ONE sum-write of the commands,
enable and heartbeat; values convert as ``SI = scale * PLC + offset``. The safe state (torques 0, velocity 0,
enable FALSE) applies from the cycle the watchdog fires (ADS cannot time a sub-period switch). Every symbol is
checked at start (`SymbolMapError`); an ADS failure in a cycle raises `ADSLinkError` (an OSError), which ends the
bridge loop: no stale or garbage frame is published, and the PLC's own heartbeat watchdog makes the rig safe.
Details: PROTOCOL.md, "TwinCAT backend".
"""

from __future__ import annotations

import math
import re
import time
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

from hardware_bridge.protocol import ST_SAFE, ST_SPEED_LIMIT, ST_TORQUE_LIMIT, SensorFrame

DEFAULT_SYMBOLS = Path(__file__).with_name("twincat_symbols.toml")
SENSORS = ("theta_p1", "theta_p2", "p_s", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")
COMMANDS = ("tau_p1", "tau_p2", "v_s_cmd")
TAU_MAX = 3.0  #: pendulum torque limit, N m (EmulatorSettings.tau_max)
V_MAX = 0.3  #: stepper speed limit, m/s (SliderDrive.v_max)
READ_MODES = ("sum", "per_symbol")
#: integer PLC types (heartbeat) and where the counter wraps: it counts 0 .. wrap - 1, inside the type's range
COUNTERS = {
    "SINT": 2**7,
    "USINT": 2**8,
    "BYTE": 2**8,
    "INT": 2**15,
    "UINT": 2**16,
    "WORD": 2**16,
    "DINT": 2**31,
    "UDINT": 2**32,
    "DWORD": 2**32,
    "LINT": 2**63,
    "ULINT": 2**64,
}
NUMERIC = {"LREAL", "REAL", *COUNTERS}  #: sensor types
_NET_ID = re.compile(r"^(\d{1,3})(\.\d{1,3}){5}$")


class SymbolMapError(ValueError):
    """The symbol map (TOML) or the PLC's symbols do not fit: names the TOML key, the value and what is allowed."""


class ADSLinkError(OSError):
    """An ADS call to the PLC failed (timeout, lost route, a per-symbol error): no frame this cycle."""


@dataclass(frozen=True)
class Signal:
    """One PLC symbol of a signal (`name`: a SENSORS or COMMANDS entry, or "t_rig"); SI = scale * PLC + offset."""

    name: str
    symbol: str  #: PLC symbol, e.g. "GVL_UMM.fThetaP1"
    scale: float = 1.0  #: SI units per PLC unit: 1 for rad/m/(m/s^2)/(rad/s)/(N m)/(m/s), pi/180 for degrees, ...
    offset: float = 0.0  #: SI units, added after scaling (an encoder zero, an IMU bias)


@dataclass(frozen=True)
class SymbolMap:
    """The PLC symbols of every signal: 9 sensors, 3 commands, optional t_rig (s), enable (BOOL), heartbeat."""

    sensors: tuple[Signal, ...]  #: in SENSORS order
    commands: tuple[Signal, ...]  #: in COMMANDS order
    t_rig: Signal | None = None  #: the PLC's clock, s; None: the bridge's clock (s since the backend started)
    enable: str | None = None  #: BOOL, TRUE while commands are valid, FALSE in the safe state
    heartbeat: str | None = None  #: integer counter, +1 per cycle, for the PLC's own watchdog
    source: str = "<symbols>"

    @classmethod
    def load(cls, path: str | Path = DEFAULT_SYMBOLS) -> SymbolMap:
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise SymbolMapError(f"{path}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise SymbolMapError(f"{path}: cannot read the symbol map: {exc.strerror or exc}") from None
        return cls.from_dict(doc, str(path))

    @classmethod
    def from_dict(cls, doc: dict, source: str = "<symbols>") -> SymbolMap:
        _keys(source, "top level", doc, {"sensors", "commands", "control"})
        sensors = _signals(source, "sensors", doc.get("sensors"), SENSORS, ("t_rig",))
        commands_doc = doc.get("commands")
        if isinstance(commands_doc, dict) and "v_s" in commands_doc and "v_s_cmd" not in commands_doc:
            # the name before 0.2 (README, Changelog): accepted for one release
            warnings.warn(f"{source}: [commands] v_s is deprecated; name it v_s_cmd", FutureWarning, stacklevel=2)
            commands_doc = {("v_s_cmd" if k == "v_s" else k): v for k, v in commands_doc.items()}
        commands = _signals(source, "commands", commands_doc, COMMANDS, ())
        control = doc.get("control", {})
        _keys(source, "[control]", control, {"enable", "heartbeat"})
        for k, v in control.items():
            if not _is_symbol(v):
                raise SymbolMapError(f"{source}: [control] {k} = {v!r}: must be a PLC symbol name (a string)")
        names = [(f"[sensors] {s.name}", s.symbol) for s in sensors.values()]
        names += [(f"[commands] {s.name}", s.symbol) for s in commands.values()]
        names += [(f"[control] {k}", v) for k, v in control.items()]
        seen: dict[str, str] = {}
        for key, sym in names:
            if sym in seen:
                raise SymbolMapError(f"{source}: {key} = {sym!r}: the same PLC symbol as {seen[sym]}")
            seen[sym] = key
        return cls(
            tuple(sensors[n] for n in SENSORS),
            tuple(commands[n] for n in COMMANDS),
            sensors.get("t_rig"),
            control.get("enable"),
            control.get("heartbeat"),
            source,
        )


def _keys(source: str, where: str, doc: object, allowed: set[str]) -> None:
    if not isinstance(doc, dict):
        raise SymbolMapError(f"{source}: {where} = {doc!r}: must be a table")
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise SymbolMapError(
            f"{source}: {where}: unknown key {unknown[0]!r} (= {doc[unknown[0]]!r}); "
            f"allowed: {', '.join(sorted(allowed))}"
        )


def _is_symbol(v: object) -> bool:
    return isinstance(v, str) and bool(v) and not any(c.isspace() for c in v)


def _signals(source: str, table: str, doc: object, required: tuple[str, ...], optional: tuple[str, ...]):
    if doc is None:
        raise SymbolMapError(f"{source}: [{table}] missing; required: {', '.join(required)}")
    _keys(source, f"[{table}]", doc, set(required) | set(optional))
    missing = [n for n in required if n not in doc]
    if missing:
        raise SymbolMapError(f"{source}: [{table}] missing {', '.join(missing)} (required: {', '.join(required)})")
    out: dict[str, Signal] = {}
    for name, v in doc.items():
        key = f"[{table}] {name}"
        entry = {"symbol": v} if isinstance(v, str) else v
        _keys(source, key, entry, {"symbol", "scale", "offset"})
        if not _is_symbol(entry.get("symbol")):
            raise SymbolMapError(
                f"{source}: {key}.symbol = {entry.get('symbol')!r}: must be a PLC symbol name "
                "(a non-empty string without spaces)"
            )
        scale, offset = entry.get("scale", 1.0), entry.get("offset", 0.0)
        for f, x in (("scale", scale), ("offset", offset)):
            bad = isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)
            if bad or (f == "scale" and x == 0):
                what = "a finite non-zero number (SI units per PLC unit)" if f == "scale" else "a finite number (SI)"
                raise SymbolMapError(f"{source}: {key}.{f} = {x!r}: must be {what}")
        out[name] = Signal(name, entry["symbol"], float(scale), float(offset))
    return out


@dataclass(frozen=True)
class TwinCATSettings:
    """Where the PLC is and how to talk to it."""

    ams_net_id: str  #: AMS net id of the CX2040, e.g. "5.12.34.56.1.1"
    ams_port: int = 851  #: ADS port of the PLC runtime (851: the first TwinCAT 3 PLC)
    ip: str | None = None  #: IP (or "IP:TCP-port") of the CX2040; None: the first 4 bytes of the net id
    symbols: str | Path | None = None  #: TOML symbol map; None: DEFAULT_SYMBOLS
    read_mode: str = "sum"  #: "sum": one ADS sum-read per cycle; "per_symbol": one read per symbol (fallback)
    timeout_ms: int = 200  #: ADS timeout of every call, ms
    #: Read the ADS state every this many cycles (10: 100 ms): a PLC gone to STOP/CONFIG keeps answering reads
    #: with frozen values, which must not pass for a live rig.
    state_every: int = 10

    def __post_init__(self) -> None:
        if (
            not isinstance(self.ams_net_id, str)
            or not _NET_ID.match(self.ams_net_id)
            or any(int(b) > 255 for b in self.ams_net_id.split("."))
        ):
            raise ValueError(f"ams_net_id = {self.ams_net_id!r}: need six bytes 0-255 like 5.12.34.56.1.1")
        if not (isinstance(self.ams_port, int) and 0 < self.ams_port < 65536):
            raise ValueError(f"ams_port = {self.ams_port!r}: need 1-65535 (PLC runtime 1: 851)")
        if self.read_mode not in READ_MODES:
            raise ValueError(f"read_mode = {self.read_mode!r}: allowed {', '.join(READ_MODES)}")
        if not (isinstance(self.timeout_ms, int) and self.timeout_ms > 0):
            raise ValueError(f"timeout_ms = {self.timeout_ms!r}: need a positive integer")
        if not (isinstance(self.state_every, int) and self.state_every > 0):
            raise ValueError(f"state_every = {self.state_every!r}: need a positive integer (cycles)")

    @classmethod
    def from_extra(cls, extra: dict) -> TwinCATSettings:
        """From `BridgeConfig.extra` (keys of `umm bridge`: symbols, ams_net_id, ams_port, ip)."""
        kw = {k: extra[k] for k in ("ams_port", "ip", "symbols", "read_mode", "timeout_ms") if extra.get(k)}
        return cls(extra.get("ams_net_id"), **kw)


class TwinCATBackend:
    """The rig's PLC behind the bridge (module docstring). Opens, checks every symbol, writes the safe state."""

    name = "twincat"

    def __init__(self, settings: TwinCATSettings, symbols: SymbolMap | None = None) -> None:
        import pyads

        self._pyads = pyads
        self.s = settings
        self.map = symbols or SymbolMap.load(settings.symbols or DEFAULT_SYMBOLS)
        self.where = f"PLC {settings.ams_net_id}:{settings.ams_port}"
        self._read = [s.symbol for s in (*self.map.sensors, *((self.map.t_rig,) if self.map.t_rig else ()))]
        self.safe, self._bits, self._beat, self._beat_mod = True, 0, 0, 2**15
        self._closed, self._t0, self._symbols, self._cycles = False, time.monotonic(), {}, 0
        self.conn = pyads.Connection(settings.ams_net_id, settings.ams_port, settings.ip)
        try:
            self._ads(self.conn.open, "opening the route")
            self._ads(self.conn.set_timeout, "setting the timeout", settings.timeout_ms)
            self._check_running("start the PLC")
            self._beat_mod = self._check_symbols()
            self.sample(0, 0)  # the cycle's read once: fills pyads' symbol cache, so cycles make one call
            self.apply(0.0, 0.0, 0.0, 0.0)
        except BaseException:
            self._ads_close()
            raise

    def _ads(self, fn, what: str, *args):
        try:
            return fn(*args)
        except self._pyads.ADSError as exc:
            raise ADSLinkError(f"{self.where}: {what}: {exc}") from exc

    def _check_running(self, advice: str) -> None:
        state, _ = self._ads(self.conn.read_state, "reading the ADS state")
        if state != self._pyads.ADSSTATE_RUN:
            raise ADSLinkError(f"{self.where}: ADS state {state}, not RUN ({self._pyads.ADSSTATE_RUN}): {advice}")

    def _check_symbols(self) -> int:
        """Every mapped symbol exists with an allowed type; returns where the heartbeat counter wraps."""
        m = self.map
        want = [(f"[sensors] {s.name}", s.symbol, NUMERIC) for s in (*m.sensors, *((m.t_rig,) if m.t_rig else ()))]
        want += [(f"[commands] {s.name}", s.symbol, {"LREAL", "REAL"}) for s in m.commands]
        want += [("[control] enable", m.enable, {"BOOL"})] if m.enable else []
        want += [("[control] heartbeat", m.heartbeat, set(COUNTERS))] if m.heartbeat else []
        mod = 2**15
        for key, sym, allowed in want:
            try:
                self._symbols[sym] = self.conn.get_symbol(sym)
                typ = self._symbols[sym].symbol_type
            except self._pyads.ADSError as exc:
                if exc.err_code == 1808:  # ADSERR_DEVICE_SYMBOLNOTFOUND
                    raise SymbolMapError(f"{m.source}: {key} = {sym!r}: no such symbol on {self.where}") from None
                raise ADSLinkError(f"{self.where}: looking up {key} = {sym!r}: {exc}") from exc
            if typ not in allowed:
                raise SymbolMapError(
                    f"{m.source}: {key} = {sym!r}: PLC type {typ}, allowed {', '.join(sorted(allowed))}"
                )
            mod = COUNTERS.get(typ, mod) if key.endswith("heartbeat") else mod
        return mod

    def sample(self, seq: int, epoch: int) -> SensorFrame:
        """The sensors now (one ADS sum-read), in SI units; ADSLinkError when the read failed or, checked every
        `state_every` cycles, the PLC has left RUN (its values would be frozen)."""
        self._cycles += 1
        if self._cycles % self.s.state_every == 0:
            self._check_running("the PLC left RUN: its values are frozen")
        if self.s.read_mode == "sum":
            raw = self._ads(self.conn.read_list_by_name, "reading the sensors", self._read)
        else:
            raw = {s: self._ads(self._symbols[s].read, f"reading {s}") for s in self._read}
        bad = [f"{k}: {v}" for k, v in raw.items() if isinstance(v, str | list) or v is None]
        if bad:
            raise ADSLinkError(f"{self.where}: reading the sensors: {'; '.join(bad)}")
        v = [s.scale * float(raw[s.symbol]) + s.offset for s in self.map.sensors]
        t = self.map.t_rig
        t_rig = t.scale * float(raw[t.symbol]) + t.offset if t else time.monotonic() - self._t0
        return SensorFrame(
            seq,
            t_rig,
            v[0],
            v[1],
            v[2],
            (v[3], v[4], v[5]),
            (v[6], v[7], v[8]),
            (ST_SAFE if self.safe else 0) | self._bits,
            epoch,
        )

    def apply(self, tau_p1: float, tau_p2: float, v_s_cmd: float, safe_after_s: float | None) -> None:
        """Write the limited command (one ADS sum-write); the safe state from this cycle when safe_after_s is set."""
        bits = ST_TORQUE_LIMIT if abs(tau_p1) > TAU_MAX or abs(tau_p2) > TAU_MAX else 0
        bits |= ST_SPEED_LIMIT if abs(v_s_cmd) > V_MAX else 0
        safe = safe_after_s is not None or not all(map(math.isfinite, (tau_p1, tau_p2, v_s_cmd)))
        u = (
            (0.0, 0.0, 0.0)
            if safe
            else (
                min(max(tau_p1, -TAU_MAX), TAU_MAX),
                min(max(tau_p2, -TAU_MAX), TAU_MAX),
                min(max(v_s_cmd, -V_MAX), V_MAX),
            )
        )
        self._write(u, not safe)
        self.safe, self._bits = safe, bits

    def _write(self, u: tuple[float, float, float], enable: bool) -> None:
        out: dict[str, object] = {s.symbol: (x - s.offset) / s.scale for s, x in zip(self.map.commands, u, strict=True)}
        if self.map.enable:
            out[self.map.enable] = enable
        if self.map.heartbeat:
            self._beat = (self._beat + 1) % self._beat_mod
            out[self.map.heartbeat] = self._beat
        res = self._ads(self.conn.write_list_by_name, "writing the commands", out)
        bad = [f"{k}: {v}" for k, v in res.items() if v != "no error"]
        if bad:
            raise ADSLinkError(f"{self.where}: writing the commands: {'; '.join(bad)}")

    def close(self) -> None:
        """The safe state (torques 0, velocity 0, enable FALSE), then the connection closed; idempotent, no raise."""
        if self._closed:
            return
        self._closed = True
        try:
            self._write((0.0, 0.0, 0.0), False)
            self.safe = True
        except Exception:
            pass
        self._ads_close()

    def _ads_close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # already closed, or pyads failing to delete the route: nothing left to do
            pass
