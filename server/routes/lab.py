"""Model-lab routes (issue 4): datasets, compare / diagnose / discover / fit as tasks, the ledger, the effect catalog.

The service is `request.app.state.lab` (server.lab.LabService). Reading is open, every POST and DELETE needs the
token (and the lease when one is held). Refusals are `{"detail": {"field": ..., "message": ...}}` with a 4xx
status: 404 unknown id, 413 oversize upload, 415 not a CSV, 422 bad input (the engine's reader names row and
column), 409 wrong state, 429 task queue full (with Retry-After).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from server.errors import ServiceError
from server.lab import MAX_UPLOAD_BYTES
from server.lab_schemas import (
    CompareIn,
    DatasetOut,
    DiagnoseIn,
    DiscoverIn,
    EffectOut,
    FitIn,
    LedgerOut,
    TaskAccepted,
    TaskDetailOut,
    TaskOut,
)
from server.routes.deps import lab, require_read
from server.schemas import ErrorOut
from server.security import require_write
from server.tasks import TaskRecord

_CSV_TYPES = ("text/csv", "text/plain", "application/csv", "application/octet-stream")
_ERRORS: dict[int | str, dict[str, Any]] = {s: {"model": ErrorOut} for s in (400, 401, 404, 409, 422, 429)}

# reads are behind the token with --guard-reads, as every other resource (the lab's records are the rig's data)
router = APIRouter(tags=["model lab"], responses=_ERRORS, dependencies=[Depends(require_read)])
_write = [Depends(require_write)]


def _accepted(request: Request, response: Response, task: TaskRecord) -> TaskAccepted:
    url = request.url_for("lab_task", task_id=task.id).path
    response.headers["Location"] = url
    return TaskAccepted(task_id=task.id, kind=task.kind, status=task.status, status_url=url)


@router.post(
    "/datasets",
    status_code=201,
    response_model=DatasetOut,
    dependencies=_write,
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
        raise ServiceError(
            415,
            "Content-Type",
            f"Content-Type {ctype!r}: send the CSV as the body with one of {', '.join(_CSV_TYPES)}",
        )
    declared = request.headers.get("content-length", "")
    too_big = ServiceError(
        413,
        "body",
        f"the upload is larger than {MAX_UPLOAD_BYTES} bytes ({MAX_UPLOAD_BYTES // 2**20} MiB), the limit",
    )
    if declared.isdigit() and int(declared) > MAX_UPLOAD_BYTES:
        raise too_big
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_UPLOAD_BYTES:
            raise too_big
    meta = {"slider_mode": slider_mode, "load_mass_kg": load_mass_kg, "p_mx": p_mx, "p_my": p_my, "notes": notes}
    record = await run_in_threadpool(lab(request).add_dataset, body, name, meta)
    return DatasetOut(**record)


@router.get("/datasets", response_model=list[DatasetOut])
def list_datasets(request: Request) -> list[DatasetOut]:
    """Every stored dataset, oldest first."""
    return [DatasetOut(**r) for r in lab(request).datasets()]


@router.get("/datasets/{dataset_id}", response_model=DatasetOut)
def get_dataset(request: Request, dataset_id: str) -> DatasetOut:
    """One dataset."""
    return DatasetOut(**lab(request).dataset(dataset_id))


@router.get(
    "/datasets/{dataset_id}/data.csv",
    response_class=FileResponse,
    responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}}}},
)
def get_dataset_csv(request: Request, dataset_id: str) -> FileResponse:
    """The stored CSV, byte for byte as uploaded."""
    svc = lab(request)
    return FileResponse(svc.dataset_file(dataset_id), media_type="text/csv", filename=svc.dataset(dataset_id)["name"])


@router.delete("/datasets/{dataset_id}", response_model=DatasetOut, dependencies=_write)
def delete_dataset(request: Request, dataset_id: str) -> DatasetOut:
    """Remove a dataset (its ledger evaluations stay); 409 while a task uses it."""
    return DatasetOut(**lab(request).delete_dataset(dataset_id))


@router.post("/datasets/{dataset_id}/compare", status_code=202, response_model=TaskAccepted, dependencies=_write)
def compare(
    request: Request, response: Response, dataset_id: str, body: Annotated[CompareIn | None, Body()] = None
) -> TaskAccepted:
    """Replay the measured inputs through a model version: fit % per channel, residual analysis, series."""
    body = body or CompareIn()
    return _accepted(request, response, lab(request).compare(dataset_id, body.model, body.horizon))


@router.post("/datasets/{dataset_id}/diagnose", status_code=202, response_model=TaskAccepted, dependencies=_write)
def diagnose(
    request: Request, response: Response, dataset_id: str, body: Annotated[DiagnoseIn | None, Body()] = None
) -> TaskAccepted:
    """Fit every candidate effect, rank them on held-out data and say which one is missing."""
    body = body or DiagnoseIn()
    return _accepted(request, response, lab(request).diagnose(dataset_id, body.model, body.candidates))


@router.post("/datasets/{dataset_id}/discover", status_code=202, response_model=TaskAccepted, dependencies=_write)
def discover(
    request: Request, response: Response, dataset_id: str, body: Annotated[DiscoverIn | None, Body()] = None
) -> TaskAccepted:
    """Propose terms outside the catalog (sparse regression of the residual forces), judged on held-out data."""
    body = body or DiscoverIn()
    return _accepted(request, response, lab(request).discover(dataset_id, body.model))


@router.post("/datasets/{dataset_id}/fit", status_code=202, response_model=TaskAccepted, dependencies=_write)
def fit(request: Request, response: Response, dataset_id: str, body: FitIn) -> TaskAccepted:
    """Fit effects and/or terms on top of a model version; the result is a new ledger version (as `umm fit`)."""
    return _accepted(request, response, lab(request).fit(dataset_id, body.effects, body.model, body.terms))


@router.get("/tasks", response_model=list[TaskOut])
def list_tasks(request: Request) -> list[TaskOut]:
    """Every lab task (without results), in creation order."""
    return [TaskOut(**t.as_dict()) for t in lab(request).tasks()]


@router.get("/tasks/{task_id}", response_model=TaskDetailOut, name="lab_task")
def get_task(request: Request, task_id: str) -> Response:
    """Status, progress and message of a task; its result once done."""
    svc = lab(request)
    task = svc.task(task_id)
    result = svc.task_result(task_id) if task.has_result else None
    # The result is already JSON (written by the worker): spliced in, never parsed in the server's process.
    head = TaskOut(**task.as_dict()).model_dump_json().encode()
    return Response(head[:-1] + b',"result":' + (result or b"null") + b"}", media_type="application/json")


@router.delete("/tasks/{task_id}", response_model=TaskOut, dependencies=_write)
def cancel_task(request: Request, task_id: str) -> TaskOut:
    """Cancel a queued or running task (a running one's worker is stopped); 409 if it has finished."""
    return TaskOut(**lab(request).cancel_task(task_id).as_dict())


@router.get("/ledger", response_model=LedgerOut)
def ledger(
    request: Request,
    dataset: Annotated[
        str | None,
        Query(max_length=64, description="dataset id: also give how the error on it fell, version by version"),
    ] = None,
    robot: Annotated[
        str | None,
        Query(
            pattern=r"^[A-Za-z0-9_-]{1,64}$",
            description="only this robot's versions, with each fitted parameter's drift over them",
        ),
    ] = None,
) -> LedgerOut:
    """The model versions with their evaluations, in creation order (as `umm ledger --json`; with a robot as
    `umm ledger --robot R --json`)."""
    return LedgerOut(**lab(request).ledger(dataset, robot))


@router.get("/effects", response_model=list[EffectOut])
def effects(request: Request) -> list[EffectOut]:
    """The effect catalog that diagnose and fit draw on: meaning, parameters with units and bounds."""
    return [EffectOut(**e) for e in lab(request).effects()]
