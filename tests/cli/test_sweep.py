"""`umm sweep` on real two-worker Dask clusters: the CLI end to end (embedded LocalCluster, a subprocess) and on an
existing scheduler; a worker killed mid-sweep; refusals before any cluster starts."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from umm_engine.evaluate.sweep import STATUSES, SweepSpec, sample_cases

pytestmark = pytest.mark.xdist_group("sweep")  # one worker: the module shares one two-worker cluster (pytest -n)

SPEC = """
samples = 3
seed = 7
controllers = ["lqr-i/ours", "open-loop+zv/ours"]
scenarios = ["paper-4.1"]
[params]
stiffness_scale = { dist = "choice", values = [0.2, 1.0, 1.2] }   # 0.2: soft cables, the slider leaves its rail
load_mass = { dist = "uniform", low = 1.0, high = 1.6 }
noise_seed = { dist = "uniform", low = 0, high = 9 }
"""


def _umm(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    exe = shutil.which("umm", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "umm_cli.main"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout)


def _spec(tmp_path: Path, text: str = SPEC) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes, one thread each, on loopback (as the embedded default)."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None) as lc,
        Client(lc) as client,
    ):
        yield lc, client


def _check_table(path: Path, spec_path: Path) -> list[dict]:
    import tomllib

    cases = sample_cases(SweepSpec.from_dict(tomllib.loads(spec_path.read_text())))
    rows = pq.read_table(path).to_pylist()
    assert [r["key"] for r in rows] == [c.key for c in cases]  # one row per case, in order, keys unique
    assert len({r["key"] for r in rows}) == len(rows)
    assert {r["status"] for r in rows} <= set(STATUSES)
    for c, r in zip(cases, rows, strict=True):
        v = dict(c.values)
        assert r["stiffness_scale"] == v["stiffness_scale"] and r["noise_seed"] == int(v["noise_seed"])
        if v["stiffness_scale"] == 0.2 and r["controller"] == "lqr-i":  # soft cables: a row with status and message
            assert r["status"] == "diverged" and "travel" in r["message"] and r["p_mz_peak_mm"] is None
        elif r["controller"] == "open-loop+zv":
            assert r["status"] == "stable" and r["p_mz_peak_mm"] > 0 and r["seconds"] > 0
    return rows


def test_the_cli_end_to_end_on_its_embedded_cluster(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    out, plot = tmp_path / "r" / "results.parquet", tmp_path / "sweep.png"
    res = _umm("sweep", str(spec), "--workers", "2", "--out", str(out), "--plot", str(plot), "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    rows = _check_table(out, spec)
    assert summary["rows"] == len(rows) == 6 and summary["workers"] == 2
    assert sum(summary["by_status"].values()) == 6 and summary["by_status"]["diverged"] >= 1
    assert summary["by_controller"]["lqr-i/ours"]["runs"] == 3 and summary["runs_per_s"] > 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads(pq.read_schema(out).metadata[b"umm-sweep"])
    assert meta["schema"] == "umm-sweep/1" and meta["seed"] == 7


def test_the_same_spec_on_an_existing_scheduler(cluster, tmp_path: Path, capsys) -> None:
    from umm_cli.main import main

    lc, _ = cluster
    spec = _spec(tmp_path)
    out = tmp_path / "results.parquet"
    assert main(["sweep", str(spec), "--scheduler", lc.scheduler_address, "--out", str(out), "--chunk", "2"]) == 0
    text = capsys.readouterr().out
    assert "6 runs" in text and "on 2 workers" in text
    _check_table(out, spec)


def test_a_worker_killed_mid_sweep_is_retried_and_nothing_counts_twice(cluster) -> None:
    from umm_cli.sweep import run_sweep

    _, client = cluster
    doc = {
        "samples": 12,
        "seed": 3,
        "controllers": ["mpc-pi/ours", "open-loop/ours"],
        "scenarios": ["paper-4.1"],
        "params": {"stiffness_scale": {"dist": "uniform", "low": 0.9, "high": 1.1}},
    }
    cases = sample_cases(SweepSpec.from_dict(doc))
    before = set(client.scheduler_info()["workers"])
    killed: dict[str, object] = {}

    def kill_once(rows: dict) -> None:
        if killed:
            return
        busy = [w for w, keys in client.processing().items() if keys] or sorted(client.scheduler_info()["workers"])
        killed["worker"], killed["rows"] = busy[0], len(rows)
        client.run(os._exit, 1, workers=[busy[0]], on_error="return")  # the worker dies mid-call

    rows = run_sweep(client, cases, 2, progress=False, on_result=kill_once)
    assert killed and killed["rows"] < len(cases)  # the kill came mid-sweep
    assert sorted(rows) == sorted(c.key for c in cases)  # every case exactly once
    assert all(r["status"] == "stable" for r in rows.values())  # no task was lost to the kill
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(client.scheduler_info()["workers"]) < 2:
        time.sleep(0.2)
    after = set(client.scheduler_info()["workers"])
    assert killed["worker"] in before and killed["worker"] not in after  # that worker died (its nanny restarted one)
    # the killed worker's runs are the same physics as a fresh run of the same cases
    from umm_engine.evaluate.sweep import run_chunk

    for r, fresh in zip([rows[c.key] for c in cases[:2]], run_chunk(cases[:2]), strict=True):
        assert r["p_mz_peak_mm"] == fresh["p_mz_peak_mm"] and r["tau_p1_rms_Nm"] == fresh["tau_p1_rms_Nm"]


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--workers", "0"], "--workers = 0"),
        (["--chunk", "0"], "--chunk = 0"),
        (["--scheduler", "http://x"], "--scheduler"),
    ],
)
def test_bad_options_exit_2_naming_them(tmp_path: Path, capsys, args: list[str], says: str) -> None:
    from umm_cli.main import main

    code = main(["sweep", str(_spec(tmp_path)), "--out", str(tmp_path / "o.parquet"), *args])
    assert code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "o.parquet").exists()


def test_a_bad_spec_exits_2_naming_the_file_and_the_field(tmp_path: Path, capsys) -> None:
    from umm_cli.main import main

    spec = _spec(tmp_path, SPEC.replace("samples = 3", "samples = -3"))
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o.parquet")]) == 2
    err = capsys.readouterr().err
    assert str(spec) in err and "samples = -3" in err
    broken = _spec(tmp_path, "samples = [")
    assert main(["sweep", str(broken), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "not TOML" in capsys.readouterr().err


def test_a_diagnose_spec_diagnoses_every_dataset_on_the_cluster(cluster, tmp_path: Path, capsys) -> None:
    """Part 4's Dask half: a clean record, one with 30 ms of input delay, and a file that is no record."""
    from umm_cli.main import main
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.measurement import sidecar_path
    from umm_engine.lab.synth import sidecar, synthesize, to_csv

    data = tmp_path / "data"
    data.mkdir()
    for name, effects in (("clean", []), ("late", [("input_delay", {"delay": 0.03})])):
        meas, _ = synthesize(effects, Excitation(duration=10.0), seed=2)
        (data / f"{name}.csv").write_text(to_csv(meas))
        sidecar_path(data / f"{name}.csv").write_text(json.dumps(sidecar(meas)))
    (data / "junk.csv").write_text("not,a\nrecord,at all\n")
    spec = _spec(
        tmp_path,
        '[diagnose]\ndatasets = ["data/*.csv", "data/late.csv"]\n'
        'candidates = ["input_delay", "stiffness_scale", "torque_gain_error"]\n',
    )
    lc, _ = cluster
    out = tmp_path / "diag.parquet"
    assert main(["sweep", str(spec), "--scheduler", lc.scheduler_address, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    rows = {Path(r["dataset"]).name: r for r in pq.read_table(out).to_pylist()}
    assert sorted(rows) == ["clean.csv", "junk.csv", "late.csv"] and summary["rows"] == 3  # late.csv once
    assert rows["late.csv"]["status"] == "ok" and rows["late.csv"]["missing_effect"] == "input_delay"
    assert json.loads(rows["late.csv"]["best_params"])["delay"] == pytest.approx(0.03, abs=0.005)
    assert rows["clean.csv"]["status"] == "ok" and rows["clean.csv"]["missing_effect"] is None
    assert rows["clean.csv"]["baseline_nrmse"] < rows["late.csv"]["baseline_nrmse"]
    assert rows["junk.csv"]["status"] == "failed" and rows["junk.csv"]["message"]
    assert summary["missing_effects"] == {"input_delay": 1, "none": 1, "failed": 1}


def test_a_diagnose_pattern_that_matches_nothing_exits_2_naming_it(tmp_path: Path, capsys) -> None:
    from umm_cli.main import main

    spec = _spec(tmp_path, '[diagnose]\ndatasets = ["nothing/*.csv"]\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "diagnose.datasets[0] = 'nothing/*.csv': matches no file" in capsys.readouterr().err
