"""The lab across a fleet and over time on the command line: `--run ID --data-dir DIR [--robot R]` (diagnose or
fit a run a service recorded, straight from its data dir) and the robot a fitted version records (`umm ledger
--robot`, the drift over a robot's versions: lab_ledger.py).
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
import tempfile
from pathlib import Path


def fail(message: str) -> int:
    """Print a clear input error (no traceback) and give the exit code of one, 2."""
    print(f"umm: error: {message}", file=sys.stderr)
    return 2


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """--run / --data-dir / --robot of a lab command that may read a recorded run instead of a data file."""
    p.add_argument("--run", metavar="ID", help="a run a service recorded (e.g. run-00003), read from --data-dir")
    p.add_argument("--data-dir", metavar="DIR", help="the service's data dir (`umm serve --data-dir`)")
    p.add_argument(
        "--robot",
        help="the robot: with --run, its store DIR/robots/ROBOT of a fleet (without: DIR, a one-robot service); "
        "recorded with the fitted version (default: the robot the dataset came from, if it says)",
    )


def check_robot_arg(robot: str | None) -> str | None:
    """--robot as a robot id (the fleet's rule, hardware_bridge.protocol.check_robot_id); ValueError naming it."""
    if robot is None:
        return None
    from hardware_bridge.protocol import check_robot_id

    try:
        return check_robot_id(robot)
    except ValueError as exc:
        raise ValueError(f"--robot: {exc}") from None


def resolve_run(args: argparse.Namespace) -> None:
    """With --run: point args.data at the run's CSV in the robot's store (server.store.robot_data_dir) and the
    default ledger at the service's lab (DIR/umm-ledger.sqlite); ValueError for an unknown or recording run."""
    if args.data and getattr(args, "run", None):
        raise ValueError(f"give a data file or --run, not both (got {args.data!r} and --run {args.run})")
    if not getattr(args, "run", None):
        if not args.data:
            raise ValueError("give the measurement CSV, or --run ID --data-dir DIR for a recorded run")
        return
    if not args.data_dir:
        raise ValueError(f"--run {args.run}: give --data-dir DIR, the data dir of the service that recorded it")
    from server.store import robot_data_dir
    from umm_engine.lab.ledger import LEDGER_FILENAME

    robot = check_robot_arg(args.robot)
    data_dir = Path(args.data_dir)
    store = robot_data_dir(data_dir, robot)
    status = _run_status(store, args.run)
    if status == "recording":
        raise ValueError(f"--run {args.run}: still recording in {store}; diagnose it once it has ended")
    path = store / "runs" / f"{args.run}.csv"
    body = path.read_bytes()
    if not body.endswith(b"\n"):  # interrupted by a kill mid-line: every complete sample, in a private copy
        from server.lab_tasks import complete_lines

        args.tmp_dir = tempfile.TemporaryDirectory(prefix="umm-run-")
        path = Path(args.tmp_dir.name) / path.name
        path.write_bytes(complete_lines(body))
    args.data = str(path)
    args.ledger = args.ledger or str(data_dir / LEDGER_FILENAME)


def _run_status(store: Path, run_id: str) -> str:
    """The run's status in the store's SQLite file, opened read-only (the service may be running)."""
    db = store / "umm.sqlite"
    if not db.is_file():
        raise ValueError(f"--data-dir: no service store in {store} (no umm.sqlite); give the dir of `umm serve`")
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
        try:
            row = con.execute("SELECT status FROM runs WHERE id = ?", (run_id,)).fetchone()
            known = [r[0] for r in con.execute("SELECT id FROM runs ORDER BY seq DESC LIMIT 5")] if row is None else []
        finally:
            con.close()
    except sqlite3.Error as exc:
        raise ValueError(f"--data-dir: {db} is not a readable service store ({exc})") from None
    if row is None:
        raise ValueError(f"--run {run_id}: no such run in {store}; the latest are {', '.join(known) or 'none'}")
    return str(row[0])


def load_input(args: argparse.Namespace):
    """The measurement: a recorded run read as the service's lab reads one (server.lab_tasks.load_run: slider
    mode from its columns), or the data file."""
    from umm_engine.lab.measurement import load_measurement

    if getattr(args, "run", None):
        from server.lab_tasks import load_run

        return load_run(args.data)
    return load_measurement(args.data)


def fit_robot(args: argparse.Namespace, meas) -> str | None:
    """The robot a fitted version records: --robot, else the one the dataset's sidecar names (a dataset made from
    a run); ValueError if they differ."""
    robot = check_robot_arg(getattr(args, "robot", None))
    said = meas.meta.get("robot")
    if robot is not None and said is not None and said != robot:
        raise ValueError(f"--robot {robot}: the dataset came from robot {said!r} (its sidecar); give that or none")
    if robot is None and said is not None:
        from umm_engine.lab.ledger_records import check_robot

        robot = check_robot(said, f"{meas.name}'s sidecar: robot")  # a LedgerError is a ValueError
    return robot
