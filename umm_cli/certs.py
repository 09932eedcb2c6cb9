"""`umm certs init`: the CA, certificates and Zenoh configs of a secure bridge link (hardware_bridge/certs.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    """Register `umm certs` and its `init` subcommand."""
    ce = sub.add_parser(
        "certs",
        help="make the certificates and Zenoh configs of a secure bridge link",
        description="Mutual TLS and Zenoh access control for one robot: `umm certs init DIR --robot "
        "R` writes a CA, certificates for the bridge, the engine and read-only "
        "watchers, and their Zenoh configs (bridge.json5, engine.json5, watcher.json5) "
        "for `umm bridge --zenoh-config` and `umm serve --zenoh-config`. Security "
        "model, rotation, routers: hardware_bridge/PROTOCOL.md.",
    )
    ce_sub = ce.add_subparsers(dest="certs_command", required=True)
    ini = ce_sub.add_parser(
        "init",
        help="write a CA, certificates and Zenoh configs into DIR",
        description="Write into DIR (created 0700; keys 0600): ca.key, ca.crt; bridge, engine "
        "and watcher .key/.crt (common names umm-R-bridge, umm-R-engine, "
        "umm-R-watcher[-N]); bridge.json5 (listens on --endpoint), engine.json5 "
        "and watcher.json5 (connect there): mutual TLS and access control so "
        "that only the engine may put on umm/R/commands, only the bridge on "
        "umm/R/sensors, status and truth, and watchers only read.",
    )
    ini.add_argument("dir", metavar="DIR", help="output directory (new or empty, unless --force)")
    ini.add_argument("--robot", required=True, help="robot id (letters, digits, - and _), as for umm bridge")
    ini.add_argument(
        "--watchers",
        type=int,
        default=1,
        help="read-only watcher identities (default 1; with more, watcher-1 ... watcher-N)",
    )
    ini.add_argument("--days", type=int, default=365, help="validity of the CA and certificates, days (default 365)")
    ini.add_argument(
        "--endpoint",
        default="tls/127.0.0.1:7447",
        help="where the bridge listens and the others "
        "connect (default tls/127.0.0.1:7447); across machines e.g. tls/rig.local:7447",
    )
    ini.add_argument(
        "--host",
        action="append",
        default=[],
        help="a further name or address the bridge's "
        "certificate is valid for (repeatable; 127.0.0.1, localhost and the endpoint's host always)",
    )
    ini.add_argument("--force", action="store_true", help="overwrite the files of an existing, non-empty DIR")
    ini.set_defaults(func=cmd_certs_init)


def cmd_certs_init(args: argparse.Namespace) -> int:
    """Write the files; print what was written and how to use it."""
    from hardware_bridge.certs import DEFAULT_HOSTS, CertsError, init_certs

    try:
        written = init_certs(
            Path(args.dir),
            args.robot,
            watchers=args.watchers,
            days=args.days,
            force=args.force,
            endpoint=args.endpoint,
            hosts=(*DEFAULT_HOSTS, *args.host),
        )
    except CertsError as exc:
        print(f"umm certs init: error: {exc}", file=sys.stderr)
        return 2
    d = Path(args.dir).resolve()
    for p in written:
        print(f"  {p.name:16s} {oct(p.stat().st_mode & 0o777)}", file=sys.stderr)
    print(
        f"umm certs init: robot {args.robot}, {len(written)} files in {d}. Run:\n"
        f"  umm bridge --robot {args.robot} --zenoh-config {d / 'bridge.json5'}\n"
        f"  umm serve --backend zenoh --robot {args.robot} --zenoh-config {d / 'engine.json5'}\n"
        + (
            f"  umm serve --backend zenoh --robot {args.robot} --read-only --zenoh-config "
            f"{d / ('watcher.json5' if args.watchers == 1 else 'watcher-1.json5')} --port 8001\n"
            if args.watchers
            else ""
        )
        + "Keep ca.key off the rig and the engine host once the certificates are issued.",
        file=sys.stderr,
    )
    return 0
