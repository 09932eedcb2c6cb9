"""The persistent model ledger: model versions (base + effects + fitted values) and their errors.

A version is self-contained: the base model description, the complete list of effects with their
fitted parameters and standard deviations (a version built on a parent repeats the parent's effects,
possibly refitted, and adds its own), the parent it was built on, when, notes, and its per-channel
error (fit %, nrmse) on every dataset it was evaluated on. Version "base" (alias "v0") is the bare
Table 1 model, created on first use; later versions are "v1", "v2", ... in creation order, never reused.

Storage: one SQLite file (standard library `sqlite3`), by default beside the data file
(`default_ledger_path`: DATA_DIR/umm-ledger.sqlite), chosen over a JSON file because
- every write is one transaction (`BEGIN IMMEDIATE` ... `COMMIT`), and SQLite's rollback journal makes
  it atomic and durable: an exception, a kill or a power cut mid-write leaves the previous content
  (the half-written transaction is rolled back on the next open), never a truncated file;
- two `umm fit` runs at once serialise on the database lock instead of one silently overwriting the
  other's version (write-temp-then-rename of a JSON file would lose an update without extra locking);
- it stays one small file any SQLite tool can read; the structured parts are JSON text columns.
The classic rollback journal (not WAL) is used so no -wal/-shm files linger beside the user's data.

Datasets. A dataset is identified by its content: `DatasetKey(path, sha256)`, key text
"ABS_PATH@SHA256[:12]". Evaluations are stored per (version, content hash), so a dataset that is
moved or renamed keeps its history and an edited file counts as a new dataset. Wherever a dataset is
expected, a `DatasetKey`, a path to an existing file (hashed then) or a key text is accepted.

Metrics (what `evaluate` records) are a mapping {"nrmse": mean, "channels": {channel: {"fit_percent": %,
"nrmse": -, ...}}} (`CompareReport.metrics()` gives exactly this; extra keys are kept), or
{"nrmse": mean, "fit_percent": {channel: %}} as in `umm diagnose --json`'s baseline. Per channel,
fit % = 100 (1 - nrmse) supplies whichever is missing; the mean defaults to the mean channel nrmse.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import math
import re
import sqlite3
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

LEDGER_FILENAME = "umm-ledger.sqlite"
BASE_ID = "base"
_FORMAT = "umm-ledger"
_SCHEMA_VERSION = 1
_HEX = re.compile(r"^[0-9a-f]{8,64}$")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS versions (
    seq INTEGER PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    parent TEXT REFERENCES versions(id),
    created TEXT NOT NULL,
    base_model TEXT NOT NULL,
    effects TEXT NOT NULL,
    notes TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS evaluations (
    version TEXT NOT NULL REFERENCES versions(id),
    sha256 TEXT NOT NULL,
    path TEXT NOT NULL,
    created TEXT NOT NULL,
    metrics TEXT NOT NULL,
    PRIMARY KEY (version, sha256)
);
"""


class LedgerError(ValueError):
    """The ledger cannot do what was asked; the message names the file, version or dataset."""


def default_ledger_path(data_path: str | Path) -> Path:
    """Where the ledger of a data file lives by default: beside it, DATA_DIR/umm-ledger.sqlite."""
    return Path(data_path).resolve().parent / LEDGER_FILENAME


