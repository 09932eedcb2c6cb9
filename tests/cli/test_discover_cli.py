"""`umm discover` as a user runs it: synth a record with a term outside the catalog -> discover finds it (JSON,
text, plot); a record with an external disturbance -> a refusal naming channel and frequency, exit 0."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

EFFECTS = """
import numpy as np
from umm_engine.lab.catalog import ParamSpec, custom_effect
from umm_engine.lab.terms import Term, terms_effect

carrier_drag = terms_effect([Term("p_mz", "dp_s", -4.0)], "carrier_drag")


@custom_effect(params=[ParamSpec("a", "N", 0.0, 100.0, off=0.0, typical=5.0)])
def shaker(t, x, u, p):
    F = np.zeros(6)
    F[0] = -p["a"] * np.sin(2 * np.pi * 3.7 * t)
    return F
"""


def _umm(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=600, cwd=cwd)


@pytest.fixture(scope="module")
def effects(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("effects") / "effects.py"
    path.write_text(EFFECTS)
    return path


def _synth(tmp: Path, effects: Path, effect: str, seed: int) -> Path:
    data = tmp / "rig.csv"
    res = _umm("synth", "--effects-module", str(effects), "--effect", effect, "--seed", str(seed), "--duration", "12",
               "--out", str(data))  # fmt: skip
    assert res.returncode == 0, res.stderr
    return data


def test_discover_help() -> None:
    res = _umm("discover", "--help")
    assert res.returncode == 0 and "usage: umm discover" in res.stdout and "--plot" in res.stdout, res.stderr


def test_discover_finds_the_drag_term(tmp_path: Path, effects: Path) -> None:
    data = _synth(tmp_path, effects, "carrier_drag:c0=-4.0", 21)
    assert "dp_s" not in data.read_text()  # nothing in the file names the term
    plot = tmp_path / "disc.png"
    res = _umm("discover", str(data), "--json", "--plot", str(plot))
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    (term,) = doc["terms"]
    assert term["row"] == "p_mz" and term["variables"] == ["dp_s"] and term["units"] == "N s/m"
    assert term["coefficient"] == pytest.approx(-4.0, rel=0.25)
    assert doc["explained"] is True and doc["nrmse_after"] < 0.5 * doc["nrmse_before"]
    assert doc["data"] == str(data) and doc["model"] == "base"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    res = _umm("discover", str(data))
    assert res.returncode == 0, res.stderr
    assert "term  p_mz:" in res.stdout and "* dp_s" in res.stdout and "verdict: discovered" in res.stdout
    assert "residual generalised force" in res.stderr  # progress goes to stderr


def test_discover_refuses_an_external_disturbance(tmp_path: Path, effects: Path) -> None:
    data = _synth(tmp_path, effects, "shaker:a=5.0", 22)
    res = _umm("discover", str(data), "--json")
    assert res.returncode == 0, res.stderr  # a refusal is an answer, not an error
    doc = json.loads(res.stdout)
    assert doc["terms"] == [] and doc["explained"] is False
    assert doc["unexplained"]["channel"] == "p_mz"
    assert doc["unexplained"]["frequency_hz"] == pytest.approx(3.7, abs=0.3)
    assert "no term proposed" in doc["message"]


def test_discover_bad_input_names_it(tmp_path: Path) -> None:
    res = _umm("discover", str(tmp_path / "missing.csv"))
    assert res.returncode == 2 and "missing.csv" in res.stderr and "umm: error" in res.stderr
