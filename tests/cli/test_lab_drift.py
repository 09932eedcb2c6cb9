"""Drift against physics, through the CLI (`umm synth`, `umm fit --robot`, `umm ledger --robot --plot --json`, run
in-process by `umm_cli.main.main`): a rig whose cable stiffness slackens step by step (stiffness_scale.scale_z,
eq 10's K_z) is fitted run after run as versions of robot r1; the drift series recovers each imposed value within
its sigmas and the trend's sign, while a robot with constant parameters (r2) shows no significant trend.

UMM_DRIFT_PNG=docs/img/drift.png also writes the test's figure there (the README's drift plot).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from umm_cli.main import main

SLACK = (1.00, 0.97, 0.94, 0.91)  #: r1's imposed K_z scale, run after run (a cable slackening 3 % per run)
FRICTION_NM = 0.012  #: r2's pendulum joint friction, N m, the same in every run
DURATION_S = "3"  #: short records: a 3-parameter fit costs ~2 s here


def _umm(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def _synth_fit(capsys, tmp_path: Path, name: str, effect: str, fit: str, seed: int, *fit_args: str) -> dict:
    data = tmp_path / f"{name}.csv"
    code, _, err = _umm(
        capsys, "synth", "--effect", effect, "--seed", str(seed), "--duration", DURATION_S, "--out", str(data)
    )
    assert code == 0, err
    code, out, err = _umm(
        capsys, "fit", str(data), "--effect", fit, "--ledger", str(tmp_path / "l.sqlite"), "--json", *fit_args
    )
    assert code == 0, err
    return json.loads(out)


def test_a_slackening_cable_shows_as_a_significant_trend_and_a_constant_robot_as_none(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    ledger = str(tmp_path / "l.sqlite")
    fitted = []
    for i, scale in enumerate(SLACK):
        effect = f"stiffness_scale:scale_z={scale},scale_alpha=1,scale_beta=1"
        fitted.append(_synth_fit(capsys, tmp_path, f"r1-{i}", effect, "stiffness_scale", 10 + i, "--robot", "r1"))
        assert fitted[-1]["robot"] == "r1"
    for i in range(3):
        effect = f"pendulum_coulomb_friction:torque={FRICTION_NM}"
        doc = _synth_fit(capsys, tmp_path, f"r2-{i}", effect, "pendulum_coulomb_friction", 20 + i, "--robot", "r2")
        assert doc["robot"] == "r2"

    png = tmp_path / "drift.png"
    code, out, err = _umm(capsys, "ledger", "--ledger", ledger, "--robot", "r1", "--plot", str(png), "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["robot"] == "r1" and [v["id"] for v in doc["versions"]] == [f["version"] for f in fitted]
    assert all(v["robot"] == "r1" for v in doc["versions"])
    series = {f"{s['effect']}.{s['param']}": s for s in doc["drift"]["series"]}
    assert set(series) == {"stiffness_scale.scale_z", "stiffness_scale.scale_alpha", "stiffness_scale.scale_beta"}
    z = series["stiffness_scale.scale_z"]
    for point, scale in zip(z["points"], SLACK, strict=True):  # each run's K_z scale, recovered within its sigmas
        assert point["sd"] is not None and 0 < point["sd"] < 0.1 * (SLACK[0] - SLACK[1])
        assert abs(point["value"] - scale) < 3 * point["sd"], (point, scale)
    trend = z["trend"]
    assert trend["significant"] and trend["slope"] < 0 and trend["per"] == "version"
    assert abs(trend["slope"] - (SLACK[1] - SLACK[0])) < 3 * trend["sd"], trend
    for name in ("stiffness_scale.scale_alpha", "stiffness_scale.scale_beta"):  # unchanged cables: no trend
        assert not series[name]["trend"]["significant"], series[name]["trend"]
    assert png.stat().st_size > 20_000
    if os.environ.get("UMM_DRIFT_PNG"):
        shutil.copy(png, os.environ["UMM_DRIFT_PNG"])

    code, out, err = _umm(capsys, "ledger", "--ledger", ledger, "--robot", "r2", "--json")
    assert code == 0, err
    (torque,) = json.loads(out)["drift"]["series"]
    assert len(torque["points"]) == 3 and not torque["trend"]["significant"], torque["trend"]
    for point in torque["points"]:  # within 1 %: a Coulomb torque's sd is optimistic on quantised encoders (~5 sd)
        assert abs(point["value"] - FRICTION_NM) < 0.01 * FRICTION_NM, point

    code, out, err = _umm(capsys, "ledger", "--ledger", ledger, "--robot", "r1")  # the text form
    assert code == 0 and "stiffness_scale.scale_z" in out and "significant" in out, err
    code, out, err = _umm(capsys, "ledger", "--ledger", ledger, "--robot", "r3")
    assert code == 0 and "no versions" in out and "r1, r2" in out


def test_a_fit_records_the_robot_its_dataset_came_from(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    data = tmp_path / "d.csv"
    code, _, err = _umm(capsys, "synth", "--duration", DURATION_S, "--out", str(data))
    assert code == 0, err
    side = data.with_suffix(".meta.json")
    side.write_text(json.dumps({**json.loads(side.read_text()), "robot": "r7", "run_id": "run-00004"}))
    code, out, err = _umm(capsys, "fit", str(data), "--effect", "pendulum_coulomb_friction", "--json")
    assert code == 0, err
    assert json.loads(out)["robot"] == "r7"  # from the dataset's sidecar (a dataset the service made from a run)
    code, _, err = _umm(capsys, "fit", str(data), "--effect", "pendulum_coulomb_friction", "--robot", "r1")
    assert code == 2 and "--robot r1" in err and "'r7'" in err
    side.write_text(json.dumps({**json.loads(side.read_text()), "robot": "no/slash"}))
    code, _, err = _umm(capsys, "fit", str(data), "--effect", "pendulum_coulomb_friction")
    assert code == 2 and "sidecar: robot = 'no/slash'" in err, err
    code, _, err = _umm(capsys, "ledger", str(data), "--robot", "no/slash")
    assert code == 2 and "--robot" in err and "no/slash" in err
