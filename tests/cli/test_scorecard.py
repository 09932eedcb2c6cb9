"""`umm scorecard`, run as a real subprocess: the quick grid writes every file; bad options exit 2 naming them."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from umm_engine.sim.run import CSV_COLUMNS, read_csv_columns


def _umm(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=300)


def test_quick_scorecard_writes_table_heatmap_and_runs(tmp_path: Path) -> None:
    res = _umm("scorecard", "--quick", "--jobs", "2", "--out", str(tmp_path), "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc == json.loads((tmp_path / "scorecard.json").read_text())
    n = len(doc["rows"])
    assert n >= 4 and doc["summary"]["cases"] == n
    assert f"[{n}/{n}]" in res.stderr  # progress
    md = (tmp_path / "scorecard.md").read_text()
    assert "## Thresholds" in md and f"{n} cases in" in md
    assert (tmp_path / "heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from umm_engine.model import stiffness

    # Appendix B's Fig. 14-style plot, once the engine has workspace_indices
    assert (tmp_path / "fig14.png").exists() == hasattr(stiffness, "workspace_indices")
    for r in doc["rows"]:
        assert r["status"] in ("ok", "failed", "unstable", "diverged")
        if r["run_csv"] is not None:
            cols = read_csv_columns((tmp_path / r["run_csv"]).read_text())
            assert set(CSV_COLUMNS) <= set(cols) and len(cols["t"]) > 100
    assert len(list((tmp_path / "runs").glob("*.csv"))) == sum(r["run_csv"] is not None for r in doc["rows"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--controllers", "mpc-x"], "--controllers: controller = 'mpc-x'"),
        (["--scenarios", "paper-9"], "--scenarios: scenario = 'paper-9'"),
        (["--variants", "wind"], "--variants: variant = 'wind'"),
        (["--jobs", "0"], "--jobs = 0"),
        (["--controllers", "mpc-i/nope"], "--controllers: controller = 'mpc-i/nope'"),
        (["--jobs", "x"], "--jobs: invalid int value"),
        (["--variants", ","], "--variants: no names given"),
        (["--scenarios", "pick-0.15", "--variants", "slider-friction"], "the selection has no cases"),
    ],
)
def test_bad_options_exit_2_naming_the_option(tmp_path: Path, args: list[str], message: str) -> None:
    res = _umm("scorecard", "--out", str(tmp_path), *args)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr
    assert not (tmp_path / "scorecard.json").exists()
