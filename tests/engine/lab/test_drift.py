"""Drift over a robot's versions (umm_engine/lab/drift.py): the weighted trend against independent least squares,
the Birge scaling, and the series built from ledger versions in time order. The physics test (synthetic rigs
whose stiffness slackens, fitted by `umm fit`) is tests/cli/test_lab_drift.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from umm_engine.lab.drift import drift, weighted_trend
from umm_engine.lab.ledger import Ledger
from umm_engine.lab.ledger_records import LedgerError, Version


def test_the_weighted_slope_and_its_sd_are_those_of_weighted_least_squares() -> None:
    rng = np.random.default_rng(3)
    x = np.arange(8.0)
    sd = rng.uniform(0.5e-3, 2e-3, x.size)
    y = 1.0 - 0.02 * x + rng.normal(0.0, sd)
    tr = weighted_trend(x, y, sd, "version")
    assert tr is not None and tr.weighted and tr.n == 8
    # numpy's weighted polyfit (weights 1/sd on the residual), covariance from the sds alone
    (b, a), cov = np.polyfit(x, y, 1, w=1.0 / sd, cov="unscaled")
    assert tr.slope == pytest.approx(b, rel=1e-12) and tr.intercept == pytest.approx(a, rel=1e-9)
    chi2 = float(np.sum(((y - a - b * x) / sd) ** 2))
    assert tr.chi2_red == pytest.approx(chi2 / 6, rel=1e-9)
    assert tr.sd == pytest.approx(math.sqrt(cov[0, 0] * max(1.0, chi2 / 6)), rel=1e-9)
    assert tr.significant and tr.slope < 0 and abs(tr.slope + 0.02) < 3 * tr.sd


def test_scatter_beyond_the_stated_sds_widens_the_slope_sd() -> None:
    x = np.arange(6.0)
    y = np.array([1.0, 1.01, 0.99, 1.012, 0.988, 1.0])  # scatter ~0.01, stated sds 0.001
    tr = weighted_trend(x, y, [1e-3] * 6, "version")
    assert tr is not None and tr.chi2_red is not None and tr.chi2_red > 10
    plain = math.sqrt(1e-6 / np.sum((x - x.mean()) ** 2))
    assert tr.sd == pytest.approx(plain * math.sqrt(tr.chi2_red), rel=1e-9)
    assert not tr.significant  # a noisy constant is no trend


def test_points_without_an_sd_fall_back_to_ordinary_least_squares_or_no_trend() -> None:
    tr = weighted_trend([0, 1, 2, 3], [2.0, 2.1, 2.2, 2.3], [None, None, float("nan"), 0.0], "day")
    assert tr is not None and not tr.weighted and tr.per == "day"
    assert tr.slope == pytest.approx(0.1) and tr.sd == pytest.approx(0.0, abs=1e-12) and tr.significant
    assert weighted_trend([0, 1], [1.0, 2.0], [None, None], "version") is None  # two bare points: no sd
    assert weighted_trend([5, 5, 5], [1.0, 2.0, 3.0], [0.1] * 3, "version") is None  # one x


def _version(vid: str, created: str, scale: float, sd: float | None, friction: float | None = None) -> dict:
    effects = [{"name": "stiffness_scale", "params": {"scale_z": scale}, "uncertainty": {"scale_z": sd}}]
    if friction is not None:
        effects.append({"name": "pendulum_coulomb_friction", "params": {"torque": friction}, "uncertainty": {}})
    return {"id": vid, "created": created, "effects": effects}


def test_drift_orders_versions_by_time_and_keeps_each_parameter_with_its_sd(tmp_path: Path) -> None:
    led = Ledger(tmp_path / "l.sqlite")
    for scale, fr in ((1.0, None), (0.95, 0.01), (0.90, 0.02)):
        led.add_version(
            None,
            [{"name": "stiffness_scale", "params": {"scale_z": scale}, "uncertainty": {"scale_z": 1e-3}}]
            + ([{"name": "pendulum_coulomb_friction", "params": {"torque": fr}, "uncertainty": {}}] if fr else []),
            robot="r1",
        )
    led.add_version(None, ["stiffness_scale"], {"stiffness_scale": {"scale_z": 7.0}}, robot="r2")
    series = drift(led.versions(robot="r1"))
    assert [s.label for s in series] == ["stiffness_scale.scale_z", "pendulum_coulomb_friction.torque"]
    z, fr = series
    assert [p.version for p in z.points] == ["v1", "v2", "v3"] and [p.x for p in z.points] == [0.0, 1.0, 2.0]
    assert [p.value for p in z.points] == [1.0, 0.95, 0.90] and all(p.sd == 1e-3 for p in z.points)
    assert z.unit == "-" and fr.unit == "N m"
    assert z.trend is not None and z.trend.slope == pytest.approx(-0.05) and z.trend.significant
    assert [p.x for p in fr.points] == [1.0, 2.0] and fr.trend is None  # two points, no sds
    doc = z.as_dict()
    assert doc["trend"]["significant"] is True and doc["points"][0]["sd"] == 1e-3


def test_drift_per_day_uses_the_creation_times() -> None:
    vs = [
        Version(d["id"], None, d["created"], {}, tuple(_records(d)), robot="r1")
        for d in (
            _version("v7", "2026-03-03T00:00:00+00:00", 0.90, 1e-3),  # listed first, created last
            _version("v2", "2026-03-01T00:00:00+00:00", 1.00, 1e-3),
            _version("v5", "2026-03-02T12:00:00+00:00", 0.94, 1e-3),
        )
    ]
    (s,) = drift(vs, per="day")
    assert [p.version for p in s.points] == ["v2", "v5", "v7"] and [p.x for p in s.points] == [0.0, 1.5, 2.0]
    assert s.trend is not None and s.trend.per == "day" and s.trend.slope < 0
    with pytest.raises(LedgerError, match="per = 'week'"):
        drift(vs, per="week")
    assert drift([]) == []


def _records(doc: dict):
    from umm_engine.lab.ledger_records import effect_records

    return effect_records(doc["effects"], {}, {})
