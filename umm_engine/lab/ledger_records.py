"""The model ledger's records and what callers may give for them: versions, effects, evaluations, datasets.

A version is self-contained: the base model description, the complete list of effects with their fitted
parameters and standard deviations (a version built on a parent repeats the parent's effects, possibly
refitted, and adds its own), the parent it was built on, when, notes, and its per-channel error (fit %, nrmse)
on every dataset it was evaluated on. The store (`umm_engine.lab.ledger`) keeps them; this module defines them
and checks and normalises what is to be recorded.

Datasets. A dataset is identified by its content: `DatasetKey(path, sha256)`, key text "ABS_PATH@SHA256[:12]".
Evaluations are stored per (version, content hash), so a dataset that is moved or renamed keeps its history and
an edited file counts as a new dataset. Wherever a dataset is expected, a `DatasetKey`, a path to an existing
file (hashed then) or a key text is accepted (`dataset_key`).

Metrics (what an evaluation records, `normalise_metrics`) are a mapping {"nrmse": mean, "channels": {channel:
{"fit_percent": %, "nrmse": -, ...}}} (`CompareReport.metrics()` gives exactly this; extra keys are kept), or
{"nrmse": mean, "fit_percent": {channel: %}} as in `umm diagnose --json`'s baseline. Per channel, fit % =
100 (1 - nrmse) supplies whichever is missing; the mean defaults to the mean over the channels with an nrmse
(the headline of `umm_engine.lab.nrmse`).
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from umm_engine.jsonable import jsonable

_HEX = re.compile(r"^[0-9a-f]{8,64}$")


class LedgerError(ValueError):
    """The ledger cannot do what was asked; the message names the file, version or dataset."""


@dataclass(frozen=True)
class DatasetKey:
    """A dataset: its file path (absolute) and the SHA-256 of its content (hex)."""

    path: str
    sha256: str

    @property
    def key(self) -> str:
        """ "ABS_PATH@SHA256[:12]"."""
        return f"{self.path}@{self.sha256[:12]}"

    def __str__(self) -> str:
        return self.key

    @classmethod
    def of(cls, path: str | Path) -> DatasetKey:
        """Hash the file at path (read in 1 MiB blocks, never modified)."""
        p = Path(path).resolve()
        h = hashlib.sha256()
        try:
            with p.open("rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise LedgerError(f"dataset {str(path)!r}: cannot read it ({exc.strerror})") from exc
        return cls(str(p), h.hexdigest())

    @classmethod
    def parse(cls, text: str) -> DatasetKey:
        """From key text "PATH@HASH" (HASH: at least 8 hex digits of the SHA-256)."""
        path, sep, digest = text.rpartition("@")
        if not sep or not path or not _HEX.match(digest.lower()):
            raise LedgerError(f"dataset {text!r}: not a file and not a dataset key 'PATH@SHA256'")
        return cls(path, digest.lower())


@dataclass(frozen=True)
class EffectRecord:
    """One effect of a version: catalog (or user) name, fitted parameters and their standard deviations.

    A discovered effect (`umm_engine.lab.terms.terms_effect`) also keeps its terms, [{"row", "expression"}] in
    parameter order (c0, c1, ...), so the version can be rebuilt from the ledger alone.
    """

    name: str
    params: dict[str, float]  #: parameter -> value, in the effect's units
    uncertainty: dict[str, float | None]  #: parameter -> standard deviation, same units (None: not estimable)
    terms: tuple[dict[str, str], ...] = ()  #: a discovered effect's terms (empty for catalog and user effects)

    def as_dict(self) -> dict[str, object]:
        doc: dict[str, object] = {"name": self.name, "params": dict(self.params), "uncertainty": dict(self.uncertainty)}
        if self.terms:
            doc["terms"] = [dict(t) for t in self.terms]
        return doc


@dataclass(frozen=True)
class Evaluation:
    """The error of one version on one dataset."""

    dataset: DatasetKey
    nrmse: float  #: mean over channels of ||y - y_hat|| / ||y - mean(y)||
    fit_percent: dict[str, float]  #: channel -> %, 100 (1 - nrmse)
    channel_nrmse: dict[str, float]  #: channel -> nrmse
    created: str  #: ISO 8601, UTC
    metrics: dict[str, object] = field(default_factory=dict)  #: everything recorded

    def as_dict(self) -> dict[str, object]:
        return {
            "dataset": self.dataset.key,
            "path": self.dataset.path,
            "sha256": self.dataset.sha256,
            "nrmse": self.nrmse,
            "fit_percent": dict(self.fit_percent),
            "channel_nrmse": dict(self.channel_nrmse),
            "created": self.created,
            "metrics": self.metrics,
        }


@dataclass(frozen=True)
class Version:
    """One model version of the ledger."""

    id: str  #: "base", "v1", "v2", ...
    parent: str | None  #: None for "base"
    created: str  #: ISO 8601, UTC
    base_model: dict[str, object]
    effects: tuple[EffectRecord, ...]
    notes: str = ""
    evaluations: tuple[Evaluation, ...] = ()
    robot: str | None = None  #: the robot whose data it was fitted on (None: not stated)

    @property
    def effect_names(self) -> list[str]:
        return [e.name for e in self.effects]

    @property
    def params(self) -> dict[str, dict[str, float]]:
        """effect -> parameter -> value."""
        return {e.name: dict(e.params) for e in self.effects}

    @property
    def uncertainties(self) -> dict[str, dict[str, float | None]]:
        """effect -> parameter -> standard deviation."""
        return {e.name: dict(e.uncertainty) for e in self.effects}

    def evaluation(self, dataset: DatasetKey | str | Path) -> Evaluation | None:
        """This version's evaluation on a dataset, or None."""
        key = dataset_key(dataset)
        return next((ev for ev in self.evaluations if same_dataset(ev.dataset, key)), None)

    def as_dict(self) -> dict[str, object]:
        return {
            "id": self.id,
            "parent": self.parent,
            "created": self.created,
            "base_model": self.base_model,
            "effects": [e.as_dict() for e in self.effects],
            "notes": self.notes,
            "robot": self.robot,
            "evaluations": [ev.as_dict() for ev in self.evaluations],
        }


