"""The model lab from the command line: synth -> compare -> diagnose -> fit -> ledger, as a user runs it."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def _umm(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=600, cwd=cwd)


@pytest.mark.parametrize("command", ["compare", "diagnose", "fit", "ledger", "synth"])
def test_lab_commands_have_help(command: str) -> None:
    res = _umm(command, "--help")
    assert res.returncode == 0 and "usage: umm" in res.stdout, res.stderr


def test_walkthrough_finds_the_hidden_effect_and_the_error_falls(tmp_path: Path) -> None:
    data = tmp_path / "rig.csv"
    res = _umm(
        "synth",
        "--effect",
        "pendulum_coulomb_friction:torque=0.015",
        "--seed",
        "4",
        "--duration",
        "20",
        "--out",
        str(data),
    )
    assert res.returncode == 0, res.stderr
    text = data.read_text() + data.with_suffix(".meta.json").read_text()
    assert "coulomb" not in text and "friction" not in text  # nothing names the effect
    digest = hashlib.sha256(data.read_bytes()).hexdigest()

    res = _umm("compare", str(data), "--json", "--plot", str(tmp_path / "cmp.png"))
    assert res.returncode == 0, res.stderr
    before = json.loads(res.stdout)
    assert before["mean_nrmse"] > 0.2 and (tmp_path / "cmp.png").stat().st_size > 20_000

    res = _umm("diagnose", str(data), "--json", "--plot", str(tmp_path / "diag.png"))
    assert res.returncode == 0, res.stderr
    diag = json.loads(res.stdout)
    assert diag["verdict"]["missing_effect"] == "pendulum_coulomb_friction"
    assert diag["candidates"][0]["effect"] == "pendulum_coulomb_friction" and diag["candidates"][0]["significant"]
    assert set(diag["baseline"]) >= {"nrmse", "fit_percent"}

    res = _umm("fit", str(data), "--effect", "pendulum_coulomb_friction", "--json")
    assert res.returncode == 0, res.stderr
    fit = json.loads(res.stdout)
    assert fit["version"] == "v1" and fit["effects"] == ["pendulum_coulomb_friction"]
    assert abs(fit["params"]["pendulum_coulomb_friction"]["torque"] - 0.015) < 0.0015
    assert fit["nrmse_after"] < 0.1 * fit["nrmse_before"]

    res = _umm("diagnose", str(data), "--model", "v1", "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["verdict"]["missing_effect"] is None

    res = _umm("ledger", str(data), "--json", "--plot", str(tmp_path / "ledger.png"))
    assert res.returncode == 0, res.stderr
    ledger = json.loads(res.stdout)
    assert [v["id"] for v in ledger["versions"]] == ["base", "v1"]
    nrmse = [h["nrmse"] for h in ledger["history"]]
    assert len(nrmse) == 2 and nrmse[1] < nrmse[0]
    assert (tmp_path / "umm-ledger.sqlite").exists() and (tmp_path / "ledger.png").exists()
    assert hashlib.sha256(data.read_bytes()).hexdigest() == digest  # the user's file is never modified


@pytest.mark.parametrize(
    "args, needle",
    [
        (["compare", "missing.csv"], "missing.csv"),
        (["synth", "--effect", "warp_drive:power=1", "--out", "x.csv"], "warp_drive"),
        (["synth", "--effect", "pendulum_coulomb_friction:torque=-1", "--out", "x.csv"], "torque"),
        (["fit", "x.csv", "--effect", "pendulum_coulomb_friction"], "x.csv"),
    ],
)
def test_lab_bad_input_is_a_clear_error(args: list[str], needle: str, tmp_path: Path) -> None:
    res = _umm(*args, cwd=tmp_path)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert needle in res.stderr and "Traceback" not in res.stderr


def test_bad_model_version_names_the_existing_ones(tmp_path: Path) -> None:
    data = tmp_path / "d.csv"
    assert _umm("synth", "--duration", "5", "--out", str(data)).returncode == 0
    res = _umm("compare", str(data), "--model", "v9")
    assert res.returncode == 2 and "v9" in res.stderr and "base" in res.stderr, res.stderr


USER_EFFECTS = """
import numpy as np
from umm_engine.lab.catalog import ParamSpec, custom_effect

@custom_effect(params=[ParamSpec("k", "N m s^3/rad^3", 0.0, 10.0, off=0.0, typical=0.1)],
               meaning="cubic damping in both pendulum joints")
def pendulum_cubic_damping(t, x, u, p):
    f = np.zeros(6)
    f[3] = p["k"] * x[7] ** 3
    f[4] = p["k"] * x[9] ** 3
    return f
