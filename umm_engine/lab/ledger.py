"""The persistent model ledger: model versions (base + effects + fitted values) and their errors, in SQLite.

Version "base" (alias "v0") is the bare Table 1 model, created on first use; later versions are "v1", "v2", ...
in creation order, never reused.

Storage: one SQLite file (standard library `sqlite3`), by default beside the data file
(`default_ledger_path`: DATA_DIR/umm-ledger.sqlite), chosen over a JSON file because
- every write is one transaction (`BEGIN IMMEDIATE` ... `COMMIT`), and SQLite's rollback journal makes
  it atomic and durable: an exception, a kill or a power cut mid-write leaves the previous content
  (the half-written transaction is rolled back on the next open), never a truncated file;
- two `umm fit` runs at once serialise on the database lock instead of one silently overwriting the
  other's version (write-temp-then-rename of a JSON file would lose an update without extra locking);
- it stays one small file any SQLite tool can read; the structured parts are JSON text columns.
The classic rollback journal (not WAL) is used so no -wal/-shm files linger beside the user's data.

Schema 2 keys versions by robot (`versions.robot`, NULL: not from a robot's run); a schema-1 file is migrated in
place on open (one transaction: the column is added, every version kept, robot NULL). The records (versions,
effects, evaluations, dataset keys) and the checks of what is recorded are `umm_engine.lab.ledger_records`.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import sqlite3
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from umm_engine.lab.ledger_records import (
    DatasetKey,
    DatasetLike,
    EffectRecord,
    Evaluation,
    HistoryEntry,
    LedgerError,
    Metrics,
    Version,
    check_robot,
    dataset_key,
    effect_records,
    normalise_metrics,
    number,
    plain,
)

LEDGER_FILENAME = "umm-ledger.sqlite"
BASE_ID = "base"
_FORMAT = "umm-ledger"
_SCHEMA_VERSION = 2

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS versions (
    seq INTEGER PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    parent TEXT REFERENCES versions(id),
    created TEXT NOT NULL,
    base_model TEXT NOT NULL,
    effects TEXT NOT NULL,
    notes TEXT NOT NULL DEFAULT '',
    robot TEXT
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

    def versions(self, robot: str | None = None) -> list[Version]:
        """All versions in creation order ("base" first); with `robot`, only those fitted on that robot's data."""
        with self._read() as con:
            if robot is None:
                rows = con.execute("SELECT id FROM versions ORDER BY seq")
            else:
                rows = con.execute("SELECT id FROM versions WHERE robot = ? ORDER BY seq", (check_robot(robot),))
            return [self._version(con, r[0]) for r in rows.fetchall()]

    def robots(self) -> list[str]:
        """The robots some version was fitted for, sorted."""
        with self._read() as con:
            return [r[0] for r in con.execute("SELECT DISTINCT robot FROM versions WHERE robot IS NOT NULL ORDER BY 1")]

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
        key = dataset_key(dataset)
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
        robot: str | None = None,
    ) -> Version:
        """Record a new version built on `parent` (None: "base") and return it.

        effects: the complete effect list of the new version, each a name (its values then come from
        params[name] and uncertainties[name]) or a mapping {"name", "params", "uncertainty"}.
        params / uncertainties: effect -> parameter -> value / standard deviation (effect units).
        evaluations: dataset -> metrics (see the module docstring). base_model: default the parent's.
        robot: the robot whose data it was fitted on (None: none stated), what `versions(robot)` selects by.
        The version and its evaluations are written in one transaction: all of it or nothing.
        """
        records = effect_records(effects, params or {}, uncertainties or {})
        evs = [(dataset_key(d), normalise_metrics(m, d)) for d, m in (evaluations or {}).items()]
        robot = None if robot is None else check_robot(robot)
        with self._write() as con:
            parent_id = self._resolve(con, parent if parent is not None else BASE_ID)
            seq = int(con.execute("SELECT MAX(seq) FROM versions").fetchone()[0]) + 1
            vid = f"v{seq}"
            if base_model is None:
                row = con.execute("SELECT base_model FROM versions WHERE id = ?", (parent_id,)).fetchone()
                base = json.loads(row[0])
            else:
                base = plain(dict(base_model))
            _insert_version(con, seq, vid, parent_id, _now(), base, [r.as_dict() for r in records], notes, robot)
            for key, m in evs:
                _insert_evaluation(con, vid, key, m)
            return self._version(con, vid)

    def evaluate(self, version_id: str, dataset: DatasetLike, metrics: Metrics | object) -> Evaluation:
        """Attach (or replace) a version's evaluation on a dataset; returns it."""
        key = dataset_key(dataset)
        m = normalise_metrics(metrics, dataset)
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
                _migrate(con)
                con.execute("INSERT OR IGNORE INTO meta VALUES ('format', ?)", (_FORMAT,))
                con.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(_SCHEMA_VERSION),))
                if con.execute("SELECT 1 FROM versions WHERE id = ?", (BASE_ID,)).fetchone() is None:
                    base = plain(self._base_model) if self._base_model is not None else default_base_model()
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
            "SELECT id, parent, created, base_model, effects, notes, robot FROM versions WHERE id = ?", (vid,)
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
                    number(m.get("nrmse")),
                    {k: number(c.get("fit_percent")) for k, c in chans.items()},
                    {k: number(c.get("nrmse")) for k, c in chans.items()},
                    created,
                    m,
                )
            )
        effects = tuple(
            EffectRecord(e["name"], dict(e["params"]), dict(e["uncertainty"]), tuple(e.get("terms", ())))
            for e in json.loads(row[4])
        )
        return Version(row[0], row[1], row[2], json.loads(row[3]), effects, row[5], tuple(evs), row[6])


# ------------------------------------------------------------------------------------------- helpers


def _migrate(con: sqlite3.Connection) -> None:
    """Bring an older schema up to this one inside the open transaction: schema 1 -> 2 adds versions.robot."""
    if "robot" not in {r[1] for r in con.execute("PRAGMA table_info(versions)")}:
        con.execute("ALTER TABLE versions ADD COLUMN robot TEXT")


def _insert_version(
    con: sqlite3.Connection,
    seq: int,
    vid: str,
    parent: str | None,
    created: str,
    base_model: object,
    effects: list[dict[str, object]],
    notes: str,
    robot: str | None = None,
) -> None:
    con.execute(
        "INSERT INTO versions (seq, id, parent, created, base_model, effects, notes, robot) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        (seq, vid, parent, created, _json(base_model), _json(effects), str(notes), robot),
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
    return json.dumps(plain(x), allow_nan=False)
