"""One place where every Zenoh session of ours gets its config: the user's Zenoh file, our defaults under it.

Both ends use it (`umm bridge`: `bridge.Bridge`; `umm serve --backend zenoh`: `engine_link.ZenohRig`), so
TLS, authentication and access control are set the way Zenoh sets them, in Zenoh's own JSON5 format, and the
same file works with `zenohd`.

**The merge rule.** The file is `--zenoh-config FILE`, else the file named by the environment variable
`ZENOH_CONFIG` (the flag wins; an empty variable counts as unset), else none. Zenoh parses and validates the
whole file (`zenoh.Config.from_json5`). Then each of our defaults below is inserted *only at a key the file does
not set*; a key counts as set when the file's JSON5 text has it (a nested object down to that key, whatever its
value, even Zenoh's own default): what the file sets wins, what it leaves out gets ours.

- `mode`: `peer` for a driving engine, `client` for a read-only watcher; for the bridge and any other session
  (tests, tools) `peer` if it listens, else `client` (a bridge that only connects, to a router, is its client);
- `scouting/multicast/enabled`: `false`;
- `transport/link/tx/lease`: 1000 (ms);
- `connect/endpoints`: the `--connect` endpoints, else `[]` (or the default endpoint, below);
- `listen/endpoints`: the `--listen` endpoints, else `[]`: no listener nobody asked for (Zenoh's own default
  is `tcp/[::]:0`, every interface, an ephemeral port);
- `connect/timeout_ms`, in client mode only: 10000 (a watcher started just before its bridge waits up to 10 s).

The default endpoint (`tcp/127.0.0.1:7447`: the bridge listens there, an engine connects there) is used only
when neither the flags nor the file name any endpoint. An explicit `--connect` / `--listen` that the file
overrides is not silently dropped: it is listed in `ignored` (the CLIs print it).

Why clients: a Zenoh 1.10.2 peer forwards data only for its clients, never between two other peers, and a
router neither (peers are expected to mesh by listening; measured). A watcher that opens no listener therefore
sees the driving engine's commands only as a client of the bridge, which routes them to it; behind a router, the
bridge and the engine must not both be peers (the bridge that only connects is a client).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: The environment variable Zenoh's own tools read for a config file.
ENV_VAR = "ZENOH_CONFIG"
LEASE_MS = 1000
CLIENT_CONNECT_TIMEOUT_MS = 10_000


class ZenohConfigError(ValueError):
    """A Zenoh config file that cannot be read, parsed or validated (the message names the file)."""


def resolve_config_file(
    flag: str | os.PathLike | None, environ: Mapping[str, str] | None = None
) -> tuple[Path | None, str | None]:
    """The config file to use and where it was named: (path, "--zenoh-config" | "ZENOH_CONFIG"), or (None, None).

    The flag wins over the environment variable; an empty flag or variable counts as not given.
    """
    env = os.environ if environ is None else environ
    if flag:
        return Path(flag), "--zenoh-config"
    if env.get(ENV_VAR):
        return Path(env[ENV_VAR]), ENV_VAR
    return None, None


def _has(doc: Any, key: str) -> bool:
    """Whether the parsed file sets `key` ("a/b/c"): nested objects down to it, whatever its value."""
    node = doc
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def _get(doc: Any, key: str) -> Any:
    node = doc
    for part in key.split("/"):
        node = node[part]
    return node


def _endpoints(value: Any, mode: str) -> list[str]:
    """Endpoints of a listen/connect `endpoints` value: a list, or Zenoh's per-mode object {peer: [...], ...}."""
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(v) for v in value] if isinstance(value, list) else []


