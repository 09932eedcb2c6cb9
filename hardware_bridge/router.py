"""`umm router`: a Zenoh router in our own process (zenoh-python's router mode), configured like every session of
ours, so bridges, engines and watchers of many robots meet in one place and sites link router to router.

The config is `zenoh_config.merged_config` in mode `router`: the user's JSON5 file wins where it speaks, our
defaults fill in where it is silent: multicast scouting off, `listen/endpoints` the `--listen` endpoints (else
`tcp/127.0.0.1:7447`, loopback), `connect/endpoints` the `--connect` ones (another site's router), link lease
1000 ms; and here, also only where the file is silent, gossip scouting off (only explicit endpoints: a router
that gossiped would hand each peer the others' locators and they would connect around it). `zenohd` takes the
same file (PROTOCOL.md, Topologies).

With `tls_dir` (a `umm certs init` directory holding `router.crt`/`router.key`, see `issue_router_certificate`)
the router speaks mutual TLS and judges every neighbour by its certificate's common name (Zenoh access control:
the bridge's rules, at the router).

Measured with eclipse-zenoh 1.10.2: a router forwards between a client and a peer, a client and a client, and
across linked routers, but never between two peers connected to the same router (they are expected to mesh
directly): behind one router at most one of a bridge and its engine may be a peer. `umm bridge --connect R` (no
listener) is a client, `umm serve --backend zenoh --connect R` a peer, a `--read-only` watcher a client.
"""

from __future__ import annotations

import json
import os
import re
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

from hardware_bridge import protocol as P
from hardware_bridge.router_tls import RouterError, tls_settings
from hardware_bridge.zenoh_config import LEASE_MS, MergedConfig, ZenohConfigError, merged_config

__all__ = ["RouterError", "check_endpoint", "router_config", "router_merged", "run_router"]

#: Where a router listens unless told: loopback (PROTOCOL.md's default endpoint); with TLS the same on tls/.
DEFAULT_LISTEN = P.DEFAULT_ENDPOINT
DEFAULT_TLS_LISTEN = "tls/127.0.0.1:7447"
#: Schemes whose address is HOST:PORT (checked here: Zenoh refuses a missing port only when the session opens).
HOST_PORT_SCHEMES = ("tcp", "udp", "tls", "quic", "ws")
SCHEMES = (*HOST_PORT_SCHEMES, "unixsock-stream", "vsock")


def check_endpoint(flag: str, endpoint: str) -> str:
    """`endpoint` if it is a Zenoh endpoint PROTO/ADDRESS this router can use, else RouterError naming `flag`.

    PROTO is one of SCHEMES; tcp, udp, tls, quic and ws need HOST:PORT with a port 1-65535 (0 only to listen).
    Zenoh's own parser checks the rest (metadata, config suffixes).
    """
    import zenoh

    scheme, sep, rest = str(endpoint).partition("/")
    allowed = f"PROTO/ADDRESS with PROTO one of {', '.join(SCHEMES)}, e.g. tcp/127.0.0.1:7447"
    if not sep or scheme not in SCHEMES or not rest:
        raise RouterError(f"{flag} {endpoint!r}: not an endpoint; allowed {allowed}")
    if scheme in HOST_PORT_SCHEMES:
        addr = rest.split("#")[0].split("?")[0]
        m = re.fullmatch(r"(\[[0-9A-Fa-f:.]+\]|[^:\[\]]+):(\d{1,5})", addr)
        lowest = 0 if flag == "--listen" else 1
        if m is None or not lowest <= int(m.group(2)) <= 65535:
            raise RouterError(f"{flag} {endpoint!r}: {scheme}/ needs HOST:PORT with a port {lowest}-65535")
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
    except Exception as exc:  # zenoh.ZError: Zenoh's endpoint grammar
        raise RouterError(f"{flag} {endpoint!r}: refused by Zenoh ({str(exc).split(' at /')[0]})") from None
    return endpoint


def _file_keys(path: Path | None) -> dict:
    """The user's file as parsed JSON5 (to know which keys it sets); {} without a file."""
    if path is None:
        return {}
    import json5

    try:
        doc = json5.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}  # merged_config has already refused an unreadable or invalid file
    return doc if isinstance(doc, dict) else {}


def _sets(doc: dict, key: str) -> bool:
    node: Any = doc
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def router_merged(
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    zenoh_config: str | os.PathLike | None = None,
    source: str | None = None,
    tls_dir: str | os.PathLike | None = None,
    lease_ms: int = LEASE_MS,
) -> MergedConfig:
    """The router's merged config and how it came about (module docstring: the defaults).

    Raises RouterError for a bad endpoint or TLS directory, ZenohConfigError for a bad file.
    """
    listen = tuple(check_endpoint("--listen", e) for e in listen)
    connect = tuple(check_endpoint("--connect", e) for e in connect)
    if not 100 <= lease_ms <= 60_000:
        raise RouterError(f"lease_ms = {lease_ms}: allowed 100..60000 ms")
    extra: dict[str, Any] = {"scouting/gossip/enabled": False}
    default = DEFAULT_LISTEN
    if tls_dir is not None:
        extra.update(tls_settings(Path(tls_dir)))
        default = DEFAULT_TLS_LISTEN
    m = merged_config(
        connect, listen, lease_ms, zenoh_config, source, mode="router", default_endpoint=default, default_role="listen"
    )
    if m.mode != "router":
        raise ZenohConfigError(f"Zenoh config {m.file}: mode {m.mode!r}; `umm router` runs mode 'router' only")
    doc = _file_keys(m.file)
    inserted, kept = dict(m.defaults), list(m.from_file)
    for key, value in extra.items():
        if _sets(doc, key):
            kept.append(key)
            continue
        m.config.insert_json5(key, json.dumps(value))
        inserted[key] = value
    return replace(m, defaults=inserted, from_file=tuple(kept))


def router_config(
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    zenoh_config: str | os.PathLike | None = None,
    source: str | None = None,
    tls_dir: str | os.PathLike | None = None,
    lease_ms: int = LEASE_MS,
):
    """The router's zenoh.Config (mode router, multicast and gossip scouting off, our defaults only where the
    user's file is silent); `router_merged` says how it came about."""
    return router_merged(listen, connect, zenoh_config, source, tls_dir, lease_ms).config


# ------------------------------------------------------------------------------------------------ serving
def run_router(merged: MergedConfig, stop: threading.Event, on_open=None) -> dict[str, object]:
    """Open the router session, call `on_open(report)` once it listens, serve until `stop` is set, close.

    Returns the session report at open (zid, mode, endpoints, listening locators). A session that cannot open
    (an endpoint taken, a TLS file missing) raises Zenoh's error before anything is served.
    """
    from hardware_bridge.bridge import REALTIME_PRIORITY, realtime_threads
    from hardware_bridge.zenoh_config import open_session, session_report

    # Zenoh's runtime threads inherit SCHED_FIFO (as in the bridge and the engine): at normal priority, on a
    # loaded 2-core machine, the bridge's round trip through the relay had a p99 of 9 ms (2.4 ms at SCHED_FIFO),
    # the engine lost 17 frames in 5 s and a job tripped the guard (measured)
    with realtime_threads() as rt:
        session, bound = open_session(merged)
    try:
        report = session_report(session, merged, bound)
        report["scheduling"] = f"SCHED_FIFO priority {REALTIME_PRIORITY}" if rt else "normal (SCHED_FIFO not permitted)"
        if on_open is not None:
            on_open(report)
        stop.wait()
        return report
    finally:
        session.close()
