"""`umm serve`: the live operator service (FastAPI + the real-time engine loop) on the simulator or a Zenoh rig."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    sv = sub.add_parser(
        "serve",
        help="run the live service: engine loop, REST API, telemetry",
        description="Run the engine loop in real time (Ts = 0.01 s) on the embedded simulator "
        "(or a rig over Zenoh: --backend zenoh --robot ID, see `umm bridge`; "
        "--read-only to watch one another engine drives) and "
        "serve pick-and-place jobs, tuning, runs and the model lab under /api/v1 "
        "(OpenAPI at /docs). State changes need the token: UMM_TOKEN, else the file "
        "DATA_DIR/token (generated and printed on first start).",
    )
    sv.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: loopback only)")
    sv.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    sv.add_argument("--backend", default="sim", choices=("sim", "zenoh"), help="rig: sim (default) or zenoh")
    sv.add_argument("--robot", help="zenoh: the robot id the bridge serves (umm bridge --robot ID)")
    sv.add_argument(
        "--connect",
        action="append",
        default=[],
        help="zenoh: endpoint to connect to (repeatable; "
        "with neither --connect nor --listen: tcp/127.0.0.1:7447, where `umm bridge` listens by default)",
    )
    sv.add_argument("--listen", action="append", default=[], help="zenoh: endpoint to listen on (repeatable)")
    sv.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="zenoh: Zenoh config file (Zenoh's JSON5 format: TLS, "
        "access control, endpoints; e.g. from `umm certs init`); default: $ZENOH_CONFIG if set. What "
        "the file sets wins over --connect/--listen and our defaults (hardware_bridge/zenoh_config.py)",
    )
    sv.add_argument(
        "--read-only",
        action="store_true",
        help="zenoh: only watch the robot another engine drives (estimate, record, show; jobs and commands refused)",
    )
    sv.add_argument("--data-dir", default="umm-data", help="runs, datasets, ledger, token (default ./umm-data)")
    sv.add_argument("--controller", default="mpc-pi", help="controller at start (default mpc-pi)")
    sv.add_argument("--preset", default="ours", help="preset at start (default ours)")
    sv.add_argument("--noise", type=float, default=1.0, help="simulator sensor-noise scale (0 = off, default 1)")
    sv.add_argument("--guard-reads", action="store_true", help="reads need the token too")
    sv.add_argument("--cors-origin", action="append", default=[], help="allow this browser origin (repeatable)")
    sv.add_argument(
        "--console-port",
        type=int,
        default=8080,
        help="port of the browser console (3D view, plots, operating, lab; default 8080, 0 = none)",
    )
    sv.add_argument("--log-level", default="warning", help="uvicorn log level (default warning)")
    sv.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app
    from server.realtime import service_priority
    from server.service import ServiceConfig, ServiceError

    # The loop thread needs the GIL within ~1 ms of waking, whatever the HTTP threads do (default: 5 ms).
    sys.setswitchinterval(0.001)
    if args.backend == "zenoh" and not args.robot:
        print("umm serve: error: --backend zenoh needs --robot ID", file=sys.stderr)
        return 2
    if args.read_only and args.backend != "zenoh":
        print("umm serve: error: --read-only watches a robot over Zenoh: needs --backend zenoh", file=sys.stderr)
        return 2
    if not 0 < args.port < 65536:
        print(f"umm serve: error: --port {args.port}: must be in 1..65535", file=sys.stderr)
        return 2
    if not 0 <= args.console_port < 65536 or args.console_port == args.port:
        print(
            f"umm serve: error: --console-port {args.console_port}: must be in 1..65535 (0 = no console) and "
            "differ from --port",
            file=sys.stderr,
        )
        return 2
    if args.noise < 0:
        print(f"umm serve: error: --noise {args.noise}: must be >= 0", file=sys.stderr)
        return 2
    sched = service_priority()  # before any thread starts: they all inherit it (server/realtime.py says why)
    from hardware_bridge.protocol import DEFAULT_ENDPOINT
    from hardware_bridge.zenoh_config import resolve_config_file

    zfile, zsource = resolve_config_file(args.zenoh_config) if args.backend == "zenoh" else (None, None)
    if args.zenoh_config and args.backend != "zenoh":
        print("umm serve: error: --zenoh-config configures the Zenoh link: needs --backend zenoh", file=sys.stderr)
        return 2
    config = ServiceConfig(
        data_dir=Path(args.data_dir),
        host=args.host,
        port=args.port,
        backend=args.backend,
        controller=args.controller,
        preset=args.preset,
        noise_scale=args.noise,
        guard_reads=args.guard_reads,
        cors_origins=tuple(args.cors_origin),
        robot=args.robot,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        read_only=args.read_only,
        zenoh_config=str(zfile) if zfile else None,
        zenoh_config_source=zsource,
        zenoh_default_endpoint=DEFAULT_ENDPOINT if args.backend == "zenoh" else None,
    )
    try:
        app = create_app(config, console_port=args.console_port)
    except ServiceError as exc:
        print(f"umm serve: error: {exc.message}", file=sys.stderr)
        return 2
    print(
        f"umm serve: http://{args.host}:{args.port}/  (API /api/v1, docs /docs, data {config.data_dir}; "
        f"threads {sched})",
        file=sys.stderr,
        flush=True,
    )
    if args.console_port:
        print(
            f"umm serve: console http://{args.host}:{args.console_port}/  (3D view, live plots, operate, lab)",
            file=sys.stderr,
            flush=True,
        )
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, ws="websockets-sansio")
    return 0
