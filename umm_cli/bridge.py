"""`umm bridge`: the rig (emulator or TwinCAT) on Zenoh for an engine (`umm serve --backend zenoh`)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def add_parser(sub) -> None:
    br = sub.add_parser(
        "bridge",
        help="run the hardware bridge: the rig (emulator or TwinCAT) on Zenoh",
        description="Publish the rig's sensors on umm/ROBOT/sensors every 10 ms and apply the "
        "commands from umm/ROBOT/commands; safe state (torques 0, stepper velocity 0) "
        "after 50 ms without a valid command. Wire format: hardware_bridge/PROTOCOL.md.",
    )
    br.add_argument("--robot", required=True, help="robot id (letters, digits, - and _)")
    br.add_argument(
        "--backend",
        default="emulator",
        choices=("emulator", "twincat"),
        help="emulator (the model in real time, default) or twincat (ADS via pyads)",
    )
    br.add_argument(
        "--connect",
        action="append",
        default=[],
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    br.add_argument(
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on (repeatable; with neither --listen nor --connect: tcp/127.0.0.1:7447)",
    )
    br.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh config file (Zenoh's JSON5 format: TLS, "
        "access control, endpoints; e.g. from `umm certs init`); default: $ZENOH_CONFIG if set. What "
        "the file sets wins over these flags and our defaults (hardware_bridge/zenoh_config.py)",
    )
    br.add_argument(
        "--effect",
        action="append",
        default=[],
        help="emulator: a hidden catalog effect NAME[:param=value,...] (repeatable; see `umm diagnose`)",
    )
    br.add_argument("--no-noise", action="store_true", help="emulator: sensor noise off (bias, quantisation stay)")
    br.add_argument("--seed", type=int, default=0, help="emulator noise seed")
    br.add_argument("--drop-rate", type=float, default=0.0, help="fault injection: drop this share of sensor frames")
    br.add_argument("--truth", action="store_true", help="emulator: publish the true state on umm/ROBOT/truth")
    br.add_argument(
        "--theta-envelope",
        type=float,
        default=2.5,
        metavar="RAD",
        help="guard: a pendulum angle beyond +-RAD puts the rig in its safe state (default 2.5)",
    )
    br.add_argument(
        "--travel-margin",
        type=float,
        default=0.005,
        metavar="M",
        help="guard: the slider is stopped at least M short of the rail's travel +-0.295 m (default 0.005)",
    )
    br.add_argument(
        "--symbols",
        help="twincat: TOML symbol map: PLC symbol, scale, offset per signal (default: "
        "hardware_bridge/twincat_symbols.toml; format: hardware_bridge/PROTOCOL.md)",
    )
    br.add_argument("--ams-net-id", help="twincat: AMS net id of the CX2040, e.g. 5.12.34.56.1.1")
    br.add_argument("--ams-port", type=int, default=851, help="twincat: ADS port of the PLC runtime (default 851)")
    br.add_argument(
        "--ip", help="twincat: IP address (or IP:PORT) of the CX2040 (default: the first four bytes of the AMS net id)"
    )
    br.set_defaults(func=cmd_bridge)


def cmd_bridge(args: argparse.Namespace) -> int:
    from hardware_bridge.bridge import Bridge, BridgeConfig, make_backend
    from hardware_bridge.protocol import check_robot_id

    try:
        check_robot_id(args.robot)
    except ValueError as exc:
        print(f"umm bridge: error: --robot: {exc}", file=sys.stderr)
        return 2
    if not 0.0 <= args.drop_rate < 1.0:
        print(f"umm bridge: error: --drop-rate {args.drop_rate}: must be in [0, 1)", file=sys.stderr)
        return 2
    if args.backend == "twincat" and not args.ams_net_id:
        print("umm bridge: error: --backend twincat needs --ams-net-id", file=sys.stderr)
        return 2
    if args.backend == "twincat" and (args.truth or args.effect):
        print("umm bridge: error: --truth and --effect are emulator options (--backend emulator)", file=sys.stderr)
        return 2
    if not 0.0 < args.theta_envelope <= 6.0:
        print(f"umm bridge: error: --theta-envelope {args.theta_envelope}: must be in (0, 6] rad", file=sys.stderr)
        return 2
    if not 0.0 <= args.travel_margin < 0.2:
        print(f"umm bridge: error: --travel-margin {args.travel_margin}: must be in [0, 0.2) m", file=sys.stderr)
        return 2
    from hardware_bridge.protocol import DEFAULT_ENDPOINT
    from hardware_bridge.zenoh_config import ZenohConfigError, resolve_config_file

    zfile, zsource = resolve_config_file(args.zenoh_config)
    cfg = BridgeConfig(
        robot=args.robot,
        backend=args.backend,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        zenoh_config=str(zfile) if zfile else None,
        zenoh_config_source=zsource,
        default_endpoint=DEFAULT_ENDPOINT,
        drop_rate=args.drop_rate,
        truth=args.truth,
        effects=tuple(args.effect),
        noise=not args.no_noise,
        seed=args.seed,
        theta_envelope=args.theta_envelope,
        travel_margin=args.travel_margin,
        extra={"symbols": args.symbols, "ams_net_id": args.ams_net_id, "ams_port": args.ams_port, "ip": args.ip},
    )
    try:
        backend = make_backend(cfg)
    except (ValueError, OSError, ImportError) as exc:
        print(f"umm bridge: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum, frame) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    from hardware_bridge.bridge import set_realtime

    sys.setswitchinterval(0.001)  # the Zenoh callback threads get the GIL within ~1 ms
    try:
        bridge = Bridge(cfg, backend)
    except ZenohConfigError as exc:
        backend.close()
        print(f"umm bridge: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError: e.g. the listen endpoint is taken, a TLS file is missing
        backend.close()
        print(f"umm bridge: error: the Zenoh session did not open: {exc}", file=sys.stderr)
        return 2
    sched = set_realtime()
    z = bridge.zenoh_status()
    for note in z["ignored_flags"]:
        print(f"umm bridge: warning: ignored {note}", file=sys.stderr, flush=True)
    print(
        f"umm bridge: robot {cfg.robot}, backend {backend.name}, epoch {bridge.epoch:08x}, Zenoh {z['mode']} "
        f"{z['zid']}, config {z['config_file'] or 'built in'}"
        f"{' (' + z['config_source'] + ')' if z['config_source'] else ''}, listening on {z['listening']}, "
        f"connecting to {z['connect']}, {sched}",
        file=sys.stderr,
        flush=True,
    )
    try:
        bridge.run(stop)
    except OSError as exc:  # the rig's link failed (TwinCAT: ADSLinkError): nothing stale is published
        print(f"umm bridge: error: {exc}; the rig was told its safe state", file=sys.stderr, flush=True)
        return 1
    finally:
        bridge.close()
    print("umm bridge: stopped (rig in its safe state)", file=sys.stderr, flush=True)
    return 0
