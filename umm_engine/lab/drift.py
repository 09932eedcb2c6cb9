"""Drift: every fitted parameter over a robot's ledger versions, in time order, with a weighted trend.

A cable that slackens or a bearing that wears shows as a parameter moving from version to version (each version
fitted on a newer run of the robot). Each point is a version's fitted value with its standard deviation (the
ledger's, from the fit's Jacobian); the trend is the weighted least-squares line y = a + b x (weights 1/sd^2),
x the version's place in time order ("version") or its age in days ("day"). The slope's standard deviation is
the propagated one, scaled by sqrt(chi^2/dof) when the scatter exceeds the stated sds (the Birge ratio), so
sds that are too small do not make a trend look significant.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from umm_engine.lab.ledger_records import LedgerError, Version

PER = ("version", "day")
#: |slope| / sd above which a trend is called significant (3 sigma: a 0.3 % false alarm per parameter).
Z_SIGNIFICANT = 3.0


@dataclass(frozen=True)
class DriftPoint:
    """One version's value of one parameter."""

    version: str
    created: str  #: ISO 8601, UTC
    x: float  #: place in time order (0, 1, ...) or days since the robot's first version
    value: float
    sd: float | None  #: standard deviation (None: not estimable)

    def as_dict(self) -> dict[str, object]:
        return {"version": self.version, "created": self.created, "x": self.x, "value": self.value, "sd": self.sd}


@dataclass(frozen=True)
class Trend:
    """The weighted least-squares line through a parameter's points."""

    per: str  #: "version" or "day": the unit of x
    slope: float  #: parameter unit per version (or per day)
    sd: float  #: standard deviation of the slope (Birge-scaled)
    intercept: float  #: value at x = 0
    n: int  #: points used
    chi2_red: float | None  #: chi^2 / (n - 2) of the weighted fit (None: n = 2 or unweighted)
    weighted: bool  #: False: no point had a usable sd (ordinary least squares, sd from the scatter)

    @property
    def z(self) -> float:
        """|slope| in units of its standard deviation (inf for an exact line)."""
        return abs(self.slope) / self.sd if self.sd > 0 else (math.inf if self.slope != 0 else 0.0)

    @property
    def significant(self) -> bool:
        return self.z > Z_SIGNIFICANT

    def as_dict(self) -> dict[str, object]:
        return {
            "per": self.per,
            "slope": self.slope,
            "sd": self.sd,
            "intercept": self.intercept,
            "n": self.n,
            "chi2_red": self.chi2_red,
            "weighted": self.weighted,
            "z": self.z,
            "significant": self.significant,
        }


@dataclass(frozen=True)
class DriftSeries:
    """One fitted parameter (effect.param) over the versions that have it."""

    effect: str
    param: str
    unit: str
    points: tuple[DriftPoint, ...]
    trend: Trend | None  #: None with fewer than two points at distinct x

    @property
    def label(self) -> str:
        return f"{self.effect}.{self.param}"

    def as_dict(self) -> dict[str, object]:
        return {
            "effect": self.effect,
            "param": self.param,
            "unit": self.unit,
            "points": [p.as_dict() for p in self.points],
            "trend": None if self.trend is None else self.trend.as_dict(),
        }


def weighted_trend(x: Sequence[float], y: Sequence[float], sd: Sequence[float | None], per: str) -> Trend | None:
    """The line y = a + b x by weighted least squares (weights 1/sd^2 over the points with a positive finite sd;
    ordinary least squares when fewer than two have one); None if there are not two distinct x."""
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    s = np.array([v if v is not None and math.isfinite(v) and v > 0 else np.nan for v in sd], dtype=float)
    use = np.isfinite(s)
    weighted = bool(int(use.sum()) >= 2 and np.ptp(xs[use]) > 0)
    if not weighted:
        use = np.ones_like(xs, dtype=bool)
        if len(xs) < 3 or np.ptp(xs) == 0:  # an unweighted line needs a third point for its uncertainty
            return None
    xs, ys = xs[use], ys[use]
    w = 1.0 / s[use] ** 2 if weighted else np.ones_like(xs)
    xm = float(np.sum(w * xs) / np.sum(w))
    sxx = float(np.sum(w * (xs - xm) ** 2))
    slope = float(np.sum(w * (xs - xm) * ys) / sxx)
    intercept = float(np.sum(w * ys) / np.sum(w)) - slope * xm
    dof = len(xs) - 2
    chi2 = float(np.sum(w * (ys - intercept - slope * xs) ** 2))
    if weighted:
        chi2_red = chi2 / dof if dof > 0 else None
        var = 1.0 / sxx * max(1.0, chi2_red or 1.0)
    else:
        chi2_red, var = None, chi2 / dof / sxx
    return Trend(per, slope, math.sqrt(var), intercept, len(xs), chi2_red, weighted)


def _when(created: str, field: str) -> _dt.datetime:
    try:
        return _dt.datetime.fromisoformat(created)
    except ValueError:
        raise LedgerError(f"{field}: created = {created!r} is not an ISO 8601 time") from None


def drift(versions: Sequence[Version], per: str = "version") -> list[DriftSeries]:
    """Every fitted parameter of `versions` (a robot's, `Ledger.versions(robot)`) over them in time order, with
    its trend; series in order of first appearance (effect, then its parameters)."""
    if per not in PER:
        raise LedgerError(f"per = {per!r}: allowed {', '.join(PER)}")
    from umm_engine.lab.catalog import CATALOG

    ordered = sorted(versions, key=lambda v: _when(v.created, f"version {v.id}"))  # stable: ties keep seq order
    if not ordered:
        return []
    t0 = _when(ordered[0].created, "first version")
    points: dict[tuple[str, str], list[DriftPoint]] = {}
    for i, v in enumerate(ordered):
        x = float(i) if per == "version" else (_when(v.created, v.id) - t0).total_seconds() / 86400.0
        for e in v.effects:
            for name, value in e.params.items():
                points.setdefault((e.name, name), []).append(
                    DriftPoint(v.id, v.created, x, value, e.uncertainty.get(name))
                )
    out = []
    for (effect, name), pts in points.items():
        spec = CATALOG.get(effect)
        unit = next((p.unit for p in spec.params if p.name == name), "") if spec is not None else ""
        trend = weighted_trend([p.x for p in pts], [p.value for p in pts], [p.sd for p in pts], per)
        out.append(DriftSeries(effect, name, unit, tuple(pts), trend))
    return out
