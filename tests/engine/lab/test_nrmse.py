"""The headline error (umm_engine/lab/nrmse.py): one definition for the replay, the compare report and the ledger;
a channel without an NRMSE is named, not folded into a NaN mean and not dropped silently."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from umm_engine.lab.catalog import LabModel
from umm_engine.lab.compare import measurement_report
from umm_engine.lab.ledger import Ledger
from umm_engine.lab.measurement import load_measurement, measurement_from_arrays
from umm_engine.lab.nrmse import fit_percent, mean_nrmse, nrmse
from umm_engine.lab.replay import replay

DATA = Path("/work/shared/data")


def test_nrmse_is_undefined_for_a_constant_measurement() -> None:
    y = np.array([0.0, 1.0, 2.0, 1.0])
    assert nrmse(y, y) == 0.0 and fit_percent(y, y) == 100.0
    assert nrmse(y, y + 0.1) == pytest.approx(0.2 / math.sqrt(2.0))
    assert math.isnan(nrmse(np.ones(4), np.zeros(4))) and math.isnan(fit_percent(np.ones(4), np.ones(4)))


def test_the_mean_is_over_the_channels_that_have_one_and_names_the_others() -> None:
    head = mean_nrmse({"p_mz": 0.1, "beta_m": math.nan, "theta_p1": 0.3})
    assert head.value == pytest.approx(0.2)
    assert head.channels == ("p_mz", "theta_p1") and head.skipped == ("beta_m",)
    none = mean_nrmse({"beta_m": math.nan})
    assert math.isnan(none.value) and none.channels == () and none.skipped == ("beta_m",)


def test_replay_compare_report_and_ledger_give_the_same_headline(tmp_path: Path) -> None:
    """A rig record with one channel held constant: replay, report and ledger agree on a finite mean and skip it."""
    rec = load_measurement(DATA / "rig-sample-nominal.csv").slice(0, 600)
    cols = {k: np.array(v) for k, v in rec.columns.items()}
    cols["beta_m"] = np.zeros(rec.n)  # a sensor that did not move: no NRMSE for it
    meas = measurement_from_arrays(
        rec.t, cols, slider_mode=rec.slider_mode, load_mass_kg=rec.load_mass_kg, p_mx=rec.p_mx, p_my=rec.p_my
    )
    rep = replay(meas, LabModel.for_measurement(meas))
    report = measurement_report(meas, rep.outputs)
    head = rep.mean_nrmse(meas)
    assert head.skipped == report.skipped_channels == ("beta_m",)
    assert math.isfinite(rep.nrmse(meas))
    assert rep.nrmse(meas) == pytest.approx(report.mean_nrmse, rel=1e-12)
    finite = [nrmse(meas.columns[c], rep.outputs[c]) for c in meas.output_channels if c != "beta_m"]
    assert report.mean_nrmse == pytest.approx(np.mean(finite), rel=1e-12)
    assert report.as_dict()["skipped_channels"] == ["beta_m"]
    assert "not in the mean (constant measurement, no NRMSE): beta_m" in report.summary()
    data = tmp_path / "d.csv"
    data.write_text("t\n0\n")
    ev = Ledger(tmp_path / "l.sqlite").evaluate("base", data, report)
    assert ev.nrmse == pytest.approx(report.mean_nrmse, rel=1e-12)
    assert ev.metrics["skipped_channels"] == ["beta_m"]