"""


def test_effects_module_user_effect_end_to_end(tmp_path: Path) -> None:
    """--effects-module: a user effect is synthesised, fitted into the ledger and replayed from it."""
    effects = tmp_path / "my_effects.py"
    effects.write_text(USER_EFFECTS)
    data = tmp_path / "rig.csv"
    res = _umm(
        "synth",
        "--effect",
        "pendulum_cubic_damping:k=0.5",
        "--duration",
        "5",
        "--seed",
        "3",
        "--out",
        str(data),
        "--effects-module",
        str(effects),
    )
    assert res.returncode == 0, res.stderr

    res = _umm("fit", str(data), "--effect", "pendulum_cubic_damping", "--json")  # not loaded: a clear error
    assert res.returncode == 2 and "pendulum_cubic_damping" in res.stderr and "Traceback" not in res.stderr
    res = _umm("fit", str(data), "--effect", "pendulum_cubic_damping", "--effects-module", str(effects), "--json")
    assert res.returncode == 0, res.stderr
    fit = json.loads(res.stdout)
    assert fit["version"] == "v1" and fit["effects"] == ["pendulum_cubic_damping"]
    assert abs(fit["params"]["pendulum_cubic_damping"]["k"] - 0.5) < 0.05
    assert fit["nrmse_after"] < 0.1 * fit["nrmse_before"]

    res = _umm("compare", str(data), "--model", "v1", "--effects-module", str(effects), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["mean_nrmse"] == pytest.approx(fit["nrmse_after"], rel=1e-6)
    res = _umm("compare", str(data), "--model", "v1")
    assert res.returncode == 2 and "pendulum_cubic_damping" in res.stderr and "--effects-module" in res.stderr

    twin = tmp_path / "twin.py"
    twin.write_text(USER_EFFECTS)
    res = _umm("compare", str(data), "--effects-module", str(effects), "--effects-module", str(twin))
    assert res.returncode == 2 and "'pendulum_cubic_damping' is defined twice" in res.stderr
    assert str(effects) in res.stderr and str(twin) in res.stderr
    empty = tmp_path / "empty.py"
    empty.write_text("X = 1\n")
    res = _umm("compare", str(data), "--effects-module", str(empty))
    assert res.returncode == 2 and "defines no effect" in res.stderr, res.stderr
    broken = tmp_path / "broken.py"
    broken.write_text("from umm_engine.lab.catalog import register\n")  # the removed registry API
    res = _umm("compare", str(data), "--effects-module", str(broken))
    assert res.returncode == 2 and "ImportError" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_a_term_outside_the_catalog_is_fitted_recorded_and_replayed_from_the_ledger(tmp_path: Path) -> None:
    """synth --term hides a cable-carrier drag; fit --term finds its coefficient; the ledger keeps the expression."""
    data = tmp_path / "drag.csv"
    res = _umm("synth", "--term", "p_mz: -4.0*dp_s", "--seed", "2", "--duration", "8", "--out", str(data))
    assert res.returncode == 0, res.stderr
    assert "dp_s" not in data.read_text() + data.with_suffix(".meta.json").read_text()
    res = _umm("fit", str(data), "--term", "p_mz: dp_s", "--json")
    assert res.returncode == 0, res.stderr
    fit = json.loads(res.stdout)
    assert fit["effects"] == ["discovered"] and fit["terms"] == {"discovered": [{"row": "p_mz", "expression": "dp_s"}]}
    assert abs(fit["params"]["discovered"]["c0"] + 4.0) < 0.2, fit["params"]
    assert fit["nrmse_after"] < 0.5 * fit["nrmse_before"], fit
    res = _umm("ledger", str(data))
    assert res.returncode == 0 and "discovered [p_mz: dp_s]" in res.stdout, res.stdout + res.stderr
    res = _umm("compare", str(data), "--model", "v1", "--json")
    assert res.returncode == 0, res.stderr
    assert abs(json.loads(res.stdout)["mean_nrmse"] - fit["nrmse_after"]) < 1e-9
    res = _umm("fit", str(data), "--term", "p_mz: open('x')")
    assert res.returncode == 2 and "open" in res.stderr and "Traceback" not in res.stderr, res.stderr
    res = _umm("fit", str(data))
    assert res.returncode == 2 and "--term" in res.stderr, res.stderr
    for cmd in (["fit", str(data)], ["synth", "--duration", "5", "--out", str(tmp_path / "x.csv")]):
        res = _umm(*cmd, "--term", "p_mz: 1e9*dp_s")  # a drag no rig has: the replay diverges
        assert res.returncode == 2 and "diverged" in res.stderr and "Traceback" not in res.stderr, res.stderr
    res = _umm("fit", str(data), "--discovered", "--json")  # discover first, then fit what it proposes
    assert res.returncode == 0, res.stderr
    found = json.loads(res.stdout)
    assert found["version"] == "v2" and found["terms"] == fit["terms"], found
    assert abs(found["params"]["discovered"]["c0"] + 4.0) < 0.2, found["params"]