@dataclass(frozen=True)
class MergedConfig:
    """A Zenoh config ready to open, and how it came about (for status reports and the CLIs)."""

    config: Any  #: the zenoh.Config
    file: Path | None  #: the user's file, if any
    source: str | None  #: "--zenoh-config" or "ZENOH_CONFIG"
    mode: str
    listen: tuple[str, ...]  #: the configured listen endpoints (after the merge)
    connect: tuple[str, ...]  #: the configured connect endpoints (after the merge)
    defaults: dict[str, Any] = field(default_factory=dict)  #: our defaults inserted, key -> value
    from_file: tuple[str, ...] = ()  #: keys of ours the file set (its values were kept)
    ignored: tuple[str, ...] = ()  #: explicit flags the file overrode, as text

    def describe(self) -> dict[str, object]:
        """The merge as JSON-able data (status reports)."""
        return {
            "config_file": str(self.file) if self.file else None,
            "config_source": self.source,
            "mode": self.mode,
            "listen": list(self.listen),
            "connect": list(self.connect),
            "defaults_applied": sorted(self.defaults),
            "set_by_file": list(self.from_file),
            "ignored_flags": list(self.ignored),
        }


def merged_config(
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    lease_ms: int = LEASE_MS,
    config_file: str | os.PathLike | None = None,
    source: str | None = None,
    mode: str | None = None,
    default_endpoint: str | None = None,
    default_role: str = "connect",
) -> MergedConfig:
    """Our Zenoh config merged under the user's file (module docstring: the rule).

    `connect`/`listen` are the explicit endpoints (flags); `mode` the caller's default mode (None: peer if it
    listens, else client); `default_endpoint` is used, on `default_role` ("connect" or "listen"), only when no
    endpoint is named anywhere. Raises ZenohConfigError for an unreadable or invalid file.
    """
    import zenoh

    if default_role not in ("connect", "listen"):
        raise ValueError(f"default_role = {default_role!r}: allowed 'connect', 'listen'")
    doc: dict = {}
    path = Path(config_file) if config_file else None
    if path is not None:
        import json5

        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ZenohConfigError(f"Zenoh config {path}: cannot read it ({exc.strerror or exc})") from None
        try:
            doc = json5.loads(text)
        except ValueError as exc:
            raise ZenohConfigError(f"Zenoh config {path}: not valid JSON5: {exc}") from None
        if not isinstance(doc, dict):
            raise ZenohConfigError(f"Zenoh config {path}: the top level must be an object, not {type(doc).__name__}")
        try:
            cfg = zenoh.Config.from_json5(text)
        except Exception as exc:  # zenoh.ZError: unknown key, wrong type
            raise ZenohConfigError(f"Zenoh config {path}: refused by Zenoh: {exc}") from None
    else:
        cfg = zenoh.Config()
    source = source or ("--zenoh-config" if path is not None else None)

    file_listen = _has(doc, "listen/endpoints")
    file_connect = _has(doc, "connect/endpoints")
    ignored = []
    if file_connect and connect:
        ignored.append(f"--connect {' '.join(connect)} (the file sets connect/endpoints)")
    if file_listen and listen:
        ignored.append(f"--listen {' '.join(listen)} (the file sets listen/endpoints)")
    want_listen, want_connect = list(listen), list(connect)
    file_mode = str(doc["mode"]) if _has(doc, "mode") else None

    def configured(key: str, wanted: list[str], m: str) -> list[str]:
        return _endpoints(_get(doc, key), m) if _has(doc, key) else wanted

    m0 = file_mode or mode or "peer"
    if default_endpoint and not (
        configured("listen/endpoints", want_listen, m0) or configured("connect/endpoints", want_connect, m0)
    ):
        (want_listen if default_role == "listen" else want_connect).append(default_endpoint)
    eff_mode = file_mode or mode or ("peer" if configured("listen/endpoints", want_listen, "peer") else "client")
    eff_listen = configured("listen/endpoints", want_listen, eff_mode)
    eff_connect = configured("connect/endpoints", want_connect, eff_mode)

    ours: dict[str, Any] = {
        "mode": eff_mode,
        "scouting/multicast/enabled": False,
        "transport/link/tx/lease": int(lease_ms),
        "connect/endpoints": want_connect,
        "listen/endpoints": want_listen,
    }
    if eff_mode == "client":
        ours["connect/timeout_ms"] = CLIENT_CONNECT_TIMEOUT_MS
    inserted, kept = {}, []
    for key, value in ours.items():
        if _has(doc, key):
            kept.append(key)
            continue
        cfg.insert_json5(key, json.dumps(value))
        inserted[key] = value
    return MergedConfig(
        cfg, path, source, eff_mode, tuple(eff_listen), tuple(eff_connect), inserted, tuple(kept), tuple(ignored)
    )


