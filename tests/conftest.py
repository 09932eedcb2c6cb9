"""Shared fixtures: a real `umm serve` in a subprocess on a free loopback port, with its own data dir and token."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import LiveServer

HERE = Path(__file__).resolve().parent


def pytest_configure(config: pytest.Config) -> None:
    """With `-n N` (pytest-xdist), fill numba's cache once before the workers start (tests/warm_numba.py)."""
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    t0 = time.monotonic()
    parts = [
        subprocess.Popen(
            [sys.executable, str(HERE / "warm_numba.py"), part],
            cwd=HERE.parent,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for part in ("sim", "lab")
    ]
    for part in parts:
        out, _ = part.communicate(timeout=900)
        if part.returncode != 0:  # not fatal: the tests compile what they use, and say what is broken
            print(f"warm_numba {part.args[-1]} failed ({part.returncode}):\n{out.decode()[-2000:]}", file=sys.stderr)
    print(f"numba cache warmed in {time.monotonic() - t0:.1f} s", file=sys.stderr)


@pytest.fixture
def live_server(tmp_path: Path):
    srv = LiveServer(tmp_path / "data")
    srv.start()
    try:
        yield srv
    finally:
        if srv.proc is not None and srv.proc.poll() is None:
            srv.terminate()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory: pytest.TempPathFactory):
    """One server for a module's read-mostly tests (starting one costs a few seconds)."""
    srv = LiveServer(tmp_path_factory.mktemp("shared") / "data")
    srv.start()
    try:
        yield srv
    finally:
        if srv.proc.poll() is None:
            srv.terminate()