def default_base_model() -> dict[str, object]:
    """Description of version "base": the exact nonlinear model of eq 10 with the Table 1 values."""
    from umm_engine.model.params import table1

    return {
        "model": "exact nonlinear UMM, Qi, Khajepour & Melek 2019, eq 10",
        "parameters": "Table 1",
        "values": table1().flat(),
    }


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
    """One effect of a version: catalog (or user) name, fitted parameters and their standard deviations."""

    name: str
    params: dict[str, float]  #: parameter -> value, in the effect's units
    uncertainty: dict[str, float | None]  #: parameter -> standard deviation, same units (None: not estimable)

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "params": dict(self.params), "uncertainty": dict(self.uncertainty)}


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
        key = _dataset(dataset)
        return next((ev for ev in self.evaluations if _same(ev.dataset, key)), None)

    def as_dict(self) -> dict[str, object]:
        return {
            "id": self.id,
            "parent": self.parent,
            "created": self.created,
            "base_model": self.base_model,
            "effects": [e.as_dict() for e in self.effects],
            "notes": self.notes,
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


class Ledger:
    """A model ledger in one SQLite file; every public write is one atomic transaction.

    The file (and its directory) is created on first use, with version "base" described by
    `base_model` (default: `default_base_model()`). Each call opens and closes its own connection,
    so a Ledger holds no lock between calls and several processes may share the file.
    """

    def __init__(self, path: str | Path, base_model: Mapping[str, object] | None = None) -> None:
        self.path = Path(path)
        self._base_model = dict(base_model) if base_model is not None else None
        self._ready = False

    def __repr__(self) -> str:
        return f"Ledger({str(self.path)!r})"

    # ------------------------------------------------------------------------------------------ reads

    def get(self, version_id: str) -> Version:
        """The version with that id ("v0" means "base"); LedgerError listing the existing ids if none."""
        with self._read() as con:
            return self._version(con, self._resolve(con, version_id))

    def versions(self) -> list[Version]:
        """All versions, in creation order ("base" first)."""
        with self._read() as con:
            ids = [r[0] for r in con.execute("SELECT id FROM versions ORDER BY seq")]
            return [self._version(con, i) for i in ids]

    def ids(self) -> list[str]:
        """All version ids, in creation order."""
        with self._read() as con:
            return [r[0] for r in con.execute("SELECT id FROM versions ORDER BY seq")]

    def latest(self) -> Version:
        """The most recently created version."""
        return self.get(self.ids()[-1])

    def chain(self, version_id: str) -> list[Version]:
        """The version and its ancestors, "base" first."""
        with self._read() as con:
            vid: str | None = self._resolve(con, version_id)
            out: list[Version] = []
            while vid is not None:
                out.append(self._version(con, vid))
                vid = out[-1].parent
            return out[::-1]

    def history(self, dataset: DatasetLike, version: str | None = None) -> list[HistoryEntry]:
        """How the error on a dataset fell, version by version (creation order).

        Only versions evaluated on the dataset appear. With `version`, only that version's chain
        (base -> ... -> version) is followed, so a branch tried and abandoned does not show.
        """
        key = _dataset(dataset)
        versions = self.chain(version) if version is not None else self.versions()
        out = []
        for v in versions:
            ev = v.evaluation(key)
            if ev is not None:
                out.append(
                    HistoryEntry(
                        v.id,
                        v.parent,
                        v.created,
                        tuple(v.effect_names),
                        ev.nrmse,
                        dict(ev.fit_percent),
                        dict(ev.channel_nrmse),
                    )
                )
        return out

    # ----------------------------------------------------------------------------------------- writes

    def add_version(
        self,
        parent: str | None,
        effects: Sequence[str | Mapping[str, object]],
        params: Mapping[str, Mapping[str, float]] | None = None,
        uncertainties: Mapping[str, Mapping[str, float | None]] | None = None,
        evaluations: Mapping[DatasetLike, Metrics] | None = None,
        notes: str = "",
        base_model: Mapping[str, object] | None = None,
    ) -> Version:
        """Record a new version built on `parent` (None: "base") and return it.

        effects: the complete effect list of the new version, each a name (its values then come from
        params[name] and uncertainties[name]) or a mapping {"name", "params", "uncertainty"}.
        params / uncertainties: effect -> parameter -> value / standard deviation (effect units).
        evaluations: dataset -> metrics (see the module docstring). base_model: default the parent's.
        The version and its evaluations are written in one transaction: all of it or nothing.
        """
        records = _effect_records(effects, params or {}, uncertainties or {})
        evs = [(_dataset(d), _metrics(m, d)) for d, m in (evaluations or {}).items()]
        with self._write() as con:
            parent_id = self._resolve(con, parent if parent is not None else BASE_ID)
            seq = int(con.execute("SELECT MAX(seq) FROM versions").fetchone()[0]) + 1
            vid = f"v{seq}"
            if base_model is None:
                row = con.execute("SELECT base_model FROM versions WHERE id = ?", (parent_id,)).fetchone()
                base = json.loads(row[0])
            else:
                base = _plain(dict(base_model))
            _insert_version(con, seq, vid, parent_id, _now(), base, [r.as_dict() for r in records], notes)
            for key, m in evs:
                _insert_evaluation(con, vid, key, m)
            return self._version(con, vid)

    def evaluate(self, version_id: str, dataset: DatasetLike, metrics: Metrics | object) -> Evaluation:
        """Attach (or replace) a version's evaluation on a dataset; returns it."""
        key = _dataset(dataset)
        m = _metrics(metrics, dataset)
        with self._write() as con:
            vid = self._resolve(con, version_id)
            _insert_evaluation(con, vid, key, m)
            ev = self._version(con, vid).evaluation(key)
            assert ev is not None
            return ev

    def set_notes(self, version_id: str, notes: str) -> Version:
        """Replace a version's notes."""
        with self._write() as con:
            vid = self._resolve(con, version_id)
            con.execute("UPDATE versions SET notes = ? WHERE id = ?", (str(notes), vid))
            return self._version(con, vid)

    # ---------------------------------------------------------------------------------------- private

    @contextlib.contextmanager
    def _connection(self) -> Iterator[sqlite3.Connection]:
        if not self._ready:
            self._initialise()
        try:
            con = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        except sqlite3.Error as exc:
            raise LedgerError(f"ledger {str(self.path)!r}: cannot open it ({exc})") from exc
        try:
            con.execute("PRAGMA foreign_keys = ON")
            yield con
        except sqlite3.DatabaseError as exc:
            raise LedgerError(f"ledger {str(self.path)!r}: {exc}") from exc
        finally:
            con.close()

    @contextlib.contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        with self._connection() as con:
            con.execute("BEGIN")  # one consistent snapshot for the whole read
            try:
                yield con
            finally:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._connection() as con:
            con.execute("BEGIN IMMEDIATE")
            try:
                yield con
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")

    def _initialise(self) -> None:
        """Create the schema and version "base" if missing; refuse a file that is not a ledger."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            con = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        except (OSError, sqlite3.Error) as exc:
            raise LedgerError(f"ledger {str(self.path)!r}: cannot open or create it ({exc})") from exc
        try:
            con.execute("BEGIN IMMEDIATE")
            try:
                tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
                if tables and "meta" not in tables:
                    raise LedgerError(
                        f"ledger {str(self.path)!r}: an SQLite database but not a UMM model ledger "
                        f"(tables {sorted(tables)})"
                    )
                if "meta" in tables:
                    meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
                    if meta.get("format") != _FORMAT:
                        raise LedgerError(f"ledger {str(self.path)!r}: not a UMM model ledger")
                    if int(meta.get("schema_version", "0")) > _SCHEMA_VERSION:
                        raise LedgerError(
                            f"ledger {str(self.path)!r}: written by a newer umm (schema "
                            f"{meta['schema_version']}, this one reads {_SCHEMA_VERSION})"
                        )
                for statement in _SCHEMA.split(";"):
                    if statement.strip():
                        con.execute(statement)
                con.execute("INSERT OR IGNORE INTO meta VALUES ('format', ?)", (_FORMAT,))
                con.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(_SCHEMA_VERSION),))
                if con.execute("SELECT 1 FROM versions WHERE id = ?", (BASE_ID,)).fetchone() is None:
                    base = _plain(self._base_model) if self._base_model is not None else default_base_model()
                    _insert_version(con, 0, BASE_ID, None, _now(), base, [], "the bare Table 1 model")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")
        except sqlite3.DatabaseError as exc:
            raise LedgerError(f"ledger {str(self.path)!r}: not a UMM model ledger ({exc})") from exc
        finally:
            con.close()
        self._ready = True

    def _resolve(self, con: sqlite3.Connection, version_id: str) -> str:
        vid = BASE_ID if version_id in ("v0", "0") else str(version_id)
        if con.execute("SELECT 1 FROM versions WHERE id = ?", (vid,)).fetchone() is None:
            ids = [r[0] for r in con.execute("SELECT id FROM versions ORDER BY seq")]
            raise LedgerError(
                f"no model version {version_id!r} in ledger {str(self.path)!r}; existing versions: {', '.join(ids)}"
            )
        return vid

    def _version(self, con: sqlite3.Connection, vid: str) -> Version:
        row = con.execute(
            "SELECT id, parent, created, base_model, effects, notes FROM versions WHERE id = ?", (vid,)
        ).fetchone()
        evs = []
        for sha, path, created, metrics in con.execute(
            "SELECT sha256, path, created, metrics FROM evaluations WHERE version = ? ORDER BY created, path", (vid,)
        ):
            m = json.loads(metrics)
            chans = m.get("channels", {})
            evs.append(
                Evaluation(
                    DatasetKey(path, sha),
                    _num(m.get("nrmse")),
                    {k: _num(c.get("fit_percent")) for k, c in chans.items()},
                    {k: _num(c.get("nrmse")) for k, c in chans.items()},
                    created,
                    m,
                )
            )
        effects = tuple(EffectRecord(e["name"], dict(e["params"]), dict(e["uncertainty"])) for e in json.loads(row[4]))
        return Version(row[0], row[1], row[2], json.loads(row[3]), effects, row[5], tuple(evs))


# ------------------------------------------------------------------------------------------- helpers


def _insert_version(
    con: sqlite3.Connection,
    seq: int,
    vid: str,
    parent: str | None,
    created: str,
    base_model: object,
    effects: list[dict[str, object]],
    notes: str,
) -> None:
    con.execute(
        "INSERT INTO versions (seq, id, parent, created, base_model, effects, notes) VALUES (?, ?, ?, ?, ?, ?, ?)",
        (seq, vid, parent, created, _json(base_model), _json(effects), str(notes)),
    )


def _insert_evaluation(con: sqlite3.Connection, vid: str, key: DatasetKey, metrics: dict[str, object]) -> None:
    if len(key.sha256) != 64:  # a shortened key: find the full hash of an earlier evaluation
        row = con.execute("SELECT sha256 FROM evaluations WHERE sha256 LIKE ? LIMIT 1", (key.sha256 + "%",)).fetchone()
        if row is None:
            raise LedgerError(
                f"dataset {key.key!r}: give the file itself for a first evaluation "
                "(a shortened hash matches no dataset in the ledger)"
            )
        key = DatasetKey(key.path, row[0])
    con.execute(
        "INSERT OR REPLACE INTO evaluations (version, sha256, path, created, metrics) VALUES (?, ?, ?, ?, ?)",
        (vid, key.sha256, key.path, _now(), _json(metrics)),
    )


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _json(x: object) -> str:
    return json.dumps(_plain(x), allow_nan=False)


def _plain(x: object) -> object:
    """JSON types only: numpy scalars to float/int, non-finite floats to None, tuples to lists."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if hasattr(x, "tolist") and callable(x.tolist):  # numpy arrays and scalars
        return _plain(x.tolist())
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        return float(x) if math.isfinite(x) else None
    raise LedgerError(f"cannot record {x!r} ({type(x).__name__}) in the ledger")


def _num(x: object) -> float:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


def _dataset(d: DatasetLike) -> DatasetKey:
    if isinstance(d, DatasetKey):
        return d
    p = Path(d)
    if p.is_file():
        return DatasetKey.of(p)
    return DatasetKey.parse(str(d))


def _same(a: DatasetKey, b: DatasetKey) -> bool:
    n = min(len(a.sha256), len(b.sha256))
    return a.sha256[:n] == b.sha256[:n]


def _finite(x: object, label: str) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise LedgerError(f"{label} = {x!r}: not a number") from None
    if not math.isfinite(v):
        raise LedgerError(f"{label} = {x!r}: not finite")
    return v


def _effect_records(
    effects: Sequence[str | Mapping[str, object]],
    params: Mapping[str, Mapping[str, float]],
    uncertainties: Mapping[str, Mapping[str, float | None]],
) -> list[EffectRecord]:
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
        out.append(EffectRecord(name, vals, sds))
    names = {r.name for r in out}
    for label, given in (("params", params), ("uncertainties", uncertainties)):
        extra = set(given) - names
        if extra:
            raise LedgerError(f"{label} for {sorted(extra)} but the version's effects are {sorted(names)}")
    return out


def _metrics(m: Metrics | object, dataset: object) -> dict[str, object]:
    """Normalise metrics to {"nrmse": mean, "channels": {ch: {"fit_percent", "nrmse", ...}}, ...}."""
    if hasattr(m, "metrics") and callable(m.metrics):  # a CompareReport
        m = m.metrics()
    if not isinstance(m, Mapping):
        raise LedgerError(f"metrics for {str(dataset)!r}: a mapping, got {type(m).__name__}")
    raw = _plain(m)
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
