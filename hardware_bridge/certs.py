"""`umm certs init`: a private CA, one certificate per identity, and the matching Zenoh configs (issue 11).

Identities of robot R (certificate common names, which Zenoh's access control matches):

- `umm-R-bridge`: the bridge; the only one that may put on umm/R/sensors, umm/R/status and umm/R/truth and
  declare the token umm/R/alive/bridge;
- `umm-R-engine`: the engine that drives R; the only one that may put on umm/R/commands;
- `umm-R-watcher` (or `umm-R-watcher-1` ... with several): read-only watchers: subscribe and liveliness only,
  their liveliness tokens restricted to umm/R/alive/engine/<epoch>-ro.

Every link is mutual TLS (`tls/` endpoints, `enable_mtls`): a session without a certificate of this CA cannot
connect at all. Each config carries Zenoh access control (`access_control`, default deny) written from that
process's own point of view: Zenoh checks a message against the identity of the neighbour it comes from or goes
to (ingress / egress), so the bridge accepts commands from the engine's certificate only and forwards them to
engines and watchers, while an engine and a watcher accept sensor frames only from the bridge's certificate.

Keys are EC P-256 in PKCS#8 PEM, written 0600; certificates and configs 0644. Paths in the configs are absolute
(Zenoh reads them relative to the working directory otherwise).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path

from hardware_bridge import protocol as P

#: Where the bridge listens in the generated configs unless told otherwise.
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
LEASE_MS = 1000


class CertsError(ValueError):
    """A refused `umm certs init` (the message says what and how to fix it)."""


@dataclass(frozen=True)
class Identity:
    """One certificate: its file stem (bridge, engine, watcher, watcher-2 ...), role and common name."""

    stem: str
    role: str  #: "bridge", "engine" or "watcher"
    cn: str


def identities(robot: str, watchers: int = 1) -> list[Identity]:
    """The bridge, the engine and `watchers` watchers of `robot` (one watcher: stem "watcher", else numbered)."""
    out = [Identity("bridge", "bridge", f"umm-{robot}-bridge"), Identity("engine", "engine", f"umm-{robot}-engine")]
    for i in range(1, watchers + 1):
        stem = "watcher" if watchers == 1 else f"watcher-{i}"
        out.append(Identity(stem, "watcher", f"umm-{robot}-{stem}"))
    return out


# ------------------------------------------------------------------------------------------------ certificates
def write_private(path: Path, data: bytes, mode: int) -> None:
    """Write with `mode` from the first byte on (a key is never readable by others, not even briefly)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, mode)  # an existing file (--force) keeps its old mode through O_CREAT


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _name(cn: str, robot: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "UMM Operator"),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"robot {robot}"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _sans(hosts: tuple[str, ...]):
    from cryptography import x509

    out = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def make_ca(robot: str, days: int):
    """A self-signed CA (key, certificate) for one robot's identities, path length 0."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key = _key()
    now = dt.datetime.now(dt.UTC)
    name = _name(f"umm-{robot}-ca", robot)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_leaf(ca_key, ca_cert, cn: str, robot: str, hosts: tuple[str, ...], days: int):
    """A certificate for one identity, signed by the CA: usable to listen and to connect (server and client
    authentication), with `hosts` as subject alternative names (what a connecting peer verifies)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn, robot))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=False,
                crl_sign=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(x509.SubjectAlternativeName(_sans(hosts)), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


# ------------------------------------------------------------------------------------------------ access control
def _rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}


READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]


