"""`umm router` and `umm robots` refusals as users meet them: exit 2 and a message naming the flag and the value,
before any Zenoh session opens (a real subprocess for the brief's `--listen nonsense` and a taken port, the rest
through `umm_cli.main.main` in-process: each `umm` start costs ~2 s here). The running router and `umm robots`
listing robots are in tests/hardware_bridge/test_router.py."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def _umm(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=60)


def test_umm_router_listen_nonsense_exits_2_naming_listen():
    res = _umm("router", "--listen", "nonsense")
    assert res.returncode == 2 and "--listen 'nonsense'" in res.stderr and res.stdout == "", res.stderr


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["router", "--connect", "tcp/127.0.0.1"], "--connect 'tcp/127.0.0.1'"),
        (["router", "--zenoh-config", "/nonexistent/r.json5"], "/nonexistent/r.json5"),
        (["router", "--tls", "/nonexistent/certs"], "--tls /nonexistent/certs"),
        (["router", "--issue-cert"], "--issue-cert needs --tls"),
        (["robots", "--timeout", "0"], "--timeout 0.0"),
        (["robots", "--connect", "tcp/h:99999"], "--connect 'tcp/h:99999'"),
    ],
)
def test_a_bad_option_exits_2_naming_it(args, named, capsys):
    from umm_cli.main import main

    assert main(args) == 2
    out = capsys.readouterr()
    assert named in out.err and out.out == "", out.err


def test_a_taken_port_exits_2_naming_the_endpoint():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        res = _umm("router", "--listen", ep)
    assert res.returncode == 2 and f"--listen {ep}" in res.stderr and "did not open" in res.stderr, res.stderr


def test_help(capsys):
    from umm_cli.main import main

    res = _umm("router", "--help")
    assert res.returncode == 0 and "--listen" in res.stdout and "--tls" in res.stdout, res.stderr
    with pytest.raises(SystemExit) as exc:
        main(["robots", "--help"])
    assert exc.value.code == 0 and "--timeout" in capsys.readouterr().out