@dataclass(frozen=True)
class HistoryEntry:
    """A version's error on one dataset, a point of "how the error fell"."""

    version: str
    parent: str | None
    created: str
    effects: tuple[str, ...]  #: effect names of the version
    nrmse: float  #: mean nrmse
    fit_percent: dict[str, float]  #: channel -> %
    channel_nrmse: dict[str, float]  #: channel -> nrmse

    def as_dict(self) -> dict[str, object]:
        return {
            "version": self.version,
            "parent": self.parent,
            "created": self.created,
            "effects": list(self.effects),
            "nrmse": self.nrmse,
            "fit_percent": dict(self.fit_percent),
            "channel_nrmse": dict(self.channel_nrmse),
        }


DatasetLike = DatasetKey | str | Path
Metrics = Mapping[str, object]


def plain(x: object) -> object:
    """`x` in JSON types, as the ledger stores it (`umm_engine.jsonable`); LedgerError for what has no JSON form."""
    try:
        return jsonable(x)
    except TypeError as exc:
        raise LedgerError(f"cannot record it in the ledger: {exc}") from None


def number(x: object) -> float:
    """A stored number back as a float (NaN for None: a value that was not finite)."""
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


def dataset_key(d: DatasetLike) -> DatasetKey:
    """The key of a dataset given as a key, an existing file (hashed) or key text."""
    if isinstance(d, DatasetKey):
        return d
    p = Path(d)
    if p.is_file():
        return DatasetKey.of(p)
    return DatasetKey.parse(str(d))


def same_dataset(a: DatasetKey, b: DatasetKey) -> bool:
    """Same content (a shortened hash matches its full form)."""
    n = min(len(a.sha256), len(b.sha256))
    return a.sha256[:n] == b.sha256[:n]


def check_robot(robot: object, field: str = "robot") -> str:
    """A robot id as the fleet names robots (hardware_bridge.protocol.check_robot_id's rule: 1-64 letters,
    digits, '-' or '_'); LedgerError naming the field and the value otherwise."""
    if not (isinstance(robot, str) and 0 < len(robot) <= 64 and all(c.isalnum() or c in "-_" for c in robot)):
        raise LedgerError(f"{field} = {robot!r}: a robot id is 1-64 letters, digits, '-' or '_'")
    return robot


def _finite(x: object, label: str) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise LedgerError(f"{label} = {x!r}: not a number") from None
    if not math.isfinite(v):
        raise LedgerError(f"{label} = {x!r}: not finite")
    return v


