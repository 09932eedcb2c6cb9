"""`umm ledger`: the model ledger's versions, the error on a dataset version by version, and with --robot the drift
of each fitted parameter over that robot's versions (umm_engine.lab.drift; the figure: lab_plots.plot_drift)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from umm_cli.lab_fleet import fail


def cmd_ledger(args: argparse.Namespace) -> int:
    from umm_engine.lab.ledger import LEDGER_FILENAME, Ledger, default_ledger_path
    from umm_engine.lab.ledger_records import LedgerError

    if args.data_dir and not args.ledger:
        args.ledger = str(Path(args.data_dir) / LEDGER_FILENAME)  # the service's lab, shared by its fleet
    if not args.ledger and not args.data:
        return fail("give the data file (the ledger lives beside it), --ledger PATH or --data-dir DIR")
    try:
        ledger = Ledger(Path(args.ledger)) if args.ledger else Ledger(default_ledger_path(Path(args.data)))
        history = ledger.history(Path(args.data)) if args.data else []
        if args.robot is not None:
            return ledger_robot(args, ledger, history)
    except (LedgerError, ValueError) as exc:
        return fail(str(exc))
    if args.plot:
        from umm_cli.lab_plots import plot_ledger

        labels = {  # a discovered effect is shown by its terms, e.g. "p_mz: dp_s"
            e.name: "\n".join(f"{t['row']}: {t['expression']}" for t in e.terms)
            for v in ledger.versions()
            for e in v.effects
            if e.terms
        }
        plot_ledger(
            history,
            args.plot,
            title=f"model ledger {ledger.path.name}" + (f" on {Path(args.data).name}" if args.data else ""),
            effect_labels=labels,
        )
    if args.json:
        print(
            json.dumps(
                {
                    "ledger": str(ledger.path),
                    "versions": [v.as_dict() for v in ledger.versions()],
                    "history": [h.as_dict() for h in history],
                },
                indent=2,
            )
        )
        return 0
    for v in ledger.versions():
        names = [
            e.name + (" [" + "; ".join(f"{t['row']}: {t['expression']}" for t in e.terms) + "]" if e.terms else "")
            for e in v.effects
        ]
        print(f"{v.id:6s} parent {v.parent or '-':6s} {v.created}  {', '.join(names) or '(Table 1)'}")
    for h in history:
        print(f"  {h.as_dict()['version']:6s} NRMSE {h.nrmse:.4f}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def ledger_robot(args: argparse.Namespace, ledger, history: list) -> int:
    """`umm ledger --robot R`: the robot's versions and each fitted parameter's drift (text, --json, --plot)."""
    from umm_cli.lab_fleet import check_robot_arg
    from umm_engine.jsonable import jsonable
    from umm_engine.lab.drift import drift

    robot = check_robot_arg(args.robot)
    versions = ledger.versions(robot=robot)
    series = drift(versions, per=args.per)
    if args.plot:
        from umm_cli.lab_plots import plot_drift

        plot_drift(series, args.plot, title=f"robot {robot}: fitted parameters over its versions ({ledger.path.name})")
    if args.json:
        doc = {
            "ledger": str(ledger.path),
            "robot": robot,
            "versions": [v.as_dict() for v in versions],
            "history": [h.as_dict() for h in history],
            "drift": {"per": args.per, "series": [s.as_dict() for s in series]},
        }
        print(json.dumps(jsonable(doc), indent=2, allow_nan=False))
        return 0
    if not versions:
        known = ", ".join(ledger.robots()) or "none"
        print(f"robot {robot}: no versions in {ledger.path} (robots with versions: {known})")
    for v in versions:
        print(f"{v.id:6s} parent {v.parent or '-':6s} {v.created}  {', '.join(v.effect_names) or '(Table 1)'}")
    for s in series:
        vals = "  ".join(f"{p.version} {p.value:.6g}" + (f"+-{p.sd:.2g}" if p.sd is not None else "") for p in s.points)
        tr = s.trend
        how = "no trend (too few points)"
        if tr is not None:
            flag = ", significant" if tr.significant else ""
            how = f"trend {tr.slope:+.3g} +- {tr.sd:.2g} per {tr.per} ({tr.z:.1f} sd{flag})"
        print(f"  {s.label} [{s.unit}]: {vals}\n    {how}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def add_ledger_parser(sub) -> None:
    p = sub.add_parser(
        "ledger",
        help="the model versions and how the error fell",
        description="List the ledger's versions; with a data file, the error on it per version; with --robot, that "
        "robot's versions and how each fitted parameter drifted over them (+-1 sd, weighted trend).",
    )
    p.add_argument("data", nargs="?", help="measurement CSV whose history to show")
    p.add_argument("--ledger", help="ledger file (default: beside the data)")
    p.add_argument("--data-dir", metavar="DIR", help="a service's data dir: its lab's ledger (DIR/umm-ledger.sqlite)")
    p.add_argument("--robot", help="only this robot's versions, with the drift of each fitted parameter")
    p.add_argument(
        "--per",
        choices=("version", "day"),
        default="version",
        help="--robot: the trend's slope per version (time order, default) or per day",
    )
    p.add_argument("--plot", help="PNG: the error falling version by version; with --robot, the drift")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_ledger)
