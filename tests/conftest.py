"""Shared fixtures: a real `umm serve` in a subprocess on a free loopback port, with its own data dir and token."""

from __future__ import annotations

from pathlib import Path

import pytest
from procs import LiveServer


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
