"""The model ledger: persistence, parent chains, history, errors and crash safety (umm_engine/lab/ledger.py)."""

from __future__ import annotations

import itertools
import json
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from umm_engine.lab import ledger as ledger_mod
from umm_engine.lab.ledger import BASE_ID, Ledger, default_ledger_path
from umm_engine.lab.ledger_records import DatasetKey, LedgerError


def _data(tmp_path: Path, name: str = "run.csv", text: str = "t,p_mz\n0,0\n0.01,1e-3\n") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _metrics(nrmse: dict[str, float]) -> dict[str, object]:
    return {
        "nrmse": sum(nrmse.values()) / len(nrmse),
        "channels": {k: {"fit_percent": 100 * (1 - v), "nrmse": v} for k, v in nrmse.items()},
    }


def test_default_location_is_beside_the_data(tmp_path: Path) -> None:
    data = _data(tmp_path)
    assert default_ledger_path(data) == tmp_path.resolve() / "umm-ledger.sqlite"


def test_base_is_created_on_first_use_and_versions_persist_across_instances(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "ledger.sqlite"
    data = _data(tmp_path)
    led = Ledger(path)
    base = led.get(BASE_ID)
    assert base.id == "base" and base.parent is None and base.effects == ()
    assert base.base_model["parameters"] == "Table 1"
    assert base.base_model["values"]["K_z"] > 0
    assert led.get("v0").id == "base"
    led.evaluate("base", data, _metrics({"theta_p1": 0.30, "p_mz": 0.10}))
    v1 = led.add_version(
        "base",
        ["pendulum_coulomb_friction"],
        params={"pendulum_coulomb_friction": {"torque": 0.0101}},
        uncertainties={"pendulum_coulomb_friction": {"torque": 0.0002}},
        evaluations={data: _metrics({"theta_p1": 0.02, "p_mz": 0.05})},
        notes="first fix",
    )
    assert v1.id == "v1" and v1.parent == "base"
    del led

    again = Ledger(path)  # a new instance on the same file: everything is back
    assert [v.id for v in again.versions()] == ["base", "v1"]
    got = again.get("v1")
    assert got.effect_names == ["pendulum_coulomb_friction"]
    assert got.params == {"pendulum_coulomb_friction": {"torque": 0.0101}}
    assert got.uncertainties == {"pendulum_coulomb_friction": {"torque": 0.0002}}
    assert got.notes == "first fix"
    assert got.base_model == base.base_model  # inherited from the parent
    ev = got.evaluation(data)
    assert ev is not None
    assert ev.nrmse == pytest.approx(0.035)
    assert ev.fit_percent == {"theta_p1": pytest.approx(98.0), "p_mz": pytest.approx(95.0)}
    assert ev.channel_nrmse["theta_p1"] == pytest.approx(0.02)
    assert ev.dataset == DatasetKey.of(data)
    json.dumps(got.as_dict(), allow_nan=False)


def test_parent_chain_and_history_ordering(tmp_path: Path) -> None:
    data, other = _data(tmp_path), _data(tmp_path, "other.csv", "t,p_mz\n0,1\n0.01,2\n")
    led = Ledger(tmp_path / "l.sqlite")
    led.evaluate("base", data, _metrics({"theta_p1": 0.40, "p_mz": 0.20}))
    v1 = led.add_version(
        "base",
        [{"name": "cubic_stiffness_z", "params": {"k3": 2e5}, "uncertainty": {"k3": 1e3}}],
        evaluations={data: _metrics({"theta_p1": 0.30, "p_mz": 0.05})},
    )
    side = led.add_version(
        "base",
        ["torque_gain_error"],
        params={"torque_gain_error": {"gain": 0.9}},
        evaluations={data: _metrics({"theta_p1": 0.35, "p_mz": 0.19})},
    )
    inherited = [e.as_dict() for e in led.get(v1.id).effects]  # a version repeats its parent's effects
    v3 = led.add_version(
        v1.id,
        [
            *inherited,
            {"name": "pendulum_coulomb_friction", "params": {"torque": 0.01}, "uncertainty": {"torque": None}},
        ],
    )
    led.evaluate(v3.id, data, _metrics({"theta_p1": 0.01, "p_mz": 0.01}))
    led.evaluate(v3.id, other, {"nrmse": 0.5, "fit_percent": {"p_mz": 50.0}})  # diagnose's baseline form
    assert (v1.id, side.id, v3.id) == ("v1", "v2", "v3")
    assert [v.id for v in led.chain("v3")] == ["base", "v1", "v3"]
    assert led.get("v3").effect_names == ["cubic_stiffness_z", "pendulum_coulomb_friction"]
    assert led.get("v3").uncertainties["pendulum_coulomb_friction"] == {"torque": None}

    hist = led.history(data)
    assert [h.version for h in hist] == ["base", "v1", "v2", "v3"]  # creation order
    assert [h.nrmse for h in hist] == pytest.approx([0.30, 0.175, 0.27, 0.01])
    assert hist[3].effects == ("cubic_stiffness_z", "pendulum_coulomb_friction")
    chain = led.history(data, version="v3")  # the branch v2 left out
    assert [h.version for h in chain] == ["base", "v1", "v3"]
    assert all(a.nrmse > b.nrmse for a, b in itertools.pairwise(chain))
    assert chain[-1].fit_percent["p_mz"] == pytest.approx(99.0)
    # the other dataset: only v3 was evaluated on it; nrmse from fit %
    (h,) = led.history(other)
    assert h.version == "v3" and h.channel_nrmse == {"p_mz": pytest.approx(0.5)}
    # history by key text, and a moved file keeps its history (content identifies it)
    assert [x.version for x in led.history(DatasetKey.of(data).key)] == ["base", "v1", "v2", "v3"]
    moved = tmp_path / "moved.csv"
    data.rename(moved)
    assert len(led.history(moved)) == 4
    assert led.latest().id == "v3"


def test_reevaluating_replaces_and_an_edited_file_is_a_new_dataset(tmp_path: Path) -> None:
    data = _data(tmp_path)
    led = Ledger(tmp_path / "l.sqlite")
    led.evaluate("base", data, _metrics({"p_mz": 0.3}))
    led.evaluate("base", data, _metrics({"p_mz": 0.2}))
    assert [h.nrmse for h in led.history(data)] == [pytest.approx(0.2)]
    data.write_text("t,p_mz\n0,0\n0.01,2e-3\n")
    assert led.history(data) == []


def test_bad_version_id_names_it_and_lists_the_existing(tmp_path: Path) -> None:
    led = Ledger(tmp_path / "l.sqlite")
    led.add_version(None, [])
    with pytest.raises(LedgerError, match=r"no model version 'v7' in ledger .*; existing versions: base, v1$"):
        led.get("v7")
    with pytest.raises(LedgerError, match=r"'v9'.*base, v1"):
        led.add_version("v9", [])
    with pytest.raises(LedgerError, match="'nope'"):
        led.evaluate("nope", DatasetKey("/x.csv", "0" * 64), _metrics({"p_mz": 0.1}))
    assert [v.id for v in led.versions()] == ["base", "v1"]  # nothing written by the failures


def test_bad_records_are_refused(tmp_path: Path) -> None:
    led = Ledger(tmp_path / "l.sqlite")
    with pytest.raises(LedgerError, match=r"cubic_stiffness_z.k3 = nan: not finite"):
        led.add_version("base", ["cubic_stiffness_z"], params={"cubic_stiffness_z": {"k3": float("nan")}})
    with pytest.raises(LedgerError, match="appears twice"):
        led.add_version("base", ["input_delay", "input_delay"])
    with pytest.raises(LedgerError, match=r"params for \['actuator_lag'\]"):
        led.add_version("base", ["input_delay"], params={"actuator_lag": {"tau": 0.01}})
    with pytest.raises(LedgerError, match="standard deviation is >= 0"):
        led.add_version(
            "base",
            ["input_delay"],
            params={"input_delay": {"delay": 0.01}},
            uncertainties={"input_delay": {"delay": -1.0}},
        )
    with pytest.raises(LedgerError, match="need 'nrmse'"):
        led.evaluate("base", DatasetKey("/x.csv", "0" * 64), {"channels": {}})
    with pytest.raises(LedgerError, match="not a file and not a dataset key"):
        led.evaluate("base", tmp_path / "missing.csv", _metrics({"p_mz": 0.1}))
    assert [v.id for v in led.versions()] == ["base"]


def test_a_file_that_is_not_a_ledger_is_refused(tmp_path: Path) -> None:
    csv = _data(tmp_path)
    with pytest.raises(LedgerError, match="not a UMM model ledger"):
        Ledger(csv).versions()
    assert csv.read_text() == "t,p_mz\n0,0\n0.01,1e-3\n"  # untouched
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as con:
        con.execute("CREATE TABLE things (x)")
    con.close()
    with pytest.raises(LedgerError, match="not a UMM model ledger"):
        Ledger(other).versions()


def test_exception_inside_the_write_leaves_the_previous_content(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = _data(tmp_path)
    path = tmp_path / "l.sqlite"
    led = Ledger(path)
    led.add_version(
        "base", ["input_delay"], params={"input_delay": {"delay": 0.02}}, evaluations={data: _metrics({"p_mz": 0.1})}
    )
    before = [v.as_dict() for v in led.versions()]

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk on fire")  # after the version row is written, before the evaluation

    monkeypatch.setattr(ledger_mod, "_insert_evaluation", boom)
    with pytest.raises(RuntimeError, match="disk on fire"):
        led.add_version(
            "v1",
            ["input_delay", "actuator_lag"],
            params={"input_delay": {"delay": 0.02}, "actuator_lag": {"tau": 0.01}},
            evaluations={data: _metrics({"p_mz": 0.05})},
        )
    monkeypatch.undo()
    reopened = Ledger(path)
    assert [v.as_dict() for v in reopened.versions()] == before
    assert reopened.add_version("v1", []).id == "v2"  # the failed write took no id


def test_killed_process_mid_write_leaves_the_previous_content(tmp_path: Path) -> None:
    data = _data(tmp_path)
    path = tmp_path / "l.sqlite"
    led = Ledger(path)
    led.add_version(
        "base", ["input_delay"], params={"input_delay": {"delay": 0.02}}, evaluations={data: _metrics({"p_mz": 0.1})}
    )
    before = [v.as_dict() for v in led.versions()]
    child = textwrap.dedent(f"""
        import os
        from umm_engine.lab import ledger as m
        real = m._insert_evaluation
        def die(*a, **k):
            real(*a, **k)
            os._exit(3)  # hard crash: no rollback, no close, the journal is left behind
        m._insert_evaluation = die
        m.Ledger({str(path)!r}).add_version("v1", ["actuator_lag"], params={{"actuator_lag": {{"tau": 0.01}}}},
                                            evaluations={{{str(data)!r}: {{"nrmse": 0.01}}}})
    """)
    res = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=60)
    assert res.returncode == 3, res.stderr
    reopened = Ledger(path)
    assert [v.as_dict() for v in reopened.versions()] == before
    with sqlite3.connect(path) as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    assert reopened.add_version("v1", []).id == "v2"


def test_a_compare_report_can_be_recorded_directly(tmp_path: Path) -> None:
    import numpy as np

    from umm_engine.lab.compare import compare_signals

    t = np.arange(500) / 100.0
    y = np.sin(2 * np.pi * t)
    rep = compare_signals(
        t, {"theta_p1": y, "beta_m": np.zeros(500)}, {"theta_p1": 0.8 * y, "beta_m": np.zeros(500)}, {}
    )
    data = _data(tmp_path)
    ev = Ledger(tmp_path / "l.sqlite").evaluate("base", data, rep)
    assert ev.nrmse == pytest.approx(0.2)
    assert ev.fit_percent["theta_p1"] == pytest.approx(80.0)
    assert ev.metrics["channels"]["theta_p1"]["rms"] == pytest.approx(rep.channels["theta_p1"].rms)
    assert ev.metrics["channels"]["beta_m"]["nrmse"] is None  # undefined for a constant channel
