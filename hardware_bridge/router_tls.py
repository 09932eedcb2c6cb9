"""A router on mutual TLS with the certificates of `umm certs init` (issue 11's CA): its own certificate, its
access control, and the configs of the bridge, the engine and the watchers when they reach each other through it.

Zenoh judges a message by the neighbour it arrives from or leaves to. Behind a router every process's only
neighbour is the router, so the router's access control judges the original senders by their certificates' common
names (the bridge's rules of `certs.access_control`, at the router), and each process's own access control
accepts from the router what it relays (`via_router_json5`: the router's common name in place of the bridge's, or
of the engine's for the bridge).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hardware_bridge import protocol as P
from hardware_bridge.certs import write_private
from hardware_bridge.discovery import BRIDGES_KEY

ROUTER_STEM = "router"


class RouterError(ValueError):
    """A refused router option (`umm router`): the message names the flag, the value and what is allowed.
    Defined here, the lower of the two router modules; `hardware_bridge.router` exports it."""


#: What `discovery.discover_robots` asks for (a liveliness query): wider than one robot's umm/<robot>/**.
DISCOVERY_KEY = BRIDGES_KEY


def tls_settings(directory: Path) -> dict[str, Any]:
    """Zenoh keys for a router with the certificates of a `umm certs init` directory: mutual TLS with its own
    `router.crt`, and access control judging each neighbour by common name (`router_access_control`)."""
    from cryptography import x509

    d = directory.resolve()
    need = [d / "ca.crt", d / f"{ROUTER_STEM}.crt", d / f"{ROUTER_STEM}.key"]
    missing = [p.name for p in need if not p.is_file()]
    if missing:
        raise RouterError(
            f"--tls {directory}: no {', '.join(missing)} there; a `umm certs init` directory with the router's "
            f"certificate (`umm router --tls {directory} --issue-cert`)"
        )
    try:
        ca = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    except ValueError as exc:
        raise RouterError(f"--tls {directory}: ca.crt is not a PEM certificate ({exc})") from None
    robot = _robot_of(ca, directory)
    tls = {
        "root_ca_certificate": str(d / "ca.crt"),
        "listen_private_key": str(d / f"{ROUTER_STEM}.key"),
        "listen_certificate": str(d / f"{ROUTER_STEM}.crt"),
        "connect_private_key": str(d / f"{ROUTER_STEM}.key"),
        "connect_certificate": str(d / f"{ROUTER_STEM}.crt"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
    out: dict[str, Any] = {f"transport/link/tls/{k}": v for k, v in tls.items()}
    out["access_control"] = router_access_control(robot, _watchers(d))
    return out


def router_json5(directory: Path, endpoint: str) -> str:
    """The whole router config of `umm router --tls DIR --listen ENDPOINT` as one Zenoh file (for `zenohd -c`, or
    `umm router --zenoh-config`): mode router, the endpoint, scouting off, mutual TLS, the access control."""
    from hardware_bridge.zenoh_config import LEASE_MS

    doc: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": LEASE_MS}, "tls": {}}},
    }
    for key, value in tls_settings(directory).items():
        node = doc
        *path, last = key.split("/")
        for part in path:
            node = node.setdefault(part, {})
        node[last] = value
    head = (
        f"// Zenoh config of the router of {directory.resolve()}, written by `umm router --tls DIR --issue-cert`.\n"
        "// The same file works with `zenohd -c FILE` and `umm router --zenoh-config FILE` (PROTOCOL.md, Topologies).\n"
    )
    return head + json.dumps(doc, indent=2) + "\n"


def _robot_of(ca, directory: Path) -> str:
    """The robot of a `umm certs init` CA (its common name is umm-<robot>-ca)."""
    from cryptography.x509.oid import NameOID

    cns = ca.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    cn = str(cns[0].value) if cns else ""
    if not (cn.startswith("umm-") and cn.endswith("-ca")):
        raise RouterError(f"--tls {directory}: ca.crt's common name {cn!r} is not umm-<robot>-ca (umm certs init)")
    return P.check_robot_id(cn[4:-3])


def _watchers(d: Path) -> int:
    return len(list(d.glob("watcher-*.crt"))) or int((d / "watcher.crt").is_file())


def router_cn(robot: str) -> str:
    """The router's certificate common name for robot `robot`'s CA."""
    return f"umm-{robot}-{ROUTER_STEM}"


def router_access_control(robot: str, watchers: int = 1) -> dict:
    """Zenoh access control of the router, judging the neighbour a message comes from or goes to by common name:
    only the bridge puts sensors, status and truth and declares the bridge token; only the engine puts commands
    and declares engine tokens; watchers read and declare `-ro` tokens; everyone reads."""
    from hardware_bridge.certs import READ_MESSAGES, identities

    ids = identities(robot, watchers)
    s, st, tr, c = P.key_sensors(robot), P.key_status(robot), P.key_truth(robot), P.key_commands(robot)
    engine_tokens = P.key_alive(robot, "engine") + "/*"

    def rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict:
        return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}

    rules = [
        rule("read", READ_MESSAGES, ["ingress", "egress"], [f"umm/{robot}/**"]),
        rule("bridge-data-in", ["put"], ["ingress"], [s, st, tr]),
        rule("bridge-token-in", ["liveliness_token"], ["ingress"], [P.key_alive(robot, "bridge")]),
        rule("engine-commands-in", ["put"], ["ingress"], [c]),
        rule("engine-token-in", ["liveliness_token"], ["ingress"], [engine_tokens]),
        rule("watcher-token-in", ["liveliness_token"], ["ingress"], [P.key_alive(robot, "engine") + "/$*-ro"]),
        rule("to-bridge", ["put", "liveliness_token"], ["egress"], [c, engine_tokens]),
        rule("to-readers", ["put", "liveliness_token"], ["egress"], [s, st, tr, c, f"umm/{robot}/alive/**"]),
        # discovery asks for every robot's bridge token at once: a wider key than umm/<robot>/** (its replies
        # are this robot's tokens only: the bridge's, allowed above)
        rule("discover", ["liveliness_query"], ["ingress", "egress"], [DISCOVERY_KEY]),
    ]
    subjects = [{"id": r, "cert_common_names": [i.cn for i in ids if i.role == r]} for r in ("bridge", "engine")]
    policies = [
        {"rules": ["read", "bridge-data-in", "bridge-token-in", "to-bridge"], "subjects": ["bridge"]},
        {"rules": ["read", "discover", "engine-commands-in", "engine-token-in", "to-readers"], "subjects": ["engine"]},
    ]
    if watchers:
        subjects.append({"id": "watcher", "cert_common_names": [i.cn for i in ids if i.role == "watcher"]})
        policies.append({"rules": ["read", "discover", "watcher-token-in", "to-readers"], "subjects": ["watcher"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def issue_router_certificate(directory: Path, endpoint: str, hosts: tuple[str, ...] = ()) -> list[Path]:
    """Sign the router's certificate with the CA in `directory` (its `ca.key`; `umm certs init`) and write
    `router.key` (0600), `router.crt`, `router.json5` (the router's whole config, listening on `endpoint`,
    tls/HOST:PORT; HOST and `hosts` go in the certificate) and, for each identity there,
    `<stem>-via-router.json5`: that process's config to reach the router."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    from hardware_bridge import certs as C

    d = Path(directory).resolve()
    scheme, _, hostport = endpoint.partition("/")
    host, _, port = hostport.rpartition(":")
    if scheme != "tls" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RouterError(f"--listen {endpoint!r}: a TLS router listens on tls/HOST:PORT, e.g. tls/0.0.0.0:7447")
    if not (d / "ca.key").is_file() or not (d / "ca.crt").is_file():
        raise RouterError(f"--tls {directory}: no ca.key and ca.crt there (make them with `umm certs init`)")
    ca_cert = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), password=None)
    robot = _robot_of(ca_cert, directory)
    host = host.strip("[]")
    names = tuple(dict.fromkeys((*C.DEFAULT_HOSTS, *hosts, *(() if host in ("0.0.0.0", "::") else (host,)))))
    days = max(1, (ca_cert.not_valid_after_utc - ca_cert.not_valid_before_utc).days)
    key, cert = C.make_leaf(ca_key, ca_cert, router_cn(robot), robot, names, days)
    written = []
    for name, data, mode in (
        (
            f"{ROUTER_STEM}.key",
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            ),
            0o600,
        ),
        (f"{ROUTER_STEM}.crt", cert.public_bytes(serialization.Encoding.PEM), 0o644),
    ):
        write_private(d / name, data, mode)
        written.append(d / name)
    write_private(d / f"{ROUTER_STEM}.json5", router_json5(d, endpoint).encode(), 0o644)
    written.append(d / f"{ROUTER_STEM}.json5")
    connect_host = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    ids = C.identities(robot, _watchers(d))
    for ident in ids:
        path = d / f"{ident.stem}-via-router.json5"
        text = via_router_json5(ident, robot, ids, d, f"tls/{connect_host}:{port}")
        write_private(path, text.encode(), 0o644)
        written.append(path)
    return written


