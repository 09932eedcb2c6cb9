"""Measurement files (umm_engine/lab/measurement.py): the shared rig files and simulator runs load; every bad
file is refused with its row and column named; short gaps are bridged and reported; files stay untouched."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from umm_engine.control.design import make_controller
from umm_engine.lab.measurement import (
    OUTPUT_CHANNELS,
    REQUIRED,
    load_measurement,
    measurement_from_arrays,
    save_measurement,
    sidecar_path,
)
from umm_engine.lab.measurement_checks import MAX_GAP, MeasurementError
from umm_engine.sim import scenarios
from umm_engine.sim.run import CSV_COLUMNS, EXTRA_COLUMNS
from umm_engine.sim.settings import SimSettings, SliderDrive
from umm_engine.sim.simulate import run_closed_loop

DATA = Path("/work/shared/data")
SHARED = [DATA / "rig-sample-nominal.csv", DATA / "rig-sample-b.csv"]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _table(n: int = 60) -> dict[str, np.ndarray]:
    """A plausible small record in SI units (radians), 100 Hz."""
    t = np.arange(n) * 0.01
    w = 2 * np.pi * 1.5
    return {
        "t": t,
        "tau_p1": 0.01 * np.sin(w * t),
        "tau_p2": -0.01 * np.sin(w * t),
        "p_s": 0.1 * np.sin(t),
        "p_mz": 1e-3 * np.sin(w * t),
        "alpha_m": 0.01 * np.cos(w * t),
        "beta_m": 3e-4 * np.sin(2 * w * t),
        "theta_p1": 0.05 * np.sin(w * t),
        "theta_p2": -0.05 * np.sin(w * t),
    }


def _write(path: Path, cols: dict[str, np.ndarray], edit=None, meta: dict | None = None) -> Path:
    names = list(cols)
    rows = [[f"{cols[c][i]:.10g}" for c in names] for i in range(len(cols["t"]))]
    if edit is not None:
        names, rows = edit(names, rows)
    path.write_text(",".join(names) + "\n" + "".join(",".join(r) + "\n" for r in rows))
    if meta is not None:
        sidecar_path(path).write_text(json.dumps(meta))
    return path


@pytest.mark.parametrize("path", SHARED, ids=lambda p: p.stem)
def test_shared_rig_files_load(path: Path) -> None:
    before = _digest(path)
    m = load_measurement(path)
    assert _digest(path) == before
    assert m.n == 2000 and m.Ts == pytest.approx(0.01, rel=1e-9) and m.duration == pytest.approx(19.99)
    assert m.slider_mode == "kinematic" and m.load_mass_kg == 1.343 and (m.p_mx, m.p_my) == (0.0, 0.0)
    assert m.gaps == ()
    assert m.output_channels == OUTPUT_CHANNELS
    assert m.input_channels == ("tau_p1", "tau_p2", "p_s")
    assert set(m.columns) == set(REQUIRED)
    assert np.array_equal(m.signal("theta_p1"), m.outputs["theta_p1"])
    with pytest.raises(ValueError):
        m.columns["p_mz"][0] = 1.0  # read-only
    with pytest.raises(KeyError, match="allowed"):
        m.signal("f_s")


@pytest.fixture(scope="module")
def sim_run():
    sc = scenarios.build("paper-4.1")
    model = sc.nominal_model()
    ctrl = make_controller("open-loop", model, 0.0)
    return run_closed_loop(
        model, model, ctrl, sc.moves, sc.pulses, SimSettings(duration=2.0, slider=SliderDrive(mode="force"))
    )


def test_a_run_csv_written_by_the_simulator_is_a_measurement(tmp_path: Path, sim_run) -> None:
    path = tmp_path / "run.csv"
    path.write_text(sim_run.to_csv())
    m = load_measurement(path)  # no sidecar: kinematic
    assert m.slider_mode == "kinematic" and m.load_mass_kg is None
    assert list(m.columns) == list(CSV_COLUMNS) + list(EXTRA_COLUMNS)  # every column kept, in order
    assert np.allclose(m.signal("f_s"), sim_run.u[:, 2], rtol=1e-9)
    assert np.all(np.isnan(m.signal("v_s_cmd")))  # force-driven slider: NaN column kept as it is
    assert np.allclose(m.signal("dp_mz"), sim_run.x[:, 1], rtol=1e-9, atol=1e-15)
    sidecar_path(path).write_text(json.dumps({"slider_mode": "force", "load_mass_kg": 1.343, "notes": "sim"}))
    m = load_measurement(path)
    assert m.slider_mode == "force" and m.notes == "sim"
    assert m.output_channels == (*OUTPUT_CHANNELS, "p_s") and m.input_channels == ("tau_p1", "tau_p2", "f_s")
    assert load_measurement(path, slider_mode="kinematic").slider_mode == "kinematic"


def _drop(col):
    def edit(names, rows):
        j = names.index(col)
        return names[:j] + names[j + 1 :], [r[:j] + r[j + 1 :] for r in rows]

    return edit


def _cell(row, col, value):
    def edit(names, rows):
        rows[row][names.index(col)] = value
        return names, rows

    return edit


def _cells(first, count, col, value=""):
    def edit(names, rows):
        for i in range(first, first + count):
            rows[i][names.index(col)] = value
        return names, rows

    return edit


def _scale(col, factor):
    def edit(names, rows):
        j = names.index(col)
        for r in rows:
            r[j] = f"{float(r[j]) * factor:.10g}"
        return names, rows

    return edit


def _short_row(row):
    def edit(names, rows):
        rows[row] = rows[row][:-1]
        return names, rows

    return edit


# (id, edit, sidecar, fragments the message must contain)
BAD = [
    ("missing-column", _drop("beta_m"), None, ["missing column", "beta_m"]),
    ("non-numeric", _cell(7, "alpha_m", "0.0x1"), None, ["sample 7 (file line 9)", "'alpha_m'", "not a number"]),
    ("infinite", _cell(9, "p_mz", "inf"), None, ["sample 9 (file line 11)", "'p_mz'", "finite"]),
    ("time-repeats", _cell(12, "t", "0.11"), None, ["sample 12 (file line 14)", "'t'", "strictly increasing"]),
    ("time-missing", _cell(3, "t", ""), None, ["sample 3 (file line 5)", "'t'", "missing"]),
    ("irregular", _cell(20, "t", "0.2025"), None, ["sample 20 (file line 22)", "'t'", "uniform sampling"]),
    (
        "long-gap",
        _cells(30, MAX_GAP + 1, "theta_p1"),
        None,
        ["sample 30 (file line 32)", "'theta_p1'", f"{MAX_GAP + 1} missing values"],
    ),
    ("theta-degrees", _scale("theta_p2", 180 / math.pi * 3), None, ["'theta_p2'", "looks like degrees", "file line"]),
    ("alpha-degrees", _scale("alpha_m", 180 / math.pi), None, ["'alpha_m'", "looks like degrees", "file line"]),
    ("p_s-millimetres", _scale("p_s", 1000.0), None, ["'p_s'", "millimetres"]),
    ("short-row", _short_row(5), None, ["sample 5 (file line 7)", "8 cells", "9 columns"]),
    ("force-without-f_s", None, {"slider_mode": "force"}, ["missing column", "f_s", "force mode"]),
    ("bad-mode", None, {"slider_mode": "stepper"}, ["slider_mode", "stepper", "kinematic"]),
    ("bad-load", None, {"load_mass_kg": -1.0}, ["load_mass_kg", "-1.0"]),
]


@pytest.mark.parametrize(("edit", "meta", "fragments"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_files_are_refused_naming_row_and_column(tmp_path: Path, edit, meta, fragments) -> None:
    path = _write(tmp_path / "bad.csv", _table(), edit, meta)
    digests = {p: _digest(p) for p in tmp_path.iterdir()}
    with pytest.raises(MeasurementError) as err:
        load_measurement(path)
    for fragment in fragments:
        assert fragment in str(err.value), (fragment, str(err.value))
    assert {p: _digest(p) for p in tmp_path.iterdir()} == digests  # nothing modified, nothing written


def test_degree_test_reports_the_row_of_the_largest_angle(tmp_path: Path) -> None:
    cols = _table()
    cols["theta_p1"] = cols["theta_p1"].copy()
    cols["theta_p1"][17] = 7.0  # beyond a full turn
    with pytest.raises(MeasurementError, match=r"sample 17 \(file line 19\), column 'theta_p1'"):
        load_measurement(_write(tmp_path / "deg.csv", cols))
    cols["theta_p1"][17] = 6.0  # within a turn, radians: accepted
    load_measurement(_write(tmp_path / "ok.csv", cols))


def test_short_gaps_are_bridged_and_reported(tmp_path: Path) -> None:
    cols = _table()
    cols["p_mz"] = np.linspace(0.0, 1e-3, 60)  # linear, so interpolation is exact
    edit_a = _cells(10, 3, "p_mz")
    edit_b = _cells(40, 1, "tau_p1", "NaN")
    edit_c = _cells(0, 2, "beta_m", "nan")
    edit_d = _cells(10, MAX_GAP, "theta_p2")

    def edit(names, rows):
        for e in (edit_a, edit_b, edit_c, edit_d):
            names, rows = e(names, rows)
        return names, rows

    path = _write(tmp_path / "gaps.csv", cols, edit)
    before = _digest(path)
    m = load_measurement(path)
    assert _digest(path) == before
    assert m.gaps == ((0, 2, "beta_m"), (10, 3, "p_mz"), (10, MAX_GAP, "theta_p2"), (40, 1, "tau_p1"))
    np.testing.assert_allclose(m.signal("p_mz"), cols["p_mz"], rtol=0, atol=1e-12)
    i = np.arange(9, 16)
    np.testing.assert_allclose(
        m.signal("theta_p2")[10:15], np.interp(np.arange(10, 15), [9, 15], cols["theta_p2"][[9, 15]]), atol=1e-12
    )
    assert m.signal("tau_p1")[40] == pytest.approx(0.5 * (cols["tau_p1"][39] + cols["tau_p1"][41]), abs=1e-12)
    assert m.signal("beta_m")[0] == m.signal("beta_m")[1] == pytest.approx(cols["beta_m"][2], abs=1e-13)  # edge
    assert np.all(np.isfinite(m.signal("theta_p2")[i]))


def test_unused_columns_are_kept_as_they_are(tmp_path: Path) -> None:
    cols = _table()

    def edit(names, rows):
        names = [*names, "label", "dp_mz"]
        for i, r in enumerate(rows):
            r.extend(["pick" if i % 2 else "place", "" if i < 20 else f"{i * 1e-3:.3g}"])
        return names, rows

    m = load_measurement(_write(tmp_path / "extra.csv", cols, edit))
    assert m.signal("label")[0] == "place" and m.signal("label")[1] == "pick"
    assert np.all(np.isnan(m.signal("dp_mz")[:20])) and m.signal("dp_mz")[20] == pytest.approx(0.02)
    assert m.gaps == ()  # unused columns are not bridged


def test_measurement_from_arrays_checks_the_same_and_copies(tmp_path: Path) -> None:
    cols = _table()
    m = measurement_from_arrays(cols["t"], cols, slider_mode="kinematic", load_mass_kg=0.7, notes="x")
    assert m.load_mass_kg == 0.7 and m.path is None and m.name == "<arrays>"
    cols["p_mz"][0] = 99.0
    assert m.signal("p_mz")[0] == 0.0
    bad = dict(cols, p_mz=np.sin(np.arange(60.0)) * 1e-3)
    bad["p_mz"][20:27] = np.nan
    with pytest.raises(MeasurementError, match=r"sample 20, column 'p_mz': 7 missing values"):
        measurement_from_arrays(cols["t"], bad)
    t = cols["t"].copy()
    t[5] = t[4]
    with pytest.raises(MeasurementError, match=r"sample 5, column 't'"):
        measurement_from_arrays(t, {k: v for k, v in cols.items() if k != "t"})
    with pytest.raises(MeasurementError, match="missing column"):
        measurement_from_arrays(cols["t"], {"tau_p1": cols["tau_p1"]})
    with pytest.raises(MeasurementError, match="slider_mode"):
        measurement_from_arrays(cols["t"], cols, slider_mode="velocity")


def test_save_and_reload_round_trip(tmp_path: Path) -> None:
    cols = _table()
    m = measurement_from_arrays(
        cols["t"],
        dict(cols, f_s=np.ones(60)),
        slider_mode="force",
        load_mass_kg=0.7,
        p_mx=-0.1,
        p_my=0.05,
        notes="round trip",
    )
    csv_path, side = save_measurement(m, tmp_path / "rt.csv")
    assert side.name == "rt.meta.json"
    with pytest.raises(FileExistsError):
        save_measurement(m, tmp_path / "rt.csv")
    back = load_measurement(csv_path)
    assert (back.slider_mode, back.load_mass_kg, back.p_mx, back.p_my, back.notes) == (
        "force",
        0.7,
        -0.1,
        0.05,
        "round trip",
    )
    for c in m.columns:
        np.testing.assert_allclose(back.signal(c), m.signal(c), rtol=1e-9, atol=1e-15)
    part = back.slice(10, 40)
    assert part.n == 30 and part.t[0] == pytest.approx(0.1) and part.slider_mode == "force"