def effect_records(
    effects: Sequence[str | Mapping[str, object]],
    params: Mapping[str, Mapping[str, float]],
    uncertainties: Mapping[str, Mapping[str, float | None]],
) -> list[EffectRecord]:
    """Checked records of a version's effects (names or mappings), values from `params` / `uncertainties`.

    A mapping may carry "terms" ([{"row", "expression"}], one per parameter) for a discovered effect.
    """
    if isinstance(effects, str):
        effects = [effects]
    out: list[EffectRecord] = []
    for e in effects:
        if isinstance(e, str):
            name, p, u = e, params.get(e, {}), uncertainties.get(e, {})
        elif isinstance(e, Mapping) and isinstance(e.get("name"), str):
            name = str(e["name"])
            p = e.get("params", params.get(name, {}))  # type: ignore[assignment]
            u = e.get("uncertainty", uncertainties.get(name, {}))  # type: ignore[assignment]
        else:
            raise LedgerError(f"effect {e!r}: give a name or a mapping with 'name', 'params', 'uncertainty'")
        if name in (r.name for r in out):
            raise LedgerError(f"effect {name!r} appears twice in the version")
        vals = {str(k): _finite(v, f"{name}.{k}") for k, v in dict(p).items()}
        unknown = set(dict(u)) - set(vals)
        if unknown:
            raise LedgerError(f"uncertainty of {name}.{sorted(unknown)[0]} but {name} has parameters {sorted(vals)}")
        sds: dict[str, float | None] = {}
        for k, v in dict(u).items():
            sd = None if v is None or (isinstance(v, float) and not math.isfinite(v)) else _finite(v, f"sd {name}.{k}")
            if sd is not None and sd < 0:
                raise LedgerError(f"sd {name}.{k} = {sd!r}: a standard deviation is >= 0")
            sds[str(k)] = sd
        terms = _terms(e.get("terms", ()) if isinstance(e, Mapping) else (), name, len(vals))
        out.append(EffectRecord(name, vals, sds, terms))
    names = {r.name for r in out}
    for label, given in (("params", params), ("uncertainties", uncertainties)):
        extra = set(given) - names
        if extra:
            raise LedgerError(f"{label} for {sorted(extra)} but the version's effects are {sorted(names)}")
    return out


def _terms(given: object, name: str, n_params: int) -> tuple[dict[str, str], ...]:
    """A discovered effect's terms as plain {"row", "expression"} strings, one per parameter (checked shape only:
    `umm_engine.lab.terms` parses them when the version is rebuilt)."""
    if not given:
        return ()
    if not isinstance(given, Sequence) or isinstance(given, str):
        raise LedgerError(f"effect {name!r}: terms must be a list of {{'row', 'expression'}}")
    out = []
    for t in given:
        if not (isinstance(t, Mapping) and isinstance(t.get("row"), str) and isinstance(t.get("expression"), str)):
            raise LedgerError(f"effect {name!r}: term {t!r} is not a {{'row': str, 'expression': str}}")
        out.append({"row": t["row"], "expression": t["expression"]})
    if len(out) != n_params:
        raise LedgerError(f"effect {name!r}: {len(out)} terms for {n_params} parameters; give one term per parameter")
    return tuple(out)


def normalise_metrics(m: Metrics | object, dataset: object) -> dict[str, object]:
    """Normalise metrics to {"nrmse": mean, "channels": {ch: {"fit_percent", "nrmse", ...}}, ...}."""
    if hasattr(m, "metrics") and callable(m.metrics):  # a CompareReport
        m = m.metrics()
    if not isinstance(m, Mapping):
        raise LedgerError(f"metrics for {str(dataset)!r}: a mapping, got {type(m).__name__}")
    raw = plain(m)
    assert isinstance(raw, dict)
    chans: dict[str, dict[str, object]] = {}
    for k, c in dict(raw.get("channels") or {}).items():
        if not isinstance(c, dict):
            raise LedgerError(f"metrics for {str(dataset)!r}: channel {k!r} must map to {{fit_percent, nrmse}}")
        chans[k] = dict(c)
    for k, fit in dict(raw.pop("fit_percent", None) or {}).items():
        chans.setdefault(k, {})["fit_percent"] = fit
    for c in chans.values():
        fit, nr = c.get("fit_percent"), c.get("nrmse")
        if nr is None and isinstance(fit, int | float):
            c["nrmse"] = 1.0 - fit / 100.0
        elif fit is None and isinstance(nr, int | float):
            c["fit_percent"] = 100.0 * (1.0 - nr)
    mean = raw.get("nrmse")
    if not isinstance(mean, int | float):
        vals = [c["nrmse"] for c in chans.values() if isinstance(c.get("nrmse"), int | float)]
        if not vals:
            raise LedgerError(f"metrics for {str(dataset)!r}: need 'nrmse' or per-channel 'fit_percent'/'nrmse'")
        mean = sum(vals) / len(vals)  # type: ignore[arg-type]
    raw["nrmse"] = float(mean)
    raw["channels"] = chans
    return raw