def access_control(role: str, robot: str, ids: list[Identity]) -> dict:
    """Zenoh `access_control` for the process of `role`, judging its neighbours by certificate common name.

    The bridge's neighbours are engines and watchers (and any session of this CA); an engine's and a watcher's
    neighbour is the bridge, which forwards to them what it accepted (so they accept from it what it relays).
    """
    base = f"umm/{robot}"
    sensors, status, truth, commands = (
        P.key_sensors(robot),
        P.key_status(robot),
        P.key_truth(robot),
        P.key_commands(robot),
    )
    alive_bridge, engine_tokens = P.key_alive(robot, "bridge"), P.key_alive(robot, "engine") + "/*"
    watcher_tokens = P.key_alive(robot, "engine") + "/$*-ro"
    cns = {r: [i.cn for i in ids if i.role == r] for r in ("bridge", "engine", "watcher")}
    subjects = [{"id": r, "cert_common_names": c} for r, c in cns.items() if c]
    have = {s["id"] for s in subjects}
    if role == "bridge":
        rules = [
            _rule("read", READ_MESSAGES, ["ingress", "egress"], [f"{base}/**"]),
            _rule("engine-commands-in", ["put"], ["ingress"], [commands]),
            _rule("engine-token-in", ["liveliness_token"], ["ingress"], [engine_tokens]),
            _rule("watcher-token-in", ["liveliness_token"], ["ingress"], [watcher_tokens]),
            _rule("data-out", ["put"], ["egress"], [sensors, status, truth, commands]),
            _rule("tokens-out", ["liveliness_token"], ["egress"], [f"{base}/alive/**"]),
        ]
        policies = [
            {
                "rules": ["read", "engine-commands-in", "engine-token-in", "data-out", "tokens-out"],
                "subjects": ["engine"],
            },
            {"rules": ["read", "watcher-token-in", "data-out", "tokens-out"], "subjects": ["watcher"]},
        ]
    else:
        own_tokens = engine_tokens if role == "engine" else watcher_tokens
        rules = [
            _rule("read", READ_MESSAGES, ["ingress", "egress"], [f"{base}/**"]),
            # what the bridge publishes, and the commands and tokens it relays from the engines it accepted
            _rule("from-bridge", ["put"], ["ingress"], [sensors, status, truth, commands]),
            _rule("tokens-from-bridge", ["liveliness_token"], ["ingress"], [alive_bridge, engine_tokens]),
            _rule("own-token-out", ["liveliness_token"], ["egress"], [own_tokens]),
        ]
        mine = ["read", "from-bridge", "tokens-from-bridge", "own-token-out"]
        if role == "engine":
            rules.append(_rule("commands-out", ["put"], ["egress"], [commands]))
            mine.append("commands-out")
        policies = [{"rules": mine, "subjects": ["bridge"]}]
    policies = [p for p in policies if all(s in have for s in p["subjects"])]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def zenoh_json5(
    role: str, ident: Identity, robot: str, ids: list[Identity], directory: Path, endpoint: str, ca_stem: str = "ca"
) -> str:
    """The Zenoh JSON5 config of one identity: mode, endpoints, mutual TLS with its key, access control."""
    d = directory.resolve()
    doc = {
        "mode": "client" if role == "watcher" else "peer",
        "connect": {"endpoints": [] if role == "bridge" else [endpoint]},
        "listen": {"endpoints": [endpoint] if role == "bridge" else []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tx": {"lease": LEASE_MS},
                "tls": {
                    "root_ca_certificate": str(d / f"{ca_stem}.crt"),
                    "listen_private_key": str(d / f"{ident.stem}.key"),
                    "listen_certificate": str(d / f"{ident.stem}.crt"),
                    "connect_private_key": str(d / f"{ident.stem}.key"),
                    "connect_certificate": str(d / f"{ident.stem}.crt"),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        },
        "access_control": access_control(role, robot, ids),
    }
    head = (
        f"// Zenoh config of {ident.cn} ({role} of robot {robot}), written by `umm certs init`.\n"
        f"// Mutual TLS with the CA {d / (ca_stem + '.crt')}; access control by certificate common name\n"
        "// (hardware_bridge/PROTOCOL.md, security). Zenoh's own format: edit freely; what this file sets\n"
        "// wins over umm's defaults and flags (hardware_bridge/zenoh_config.py).\n"
    )
    return head + json.dumps(doc, indent=2) + "\n"


def init_certs(
    directory: Path,
    robot: str,
    watchers: int = 1,
    days: int = 365,
    force: bool = False,
    endpoint: str = DEFAULT_TLS_ENDPOINT,
    hosts: tuple[str, ...] = DEFAULT_HOSTS,
) -> list[Path]:
    """Write the CA, the certificates and the Zenoh configs of `robot` into `directory`; the files written.

    `hosts` are the names and addresses the bridge's certificate is valid for (a connecting engine verifies the
    endpoint's host against them); the host of `endpoint` is added. Refuses (CertsError) a bad robot id, a
    non-empty directory without `force`, watchers < 0, days < 1, an endpoint that is not tls/HOST:PORT.
    """
    try:
        P.check_robot_id(robot)
    except ValueError as exc:
        raise CertsError(f"--robot: {exc}") from None
    if watchers < 0 or watchers > 100:
        raise CertsError(f"--watchers {watchers}: must be 0..100")
    if days < 1 or days > 36500:
        raise CertsError(f"--days {days}: must be 1..36500")
    scheme, _, hostport = endpoint.partition("/")
    host, _, port = hostport.rpartition(":")
    if scheme != "tls" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise CertsError(f"--endpoint {endpoint!r}: must be tls/HOST:PORT, e.g. {DEFAULT_TLS_ENDPOINT}")
    host = host.strip("[]")
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise CertsError(f"{directory}: exists and is not a directory")
    if directory.is_dir() and any(directory.iterdir()) and not force:
        raise CertsError(
            f"{directory}: exists and is not empty; choose a new directory or pass --force to "
            "overwrite (every certificate, key and config is made anew: restart every process)"
        )
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    if force:  # the files of an earlier run (another CA: useless now), e.g. watchers no longer issued
        for old in directory.iterdir():
            if (
                old.is_file()
                and old.suffix in (".key", ".crt", ".json5")
                and (old.stem in ("ca", "bridge", "engine") or old.stem.startswith("watcher"))
            ):
                old.unlink()
    from cryptography.hazmat.primitives import serialization

    ids = identities(robot, watchers)
    ca_key, ca_cert = make_ca(robot, days)
    written = []

    def put(name: str, data: bytes, mode: int) -> None:
        write_private(directory / name, data, mode)
        written.append(directory / name)

    put("ca.key", _key_pem(ca_key), 0o600)
    put("ca.crt", ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    all_hosts = tuple(dict.fromkeys((*hosts, host)))
    for ident in ids:
        key, cert = make_leaf(ca_key, ca_cert, ident.cn, robot, all_hosts, days)
        put(f"{ident.stem}.key", _key_pem(key), 0o600)
        put(f"{ident.stem}.crt", cert.public_bytes(serialization.Encoding.PEM), 0o644)
        put(f"{ident.stem}.json5", zenoh_json5(ident.role, ident, robot, ids, directory, endpoint).encode(), 0o644)
    return written
