"""The ledger keyed by robot (umm_engine/lab/ledger.py, schema 2): versions record their robot, a robot's versions
are selected, and a schema-1 ledger (as umm 0.4 wrote it) is migrated on open with every version kept."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from umm_engine.lab.ledger import Ledger
from umm_engine.lab.ledger_records import LedgerError

#: The schema of umm <= 0.4 (schema_version 1), verbatim: what existing ledger files hold.
SCHEMA_1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE versions (
    seq INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE, parent TEXT REFERENCES versions(id), created TEXT NOT NULL,
    base_model TEXT NOT NULL, effects TEXT NOT NULL, notes TEXT NOT NULL DEFAULT '');
CREATE TABLE evaluations (
    version TEXT NOT NULL REFERENCES versions(id), sha256 TEXT NOT NULL, path TEXT NOT NULL, created TEXT NOT NULL,
    metrics TEXT NOT NULL, PRIMARY KEY (version, sha256));
"""
FRICTION = {"name": "pendulum_coulomb_friction", "params": {"torque": 0.012}, "uncertainty": {"torque": 0.001}}


def _old_ledger(path: Path) -> None:
    """A schema-1 file with base, v1 (an effect) and an evaluation of v1, written without our code."""
    con = sqlite3.connect(path)
    con.executescript(SCHEMA_1)
    con.execute("INSERT INTO meta VALUES ('format', 'umm-ledger'), ('schema_version', '1')")
    rows = [
        (0, "base", None, "2026-01-02T03:04:05.000+00:00", "{}", "[]", "the bare Table 1 model"),
        (1, "v1", "base", "2026-01-03T03:04:05.000+00:00", "{}", json.dumps([FRICTION]), "umm fit --effect x"),
    ]
    con.executemany("INSERT INTO versions VALUES (?, ?, ?, ?, ?, ?, ?)", rows)
    metrics = {"nrmse": 0.05, "channels": {"p_mz": {"fit_percent": 95.0, "nrmse": 0.05}}}
    con.execute(
        "INSERT INTO evaluations VALUES ('v1', ?, '/data/run.csv', '2026-01-03T03:04:06.000+00:00', ?)",
        ("ab" * 32, json.dumps(metrics)),
    )
    con.commit()
    con.close()


def test_a_schema_1_ledger_is_migrated_on_open_and_keeps_its_versions(tmp_path: Path) -> None:
    path = tmp_path / "umm-ledger.sqlite"
    _old_ledger(path)
    led = Ledger(path)
    versions = led.versions()
    assert [v.id for v in versions] == ["base", "v1"]
    v1 = versions[1]
    assert v1.robot is None and v1.parent == "base" and v1.notes == "umm fit --effect x"
    assert v1.params == {"pendulum_coulomb_friction": {"torque": 0.012}}
    assert v1.uncertainties == {"pendulum_coulomb_friction": {"torque": 0.001}}
    assert len(v1.evaluations) == 1 and v1.evaluations[0].nrmse == 0.05
    with sqlite3.connect(path) as con:  # the file itself is now schema 2
        assert con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("2",)
        assert "robot" in {r[1] for r in con.execute("PRAGMA table_info(versions)")}
    con.close()
    v2 = led.add_version("v1", [FRICTION], robot="r1", notes="after the migration")
    assert v2.id == "v2" and v2.robot == "r1"
    again = Ledger(path)  # a second open finds schema 2 and changes nothing
    assert [(v.id, v.robot) for v in again.versions()] == [("base", None), ("v1", None), ("v2", "r1")]
    assert again.get("v1").evaluations[0].dataset.sha256 == "ab" * 32


def test_versions_are_selected_by_robot_in_creation_order(tmp_path: Path) -> None:
    led = Ledger(tmp_path / "l.sqlite")
    for robot in ("r1", "r2", "r1", None, "r1"):
        led.add_version(None, [FRICTION], robot=robot)
    assert [v.id for v in led.versions(robot="r1")] == ["v1", "v3", "v5"]
    assert [v.id for v in led.versions(robot="r2")] == ["v2"]
    assert led.versions(robot="r9") == []
    assert [v.id for v in led.versions()] == ["base", "v1", "v2", "v3", "v4", "v5"]
    assert led.robots() == ["r1", "r2"]
    assert led.get("v3").as_dict()["robot"] == "r1" and led.get("v4").as_dict()["robot"] is None


@pytest.mark.parametrize("robot", ["", "r 1", "a" * 65, "umm/r1", "*", 7])
def test_a_bad_robot_id_is_refused_naming_it_and_nothing_is_written(tmp_path: Path, robot: object) -> None:
    led = Ledger(tmp_path / "l.sqlite")
    with pytest.raises(LedgerError, match=r"robot = .*1-64 letters, digits, '-' or '_'"):
        led.add_version(None, [FRICTION], robot=robot)  # type: ignore[arg-type]
    with pytest.raises(LedgerError, match="robot = "):
        led.versions(robot=robot)  # type: ignore[arg-type]
    assert led.ids() == ["base"]


def test_a_ledger_of_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "l.sqlite"
    Ledger(path).ids()
    with sqlite3.connect(path) as con:
        con.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    con.close()
    with pytest.raises(LedgerError, match="newer umm"):
        Ledger(path).ids()