def via_router_json5(ident, robot: str, ids: list, directory: Path, endpoint: str) -> str:
    """The config of one identity reaching the others through the router at `endpoint`: it only connects (the
    bridge and the watchers are clients, the engine a peer), mutual TLS with its own key, and access control
    that accepts from the router what the router accepted from the original sender."""
    from dataclasses import replace

    from hardware_bridge import certs as C

    d = directory.resolve()
    rcn = router_cn(robot)
    if ident.role == "bridge":  # the router relays the engine's commands and tokens (and the watchers' -ro ones)
        seen = [i for i in ids if i.role == "bridge"] + [replace(i, cn=rcn) for i in ids if i.role == "engine"]
    else:  # the router relays the bridge's frames and tokens
        seen = [replace(i, cn=rcn) if i.role == "bridge" else i for i in ids]
    doc = {
        "mode": "peer" if ident.role == "engine" else "client",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tx": {"lease": C.LEASE_MS},
                "tls": {
                    "root_ca_certificate": str(d / "ca.crt"),
                    "connect_private_key": str(d / f"{ident.stem}.key"),
                    "connect_certificate": str(d / f"{ident.stem}.crt"),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        },
        "access_control": _with_discovery(C.access_control(ident.role, robot, seen), ident.role),
    }
    head = (
        f"// Zenoh config of {ident.cn} ({ident.role} of robot {robot}) through the router {rcn} at {endpoint},\n"
        "// written by `umm router --tls DIR --issue-cert` (hardware_bridge/PROTOCOL.md, Topologies).\n"
    )
    return head + json.dumps(doc, indent=2) + "\n"


def _with_discovery(acl: dict, role: str) -> dict:
    """An engine's or a watcher's access control plus the discovery query (`umm robots`) out to the router."""
    if role == "bridge":
        return acl
    acl["rules"].append(
        {
            "id": "discover",
            "messages": ["liveliness_query"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [DISCOVERY_KEY],
        }
    )
    for policy in acl["policies"]:
        policy["rules"].append("discover")
    return acl
