"""REST routes of the model lab (issue 4): datasets, compare / diagnose / fit as tasks, the ledger.

Mounted by the app under /api/v1; the service is `request.app.state.lab` (server.lab.LabService). Reading is
open, every POST and DELETE needs the token (and the lease when one is held). Refusals are
`{"detail": {"field": ..., "message": ...}}` with a 4xx status: 404 unknown id, 413 oversize upload,
422 bad input (the engine's reader names row and column), 409 wrong state, 429 task queue full.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from server.lab import MAX_UPLOAD_BYTES, LabError, LabService
from server.schemas import ErrorOut, Text
from server.security import require_write
from server.tasks import TaskRecord
from umm_engine.lab.catalog import CATALOG

_CSV_TYPES = ("text/csv", "text/plain", "application/csv", "application/octet-stream")
#: A catalog effect's name (GET /effects describes them); unknown names get a 422 listing the allowed ones.
EffectName = Literal[tuple(CATALOG)]  # type: ignore[valid-type]
_VERSION = Field(
    "base",
    min_length=1,
    max_length=64,
    description="model version to start from: 'base' (Table 1) or a ledger id such as 'v2'",
)


class GapOut(BaseModel):
    first_sample: int = Field(description="first bridged sample (0-based index)")
    length: int = Field(description="samples bridged by linear interpolation (at most 5)")
    column: str


class DatasetOut(BaseModel):
    """A stored measurement, as checked by the engine's reader."""

    id: str
    name: str = Field(description="label given at upload (default '<id>.csv')")
    created_at: str = Field(description="ISO 8601, UTC")
    sha256: str = Field(description="SHA-256 of the CSV bytes; the ledger keys evaluations by it")
    size_bytes: int
    n_samples: int
    duration_s: float = Field(description="last minus first time stamp, s")
    Ts: float = Field(description="sampling period (median step), s")
    t_start: float = Field(description="first time stamp, s")
    slider_mode: Literal["kinematic", "force"] = Field(description="kinematic: p_s imposed; force: f_s the input")
    load_mass_kg: float | None = Field(description="stated load on the slider, kg (null: the model's own)")
    p_mx: float | None = Field(description="in-plane platform position X, m")
    p_my: float | None = Field(description="in-plane platform position Y, m")
    notes: str
    channels: list[str] = Field(description="every column of the file")
    output_channels: list[str] = Field(description="channels the model predicts")
    input_channels: list[str] = Field(description="channels that drive the model")
    gaps: list[GapOut] = Field(description="short runs of missing values, bridged")


class CompareIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: Text = _VERSION
    horizon: int | None = Field(
        None,
        ge=1,
        le=1000,
        description="K-step-ahead prediction, samples (its cost grows "
        "with K x the record's length); null: free run from the initial state",
    )


class DiagnoseIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: Text = _VERSION
    candidates: list[EffectName] | None = Field(
        None, min_length=1, max_length=32, description="catalog effects to try (GET /effects); null: all"
    )


class FitIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    effects: list[EffectName] = Field(
        min_length=1, max_length=32, description="catalog effects to fit on top of the model (GET /effects)"
    )
    model: Text = _VERSION


class TaskOut(BaseModel):
    """A background lab task; poll GET /tasks/{id} until status is done, failed or cancelled."""

    id: str
    kind: Literal["compare", "diagnose", "fit"]
    dataset_id: str
    params: dict[str, Any] = Field(description="the request, model resolved to its version id")
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: float | None = Field(description="0..1, estimated; null before it starts")
    message: str = Field(description="latest progress message")
    created_at: str = Field(description="ISO 8601, UTC")
    started_at: str | None
    finished_at: str | None
    error: str | None = Field(description="why it failed (failed tasks)")
    has_result: bool


class TaskDetailOut(TaskOut):
    result: dict[str, Any] | None = Field(
        None,
        description="compare: the report (as `umm compare --json`) plus `series` (measured, model, residual "
        "per channel, <= 2000 points); diagnose: as `umm diagnose --json`; fit: as `umm fit --json` "
        "with the new ledger version",
    )


class TaskAccepted(BaseModel):
    task_id: str
    kind: str
    status: str
    status_url: str = Field(description="poll this for progress and the result")


class LedgerOut(BaseModel):
    """As `umm ledger --json`: versions (creation order) with their errors per dataset; history on one dataset."""

    versions: list[dict[str, Any]] = Field(
        description="id, parent, created, base_model, effects [{name, params, uncertainty}], notes, evaluations "
        "[{dataset_id, sha256, nrmse, fit_percent {channel: %}, channel_nrmse, metrics, created}]"
    )
    history: list[dict[str, Any]] = Field(
        description="with ?dataset: per version evaluated on it, {version, parent, effects, nrmse, fit_percent}"
    )


