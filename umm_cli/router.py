"""`umm router`: a Zenoh router for bridges, engines and watchers (and other sites' routers); `umm robots`: the
robots whose bridges are alive on the network, with what each bridge's status says."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def add_parser(sub) -> None:
    rt = sub.add_parser(
        "router",
        help="run a Zenoh router: bridges, engines and watchers connect to it, routers to each other",
        description="A Zenoh session in router mode (zenoh-python; `zenohd` takes the same --zenoh-config file). "
        "Multicast and gossip scouting off: only explicit endpoints. Serves until SIGTERM or SIGINT, then exits 0. "
        "Topologies and configs: hardware_bridge/PROTOCOL.md.",
    )
    rt.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447, with --tls tls/127.0.0.1:7447: "
        "loopback unless told, e.g. tcp/0.0.0.0:7447)",
    )
    rt.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="another router to connect to, e.g. site A's tcp/ROUTER_A:7447 (repeatable; retried until it answers)",
    )
    rt.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh config file (JSON5); default $ZENOH_CONFIG if set. What it sets wins over these flags and our "
        "defaults (hardware_bridge/zenoh_config.py)",
    )
    rt.add_argument(
        "--tls",
        metavar="DIR",
        help="mutual TLS with the certificates of `umm certs init DIR` and the router's own (router.crt, "
        "router.key: --issue-cert); access control at the router by certificate common name",
    )
    rt.add_argument(
        "--issue-cert",
        action="store_true",
        help="with --tls DIR: sign the router's certificate with DIR/ca.key, write it and each process's "
        "<name>-via-router.json5 (connecting to the first --listen endpoint), then exit",
    )
    rt.add_argument(
        "--host",
        action="append",
        default=[],
        help="with --issue-cert: a further name or address the router's certificate is valid for (repeatable)",
    )
    rt.add_argument("--json", action="store_true", help="print the one start-up line as JSON")
    rt.set_defaults(func=cmd_router)

    rb = sub.add_parser(
        "robots",
        help="list the robots whose bridges are alive (liveliness umm/*/alive/bridge) and their bridge status",
        description="Connect (a Zenoh client, no listener), ask for the bridges' liveliness tokens and read each "
        "bridge's status (umm/ROBOT/status, 2 Hz).",
    )
    rb.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="router or bridge endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    rb.add_argument("--zenoh-config", metavar="FILE", help="Zenoh config file (JSON5); default $ZENOH_CONFIG if set")
    rb.add_argument(
        "--timeout", type=float, default=1.0, metavar="S", help="how long to wait for the replies, s (default 1)"
    )
    rb.add_argument("--json", action="store_true", help="print [{robot, status}] as JSON")
    rb.set_defaults(func=cmd_robots)


def _err(verb: str, message: str) -> int:
    print(f"umm {verb}: error: {message}", file=sys.stderr)
    return 2


def cmd_router(args: argparse.Namespace) -> int:
    from hardware_bridge.router import RouterError, router_merged, run_router
    from hardware_bridge.zenoh_config import ZenohConfigError, resolve_config_file

    if args.issue_cert:
        return _issue(args)
    if args.host:
        return _err("router", "--host is an option of --issue-cert")
    zfile, zsource = resolve_config_file(args.zenoh_config)
    try:
        merged = router_merged(tuple(args.listen), tuple(args.connect), zfile, zsource, args.tls)
    except (RouterError, ZenohConfigError) as exc:
        return _err("router", str(exc))
    except Exception as exc:  # zenoh.ZError from the merge: a value the file's neighbours make invalid
        return _err("router", f"the Zenoh config was refused: {exc}")
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def on_open(report: dict) -> None:
        for note in report["ignored_flags"]:
            print(f"umm router: warning: ignored {note}", file=sys.stderr, flush=True)
        if args.json:
            line = json.dumps(
                {k: report[k] for k in ("zid", "mode", "listening", "listen", "connect", "config_file", "scheduling")}
            )
        else:
            src = f" ({report['config_source']})" if report["config_source"] else ""
            line = (
                f"umm router: Zenoh router {report['zid']}, listening on {report['listening']}, connecting to "
                f"{report['connect']}, config {report['config_file'] or 'built in'}{src}"
                f"{', mutual TLS ' + str(args.tls) if args.tls else ''}, Zenoh threads {report['scheduling']}"
            )
        print(line, flush=True)

    try:
        run_router(merged, stop, on_open)
    except Exception as exc:  # zenoh.ZError: an endpoint taken or unknown host, a TLS file unreadable
        where = " ".join(f"--listen {e}" for e in merged.listen)
        return _err("router", f"the Zenoh session did not open ({where}): {str(exc).split(' at /')[0]}")
    print("umm router: stopped", file=sys.stderr, flush=True)
    return 0


def _issue(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hardware_bridge.router import DEFAULT_TLS_LISTEN, RouterError
    from hardware_bridge.router_tls import issue_router_certificate

    if not args.tls:
        return _err("router", "--issue-cert needs --tls DIR (a `umm certs init` directory)")
    endpoint = args.listen[0] if args.listen else DEFAULT_TLS_LISTEN
    try:
        written = issue_router_certificate(Path(args.tls), endpoint, tuple(args.host))
    except (RouterError, ValueError) as exc:
        return _err("router", str(exc))
    for p in written:
        print(f"  {p.name}", file=sys.stderr)
    print(f"umm router: the router's certificate and the configs through it are in {Path(args.tls).resolve()}")
    return 0


def cmd_robots(args: argparse.Namespace) -> int:
    from hardware_bridge.discovery import MAX_TIMEOUT_S, robot_reports
    from hardware_bridge.protocol import DEFAULT_ENDPOINT
    from hardware_bridge.router import RouterError, check_endpoint
    from hardware_bridge.zenoh_config import ZenohConfigError, merged_config, open_session, resolve_config_file

    if not 0.0 < args.timeout <= MAX_TIMEOUT_S:
        return _err("robots", f"--timeout {args.timeout}: allowed (0, {MAX_TIMEOUT_S:g}] s")
    try:
        connect = tuple(check_endpoint("--connect", e) for e in args.connect)
    except RouterError as exc:
        return _err("robots", str(exc))
    zfile, zsource = resolve_config_file(args.zenoh_config)
    try:
        merged = merged_config(connect, (), config_file=zfile, source=zsource, default_endpoint=DEFAULT_ENDPOINT)
    except ZenohConfigError as exc:
        return _err("robots", str(exc))
    try:
        session, _ = open_session(merged)
    except Exception as exc:  # zenoh.ZError: nothing answers at the endpoint (a client gives up), a TLS file
        return _err("robots", f"could not connect to {list(merged.connect)}: {str(exc).split(' at /')[0]}")
    try:
        reports = robot_reports(session, args.timeout)
    finally:
        session.close()
    if args.json:
        print(json.dumps(reports))
        return 0
    if not reports:
        print(f"no robot: no bridge token under umm/*/alive/bridge via {list(merged.connect)}")
    for r in reports:
        s = r["status"]
        if s is None:
            print(f"{r['robot']}: alive, no status yet")
            continue
        state = f"safe ({s['safe_reason']})" if s["safe_state"] else "driven"
        print(
            f"{r['robot']}: {s['backend']}, epoch {s['epoch']}, {state}, commander {s['commander'] or 'none'}, "
            f"guard {s['guard_tripped'] or 'ok'}, up {s['uptime_s'] or 0:.0f} s"
        )
    return 0
