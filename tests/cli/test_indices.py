"""`umm indices`: the Appendix B indices over the workspace, printed, as JSON and as a Fig. 14-style PNG."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from umm_engine.model.params import table1
from umm_engine.model.stiffness import performance_indices, stiffness_at


def _umm(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=300)


def test_indices_help() -> None:
    res = _umm("indices", "--help")
    assert res.returncode == 0, res.stderr
    assert "usage: umm indices" in res.stdout and "--points" in res.stdout and "B.4" in res.stdout


def test_indices_writes_a_png_and_valid_json(tmp_path: Path) -> None:
    png = tmp_path / "fig14.png"
    res = _umm("indices", "--points", "21", "--json", "--out", str(png))
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))  # strict JSON
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert doc["png"] == str(png)
    assert len(doc["p_mx"]) == len(doc["p_my"]) == 21
    J = np.array(doc["J_mest"], dtype=float)  # null (outside) -> nan
    assert J.shape == (21, 21)
    inside = np.array(doc["inside"])
    assert np.array_equal(np.isnan(J), ~inside) and inside.any() and not inside.all()
    # a grid value against the engine directly
    i, j = 10, 10  # the centre of an odd grid over the symmetric frame
    assert doc["p_mx"][j] == 0.0 and doc["p_my"][i] == 0.0
    assert J[i, j] == performance_indices(stiffness_at(table1(), 0.0, 0.0).K_mest)[0]
    pos1 = doc["at_positions"]["POS1"]
    assert (pos1["p_mx"], pos1["p_my"]) == (-0.1, 0.05)
    J1, k1 = performance_indices(stiffness_at(table1(), -0.1, 0.05).K_md)
    assert math.isclose(pos1["J_md"], J1, rel_tol=1e-12) and math.isclose(pos1["kappa_md"], k1, rel_tol=1e-12)


def test_indices_text_and_bad_points() -> None:
    res = _umm("indices", "--points", "5")
    assert res.returncode == 0, res.stderr
    assert "POS1" in res.stdout and "J_md" in res.stdout and "outside" not in res.stderr
    bad = _umm("indices", "--points", "1")
    assert bad.returncode == 2 and "--points" in bad.stderr and "2 .. 401" in bad.stderr
