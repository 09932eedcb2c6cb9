"""The model lab as a service: stored datasets, the model ledger, and compare / diagnose / discover / fit as
background tasks.

Layout in the data dir: `datasets/<id>.csv` + `<id>.meta.json` (the engine's sidecar) + `<id>.record.json`
(what the API lists; written last, atomically, so it is the commit point of an upload; a dataset made from a
robot's recorded run also names its robot and run, which a fit records in the ledger), `umm-ledger.sqlite`
(umm_engine.lab.ledger: one transaction per write), `tasks/` (server.tasks). Every engine call runs in a worker
process (a light one checks uploads, another runs the tasks), never in the server's process; what the
tasks return mirrors the CLI's `--json` (umm_cli/lab.py), fit records its version in the ledger as `umm fit`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path

from server import lab_tasks
from server.errors import ServiceError
from server.files import atomic_write, json_bytes, now_iso, write_synced
from server.lab_tasks import META_FIELDS
from server.tasks import QueueFull, TaskRecord, TaskRunner, TaskStateError
from server.worker import WorkerError, WorkerProcess

MAX_UPLOAD_BYTES = 50 * 2**20
VALIDATE_TIMEOUT_S = 120.0
Progress = Callable[[float | None, str], None]


def _ledger_file(data_dir: Path) -> Path:
    """DATA_DIR/umm-ledger.sqlite, the name the CLI uses too (LEDGER_FILENAME); a ledger a server before 0.2 kept
    as DATA_DIR/ledger.sqlite is renamed to it once (README, Changelog), so no history is lost."""
    from umm_engine.lab.ledger import LEDGER_FILENAME

    path, old = data_dir / LEDGER_FILENAME, data_dir / "ledger.sqlite"
    if old.exists() and not path.exists():
        old.rename(path)
    return path


class LabService:
    """Datasets, ledger and lab tasks under one data dir; thread-safe, as HTTP handlers run in several threads."""

    def __init__(self, data_dir: Path, max_queued: int = 8) -> None:
        from umm_engine.lab.ledger import Ledger

        self.data_dir = Path(data_dir)
        self._ds_dir = self.data_dir / "datasets"
        self._ds_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._run_lock = threading.Lock()
        self._datasets = self._load_datasets()
        self._ledger = Ledger(_ledger_file(self.data_dir))
        self._validator = WorkerProcess("umm-lab-check", nice=5)
        self._tasks = TaskRunner(self.data_dir / "tasks", WorkerProcess("umm-lab-worker", nice=10), max_queued)

    def close(self) -> None:
        """Stop the workers (a running task is marked interrupted)."""
        self._tasks.close()
        self._validator.stop(polite=True)

    # ----------------------------------------------------------------------------------------- datasets
    def add_dataset(
        self, body: bytes | bytearray, name: str | None = None, meta: Mapping[str, object] | None = None
    ) -> dict:
        """Check an uploaded CSV with the engine's reader and store it; ServiceError (nothing stored) if refused."""
        if len(body) > MAX_UPLOAD_BYTES:
            raise ServiceError(413, "body", f"the upload has {len(body)} bytes; at most {MAX_UPLOAD_BYTES} allowed")
        if not body or body.isspace():
            raise ServiceError(422, "body", "the body is empty; send the measurement CSV (Content-Type: text/csv)")
        side = {k: v for k, v in dict(meta or {}).items() if k in META_FIELDS and v is not None}
        return self._store(bytes(body), name, side)

    def add_run_dataset(self, path: Path, robot: str, run: Mapping[str, object]) -> tuple[dict, bool]:
        """A robot's recorded run (its run CSV at `path`, its store record `run`) as a dataset, through the same
        check as an upload: (record, created). The same run again gives the dataset it became (idempotent)."""
        from umm_engine.lab.ledger_records import check_robot

        rid = str(run["id"])
        if run["status"] == "recording":
            raise ServiceError(409, "run_id", f"run {rid} is still recording; make it a dataset once it has ended")
        with self._run_lock:  # one conversion at a time: two requests for one run make one dataset
            done = next((r for r in self.datasets() if (r.get("robot"), r.get("run_id")) == (robot, rid)), None)
            if done is not None:
                return done, False
            size = path.stat().st_size if path.exists() else 0
            if size > MAX_UPLOAD_BYTES:
                raise ServiceError(
                    413, "run_id", f"run {rid}: its CSV has {size} bytes; a dataset holds at most {MAX_UPLOAD_BYTES}"
                )
            body = lab_tasks.complete_lines(path.read_bytes() if path.exists() else b"")
            if body.count(b"\n") < 2:
                raise ServiceError(
                    422, "run_id", f"run {rid} recorded no samples; there is nothing to make a dataset of"
                )
            extra = {
                "robot": check_robot(robot),
                "run_id": rid,
                "controller": run.get("controller"),
                "run_status": run["status"],
                "run_started_at": _iso(run.get("created_at")),
                "run_finished_at": _iso(run.get("finished_at")),
            }
            notes = f"run {rid} of robot {robot} ({run['status']})"
            record = self._store(body, f"{robot}-{rid}.csv", {"robot": robot, "run_id": rid, "notes": notes}, extra)
            return record, True

    def _store(self, body: bytes, name: str | None, side: dict, extra: Mapping[str, object] | None = None) -> dict:
        """Check a CSV (+ its sidecar fields `side`) in the light worker and store it as a dataset; `extra`: the
        record fields of a run's dataset (its CSV is read as a recorded run, `lab_tasks.load_run`)."""
        ds_id = f"d{uuid.uuid4().hex[:12]}"
        label = name or "the uploaded CSV"
        staging = self._ds_dir / f".staging-{ds_id}"
        staging.mkdir()
        try:
            csv_tmp = staging / "upload.csv"
            write_synced(csv_tmp, body)
            write_synced(staging / "upload.meta.json", json.dumps(side).encode())
            check = {"path": str(csv_tmp), "run": extra is not None}
            try:
                summary = self._validator.call(lab_tasks.run_validate, check, VALIDATE_TIMEOUT_S)
            except (WorkerError, TimeoutError) as exc:
                raise ServiceError(422, "body", f"{label}: could not be checked ({exc})") from None
            assert isinstance(summary, dict)
            if "refused" in summary:
                text = str(summary["message"]).replace(str(csv_tmp), label).replace("upload.meta.json", "query")
                raise ServiceError(422, "run_id" if extra else str(summary["refused"]), text)
            if extra is not None:  # the slider mode read from the run's columns goes in its sidecar
                side = {**side, "slider_mode": summary["slider_mode"]}
                write_synced(staging / "upload.meta.json", json.dumps(side).encode())
            record = {
                "id": ds_id,
                "name": name or f"{ds_id}.csv",
                "created_at": now_iso(),
                "sha256": hashlib.sha256(body).hexdigest(),
                "size_bytes": len(body),
                **summary,
                **(extra or {}),
            }
            os.replace(csv_tmp, self._ds_dir / f"{ds_id}.csv")
            os.replace(staging / "upload.meta.json", self._ds_dir / f"{ds_id}.meta.json")
            atomic_write(self._ds_dir / f"{ds_id}.record.json", json.dumps(record, allow_nan=False).encode())
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        with self._lock:
            self._datasets[ds_id] = record
        return dict(record)

    def datasets(self) -> list[dict]:
        """Every stored dataset, oldest first."""
        with self._lock:
            return sorted((dict(r) for r in self._datasets.values()), key=lambda r: r["created_at"])

    def dataset(self, dataset_id: str) -> dict:
        """One dataset record; ServiceError 404 if unknown."""
        with self._lock:
            record = self._datasets.get(dataset_id)
        if record is None:
            raise ServiceError(404, "dataset_id", f"no dataset {dataset_id!r}; GET /datasets lists them")
        return dict(record)

    def dataset_file(self, dataset_id: str) -> Path:
        """The stored CSV of a dataset."""
        return self._ds_dir / f"{self.dataset(dataset_id)['id']}.csv"

    def delete_dataset(self, dataset_id: str) -> dict:
        """Remove a dataset (its ledger evaluations stay); 409 while a task uses it."""
        record = self.dataset(dataset_id)
        busy = self._tasks.active_for(record["id"])
        if busy:
            raise ServiceError(
                409,
                "dataset_id",
                f"dataset {dataset_id} is in use by task(s) {busy}; wait for them or cancel them first",
            )
        with self._lock:
            self._datasets.pop(record["id"], None)
            (self._ds_dir / f"{record['id']}.record.json").unlink(missing_ok=True)
            for suffix in (".csv", ".meta.json"):
                (self._ds_dir / f"{record['id']}{suffix}").unlink(missing_ok=True)
        return record

    # -------------------------------------------------------------------------------------------- tasks
    def compare(self, dataset_id: str, model: str = "base", horizon: int | None = None) -> TaskRecord:
        """Queue a compare of the dataset against a model version (free run, or `horizon`-step prediction)."""
        record = self.dataset(dataset_id)
        if horizon is not None and not 1 <= horizon < record["n_samples"]:
            raise ServiceError(
                422,
                "horizon",
                f"horizon = {horizon}: allowed 1 .. {record['n_samples'] - 1} samples "
                "(the record's length), or null for a free run",
            )
        vid, effects = self._model(model)
        args = {**self._job_args(record, vid, effects), "horizon": horizon}
        return self._submit("compare", record, {"model": vid, "horizon": horizon}, lab_tasks.run_compare, args)

    def diagnose(self, dataset_id: str, model: str = "base", candidates: list[str] | None = None) -> TaskRecord:
        """Queue a diagnosis: which catalog effect (of `candidates`, default all) is missing from the model."""
        record = self.dataset(dataset_id)
        if candidates is not None:
            _check_effects(candidates, "candidates", record["slider_mode"])
        vid, effects = self._model(model)
        args = {**self._job_args(record, vid, effects), "candidates": candidates}
        return self._submit("diagnose", record, {"model": vid, "candidates": candidates}, lab_tasks.run_diagnose, args)

    def discover(self, dataset_id: str, model: str = "base") -> TaskRecord:
        """Queue a discovery: terms outside the catalog that explain what the model misses (as `umm discover`)."""
        record = self.dataset(dataset_id)
        vid, effects = self._model(model)
        return self._submit(
            "discover", record, {"model": vid}, lab_tasks.run_discover, self._job_args(record, vid, effects)
        )

    def fit(
        self, dataset_id: str, effects: list[str], model: str = "base", terms: list[str] | None = None
    ) -> TaskRecord:
        """Queue a fit of catalog `effects` and of `terms` ('ROW: EXPRESSION', one discovered effect) on top of a
        model; when done, the new version is in the ledger (as `umm fit --effect ... --term ...`)."""
        from umm_engine.errors import FieldError
        from umm_engine.lab.ledger_records import DatasetKey
        from umm_engine.lab.versions import check_visible, parse_terms

        record = self.dataset(dataset_id)
        _check_effects(effects, "effects", record["slider_mode"])
        terms = list(terms or [])
        try:
            parsed = parse_terms(terms, "terms")
            check_visible(parsed, record["slider_mode"], "terms")
        except FieldError as exc:
            raise ServiceError(422, exc.field, str(exc)) from None
        if not effects and not terms:
            raise ServiceError(422, "effects", "give what to fit: catalog effects, terms ('ROW: EXPRESSION'), or both")
        vid, active = self._model(model)
        args = {
            **self._job_args(record, vid, active),
            "fit": list(effects),
            "terms": [{"row": t.row, "expression": t.expression, "coefficient": t.coefficient} for t in parsed],
        }
        key = DatasetKey(str(self.dataset_file(record["id"]).resolve()), record["sha256"])
        what = ", ".join([*effects, *(f"{t.row}: {t.expression}" for t in parsed)])

        def finish(payload: object) -> bytes:
            assert isinstance(payload, dict)
            version = self._ledger.add_version(
                vid,
                payload["records"],
                evaluations={key: payload["after"]},
                notes=f"service fit on dataset {record['id']} ({record['name']}): {what}",
                robot=record.get("robot"),
            )
            self._ledger.evaluate(vid, key, payload["before"])
            doc = {
                "version": version.id,
                "parent": vid,
                "dataset": record["id"],
                "robot": version.robot,
                **{
                    k: payload[k]
                    for k in ("effects", "params", "uncertainty", "terms", "nrmse_before", "nrmse_after", "fit_percent")
                },
            }
            return json_bytes(doc)

        params = {"model": vid, "effects": list(effects), "terms": terms}
        return self._submit("fit", record, params, lab_tasks.run_fit, args, finish)

    def tasks(self) -> list[TaskRecord]:
        """Every lab task, in creation order."""
        return self._tasks.records()

    def task(self, task_id: str) -> TaskRecord:
        """One task; ServiceError 404 if unknown."""
        try:
            return self._tasks.get(task_id)
        except KeyError:
            raise ServiceError(404, "task_id", f"no task {task_id!r}; GET /tasks lists them") from None

    def task_result(self, task_id: str) -> bytes | None:
        """The result JSON of a finished task (None if it has none)."""
        return self._tasks.result_bytes(self.task(task_id).id)

    def cancel_task(self, task_id: str) -> TaskRecord:
        """Cancel a queued or running task (the worker is stopped); 409 if it has finished."""
        try:
            return self._tasks.cancel(self.task(task_id).id)
        except TaskStateError as exc:
            raise ServiceError(409, "task_id", str(exc)) from None

    # ------------------------------------------------------------------------------------------- ledger
    def ledger(self, dataset_id: str | None = None, robot: str | None = None) -> dict:
        """Versions with their evaluations in creation order, and with a dataset how its error fell (`umm ledger`);
        with a robot only its versions, and each fitted parameter's drift over them (`umm ledger --robot`)."""
        from umm_engine.lab.drift import drift
        from umm_engine.lab.ledger_records import DatasetKey

        record = self.dataset(dataset_id) if dataset_id is not None else None
        by_sha = {r["sha256"]: r["id"] for r in self.datasets()}
        versions = []
        chosen = self._ledger.versions(robot=robot)
        for v in chosen:
            doc = v.as_dict()
            for ev in doc["evaluations"]:
                ev["dataset_id"] = by_sha.get(ev["sha256"])
            versions.append(doc)
        history = []
        if record is not None:
            key = DatasetKey(str(self.dataset_file(record["id"]).resolve()), record["sha256"])
            history = [h.as_dict() for h in self._ledger.history(key)]
        out: dict = {"versions": versions, "history": history}  # non-finite floats: null on the wire (LedgerOut)
        if robot is not None:
            out["drift"] = {"per": "version", "series": [d.as_dict() for d in drift(chosen)]}
        return out

    @staticmethod
    def effects() -> list[dict]:
        """The effect catalog: name, meaning, parameters with units and bounds, where it is visible."""
        from umm_engine.lab.catalog import CATALOG

        return [spec.as_dict() for spec in CATALOG.values()]

    # ------------------------------------------------------------------------------------------ private
    def _load_datasets(self) -> dict[str, dict]:
        for stale in self._ds_dir.glob(".staging-*"):
            shutil.rmtree(stale, ignore_errors=True)
        for tmp in self._ds_dir.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        records = {}
        for path in self._ds_dir.glob("*.record.json"):
            try:
                record = json.loads(path.read_text())
                records[record["id"]] = record
            except (OSError, ValueError, KeyError, TypeError):
                continue
        for path in self._ds_dir.glob("*.csv"):  # stored but never committed (killed mid-upload): not a dataset
            if path.stem not in records:
                path.unlink(missing_ok=True)
                path.with_suffix(".meta.json").unlink(missing_ok=True)
        return records

    def _model(self, model: str) -> tuple[str, list[dict]]:
        """(version id, its effect records) of a ledger version; 422 naming the existing ones if none.

        Catalog and discovered effects (rebuilt from their terms) load; a user effect's code is the user's
        file, which the service does not run: 422.
        """
        from umm_engine.lab.catalog import CATALOG
        from umm_engine.lab.ledger_records import LedgerError

        try:
            version = self._ledger.get(model)
        except LedgerError:
            raise ServiceError(
                422,
                "model",
                f"model = {model!r}: no such version; allowed: "
                f"{', '.join(self._ledger.ids())} ('base' is the Table 1 model)",
            ) from None
        user = [e.name for e in version.effects if e.name not in CATALOG and not e.terms]
        if user:
            raise ServiceError(
                422,
                "model",
                f"model {version.id} uses user effects {user}, which the service cannot "
                "load (catalog effects and discovered terms only); use the CLI with --effects-module",
            )
        return version.id, [e.as_dict() for e in version.effects]

    def _job_args(self, record: dict, vid: str, effects: list[dict]) -> dict:
        return {
            "path": str(self.dataset_file(record["id"])),
            "dataset_id": record["id"],
            "model": vid,
            "effects": effects,
        }

    def _submit(
        self,
        kind: str,
        record: dict,
        params: dict,
        func: Callable,
        args: dict,
        finish: Callable[[object], bytes] | None = None,
    ) -> TaskRecord:
        try:
            return self._tasks.submit(kind, record["id"], params, func, args, finish)
        except QueueFull as exc:
            raise ServiceError(429, "tasks", str(exc), headers={"Retry-After": "10"}) from None


def _iso(epoch: object) -> str | None:
    """An epoch time of the store as ISO 8601 UTC (None stays None)."""
    import datetime as dt

    return None if epoch is None else dt.datetime.fromtimestamp(float(epoch), dt.UTC).isoformat(timespec="milliseconds")


def _check_effects(names: list[str], field: str, slider_mode: str) -> None:
    """422 naming the allowed effects if a name is unknown, repeated or invisible in the record's slider mode."""
    from umm_engine.lab.catalog import CATALOG

    for name in names:
        if name not in CATALOG:
            raise ServiceError(422, field, f"{field}: effect {name!r} is unknown; allowed: {', '.join(CATALOG)}")
        if not CATALOG[name].visible(slider_mode):
            raise ServiceError(
                422,
                field,
                f"{field}: effect {name!r} cannot show in a {slider_mode} record (it needs "
                f"slider_mode {' or '.join(CATALOG[name].visible_in)})",
            )
    if len(set(names)) != len(names):
        raise ServiceError(422, field, f"{field}: {names} names an effect twice; give each once")