# ------------------------------------------------------------------------------------------------ reporting
def _proc_inodes(pid: str = "self") -> set[int]:
    """Socket inodes of the process's open file descriptors (Linux /proc; empty elsewhere)."""
    out = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return out
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(int(target[8:-1]))
    return out


def _decode_addr(hexaddr: str) -> tuple[str, int]:
    """'0100007F:1D17' (or the 32-hex-digit IPv6 form) from /proc/net/* -> ('127.0.0.1', 7447) / ('::1', ...)."""
    import ipaddress

    host, port = hexaddr.split(":")
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        ip = ipaddress.IPv4Address(raw[::-1])
    else:  # four 32-bit words, each in host (little-endian) order
        ip = ipaddress.IPv6Address(b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4)))
    return str(ip), int(port, 16)


def listening_sockets(pid: int | str = "self") -> list[tuple[str, str, int]]:
    """The process's listening sockets as (proto "tcp"|"udp", address, port): TCP in LISTEN, UDP bound and
    unconnected. Read from /proc (Linux); empty where /proc is not there. Tests use it on other pids too."""
    inodes = _proc_inodes(str(pid))
    out = []
    for name, proto, state in (
        ("tcp", "tcp", "0A"),
        ("tcp6", "tcp", "0A"),
        ("udp", "udp", "07"),
        ("udp6", "udp", "07"),
    ):
        try:
            lines = Path(f"/proc/{pid}/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and f[3] == state and int(f[9]) in inodes:
                if proto == "udp" and not f[2].endswith(":0000"):
                    continue  # a connected UDP socket is no listener
                addr, port = _decode_addr(f[1])
                out.append((proto, addr, port))
    return sorted(set(out))


def _locator(proto: str, addr: str, port: int, configured: tuple[str, ...]) -> str:
    """A bound socket as a Zenoh locator, with the scheme of the configured endpoint on that port (tls/, quic/)."""
    host = f"[{addr}]" if ":" in addr else addr
    stream = ("tcp", "tls", "ws", "unixsock-stream")
    for ep in configured:
        scheme, _, rest = ep.partition("/")
        hostport = rest.split("#")[0].split("?")[0]
        if hostport.rsplit(":", 1)[-1] == str(port) and ((proto == "tcp") == (scheme in stream)):
            return f"{scheme}/{host}:{port}"
    return f"{proto}/{host}:{port}"


def open_session(merged: MergedConfig):
    """zenoh.open(merged.config); returns (session, bound): the listening locators this open created.

    zenoh-python 1.10.2 does not expose a session's listening locators (only its links, via
    `session.info.links()`, and the admin space, which we leave off), so `bound` is what the process listens on
    after the open and did not before (Linux /proc), named with the configured endpoint's scheme. An open that
    cannot bind a listen endpoint fails, so every configured endpoint is among them.
    """
    import zenoh

    before = set(listening_sockets())
    session = zenoh.open(merged.config)
    new = [s for s in listening_sockets() if s not in before]
    return session, tuple(_locator(*s, merged.listen) for s in new)


def session_report(session, merged: MergedConfig, bound: tuple[str, ...]) -> dict[str, object]:
    """What a session is configured with and what it really has: its zid, the merge (file, mode, endpoints,
    defaults), the locators it listens on (`bound`, see open_session) and its open links (local -> remote
    locator, the remote's zid and, on TLS, the authenticated identity Zenoh gives for it)."""
    links = []
    try:
        for link in session.info.links():
            links.append(
                {"src": str(link.src), "dst": str(link.dst), "remote_zid": str(link.zid), "auth": link.auth_identifier}
            )
    except Exception:  # a closed session
        pass
    try:
        zid = str(session.info.zid())
    except Exception:
        zid = None
    return {"zid": zid, **merged.describe(), "listening": list(bound), "links": links}