class EffectOut(BaseModel):
    name: str
    meaning: str
    kind: str
    signature: str = Field(description="the residual signature the effect leaves")
    visible_in: list[str] = Field(description="slider modes in which it can be seen")
    params: list[dict[str, Any]] = Field(description="name, unit, lower, upper, off, typical")


_ERRORS: dict[int | str, dict[str, Any]] = {s: {"model": ErrorOut} for s in (400, 401, 404, 409, 422, 429)}


def _lab(request: Request) -> LabService:
    return request.app.state.lab


def _http(exc: LabError) -> HTTPException:
    return HTTPException(exc.status, detail={"field": exc.field, "message": exc.message}, headers=exc.headers)


def _accepted(request: Request, response: Response, task: TaskRecord) -> TaskAccepted:
    url = request.url_for("lab_task", task_id=task.id).path
    response.headers["Location"] = url
    return TaskAccepted(task_id=task.id, kind=task.kind, status=task.status, status_url=url)


def make_lab_router() -> APIRouter:
    """The model-lab routes (mount with prefix /api/v1)."""
    router = APIRouter(tags=["model lab"], responses=_ERRORS)
    write = [Depends(require_write)]

    @router.post(
        "/datasets",
        status_code=201,
        response_model=DatasetOut,
        dependencies=write,
        responses={413: {"model": ErrorOut}, 415: {"model": ErrorOut}},
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": "the measurement CSV (header row, SI units; see the README's model lab section)",
                "content": {"text/csv": {"schema": {"type": "string"}}},
            }
        },
    )
    async def upload_dataset(
        request: Request,
        name: Annotated[str | None, Query(min_length=1, max_length=200, description="label")] = None,
        slider_mode: Annotated[
            Literal["kinematic", "force"] | None,
            Query(description="kinematic (default): p_s imposed; force: f_s is the input"),
        ] = None,
        load_mass_kg: Annotated[
            float | None, Query(ge=0, le=1000, allow_inf_nan=False, description="load on the slider, kg")
        ] = None,
        p_mx: Annotated[
            float | None, Query(ge=-10, le=10, allow_inf_nan=False, description="in-plane position X, m")
        ] = None,
        p_my: Annotated[
            float | None, Query(ge=-10, le=10, allow_inf_nan=False, description="in-plane position Y, m")
        ] = None,
        notes: Annotated[str | None, Query(max_length=2000, description="free text")] = None,
    ) -> DatasetOut:
        """Upload a measurement CSV (body, Content-Type text/csv); checked by the engine's reader, then stored."""
        ctype = request.headers.get("content-type", "text/csv").split(";")[0].strip().lower()
        if ctype not in _CSV_TYPES:
            raise HTTPException(
                415,
                detail={
                    "field": "Content-Type",
                    "message": f"Content-Type {ctype!r}: send the CSV as the body with one of {', '.join(_CSV_TYPES)}",
                },
            )
        declared = request.headers.get("content-length", "")
        too_big = HTTPException(
            413,
            detail={
                "field": "body",
                "message": f"the upload is larger than "
                f"{MAX_UPLOAD_BYTES} bytes ({MAX_UPLOAD_BYTES // 2**20} MiB), the limit",
            },
        )
        if declared.isdigit() and int(declared) > MAX_UPLOAD_BYTES:
            raise too_big
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > MAX_UPLOAD_BYTES:
                raise too_big
        meta = {"slider_mode": slider_mode, "load_mass_kg": load_mass_kg, "p_mx": p_mx, "p_my": p_my, "notes": notes}
        try:
            record = await run_in_threadpool(_lab(request).add_dataset, body, name, meta)
        except LabError as exc:
            raise _http(exc) from None
        return DatasetOut(**record)

    @router.get("/datasets", response_model=list[DatasetOut])
    def list_datasets(request: Request) -> list[DatasetOut]:
        """Every stored dataset, oldest first."""
        return [DatasetOut(**r) for r in _lab(request).datasets()]

    @router.get("/datasets/{dataset_id}", response_model=DatasetOut)
    def get_dataset(request: Request, dataset_id: str) -> DatasetOut:
        """One dataset."""
        try:
            return DatasetOut(**_lab(request).dataset(dataset_id))
        except LabError as exc:
            raise _http(exc) from None

    @router.get(
        "/datasets/{dataset_id}/data.csv",
        response_class=FileResponse,
        responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}}}},
    )
    def get_dataset_csv(request: Request, dataset_id: str) -> FileResponse:
        """The stored CSV, byte for byte as uploaded."""
        try:
            lab = _lab(request)
            return FileResponse(
                lab.dataset_file(dataset_id), media_type="text/csv", filename=lab.dataset(dataset_id)["name"]
            )
        except LabError as exc:
            raise _http(exc) from None

    @router.delete("/datasets/{dataset_id}", response_model=DatasetOut, dependencies=write)
    def delete_dataset(request: Request, dataset_id: str) -> DatasetOut:
        """Remove a dataset (its ledger evaluations stay); 409 while a task uses it."""
        try:
            return DatasetOut(**_lab(request).delete_dataset(dataset_id))
        except LabError as exc:
            raise _http(exc) from None

    @router.post("/datasets/{dataset_id}/compare", status_code=202, response_model=TaskAccepted, dependencies=write)
    def compare(
        request: Request, response: Response, dataset_id: str, body: Annotated[CompareIn | None, Body()] = None
    ) -> TaskAccepted:
        """Replay the measured inputs through a model version: fit % per channel, residual analysis, series."""
        body = body or CompareIn()
        try:
            return _accepted(request, response, _lab(request).compare(dataset_id, body.model, body.horizon))
        except LabError as exc:
            raise _http(exc) from None

    @router.post("/datasets/{dataset_id}/diagnose", status_code=202, response_model=TaskAccepted, dependencies=write)
    def diagnose(
        request: Request, response: Response, dataset_id: str, body: Annotated[DiagnoseIn | None, Body()] = None
    ) -> TaskAccepted:
        """Fit every candidate effect, rank them on held-out data and say which one is missing."""
        body = body or DiagnoseIn()
        try:
            return _accepted(request, response, _lab(request).diagnose(dataset_id, body.model, body.candidates))
        except LabError as exc:
            raise _http(exc) from None

    @router.post("/datasets/{dataset_id}/fit", status_code=202, response_model=TaskAccepted, dependencies=write)
    def fit(request: Request, response: Response, dataset_id: str, body: FitIn) -> TaskAccepted:
        """Fit effects on top of a model version; the result is a new ledger version (as `umm fit`)."""
        try:
            return _accepted(request, response, _lab(request).fit(dataset_id, body.effects, body.model))
        except LabError as exc:
            raise _http(exc) from None

    @router.get("/tasks", response_model=list[TaskOut])
    def list_tasks(request: Request) -> list[TaskOut]:
        """Every lab task (without results), in creation order."""
        return [TaskOut(**t.as_dict()) for t in _lab(request).tasks()]

    @router.get("/tasks/{task_id}", response_model=TaskDetailOut, name="lab_task")
    def get_task(request: Request, task_id: str) -> Response:
        """Status, progress and message of a task; its result once done."""
        lab = _lab(request)
        try:
            task = lab.task(task_id)
            result = lab.task_result(task_id) if task.has_result else None
        except LabError as exc:
            raise _http(exc) from None
        # The result is already JSON (written by the worker): spliced in, never parsed in the server's process.
        head = TaskOut(**task.as_dict()).model_dump_json().encode()
        return Response(head[:-1] + b',"result":' + (result or b"null") + b"}", media_type="application/json")

    @router.delete("/tasks/{task_id}", response_model=TaskOut, dependencies=write)
    def cancel_task(request: Request, task_id: str) -> TaskOut:
        """Cancel a queued or running task (a running one's worker is stopped); 409 if it has finished."""
        try:
            return TaskOut(**_lab(request).cancel_task(task_id).as_dict())
        except LabError as exc:
            raise _http(exc) from None

    @router.get("/ledger", response_model=LedgerOut)
    def ledger(
        request: Request,
        dataset: Annotated[
            str | None,
            Query(max_length=64, description="dataset id: also give how the error on it fell, version by version"),
        ] = None,
    ) -> LedgerOut:
        """The model versions with their evaluations, in creation order (as `umm ledger --json`)."""
        try:
            return LedgerOut(**_lab(request).ledger(dataset))
        except LabError as exc:
            raise _http(exc) from None

    @router.get("/effects", response_model=list[EffectOut])
    def effects(request: Request) -> list[EffectOut]:
        """The effect catalog that diagnose and fit draw on: meaning, parameters with units and bounds."""
        return [EffectOut(**e) for e in _lab(request).effects()]

    return router
