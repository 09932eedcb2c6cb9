"""Run routes: the recorded runs (one per job), their metrics and their samples as CSV; a run into the lab."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from server.lab_schemas import DatasetOut
from server.routes.deps import READ_ERRORS, WRITE_ERRORS, lab, require_read, service
from server.schemas import RunOut, error_responses
from server.security import require_write

router = APIRouter(dependencies=[Depends(require_read)], responses=READ_ERRORS, tags=["runs"])


@router.get("/runs", response_model=list[RunOut], summary="Recorded runs (one per job), newest first")
async def get_runs(
    request: Request, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9)
) -> list[dict]:
    return await run_in_threadpool(service(request).store.runs, limit, offset)


@router.get("/runs/{run_id}", response_model=RunOut, summary="One run with its metrics")
async def get_run(request: Request, run_id: str) -> dict:
    return await run_in_threadpool(service(request).run, run_id)


@router.get(
    "/runs/{run_id}/data.csv",
    summary="The run's samples (the engine's run CSV format)",
    response_class=FileResponse,
    responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}}}},
)
async def get_run_csv(request: Request, run_id: str) -> FileResponse:
    svc = service(request)
    svc.run(run_id)
    return FileResponse(svc.store.run_path(run_id), media_type="text/csv", filename=f"{run_id}.csv")


@router.post(
    "/runs/{run_id}/dataset",
    status_code=201,
    response_model=DatasetOut,
    dependencies=[Depends(require_write)],
    responses={
        200: {"model": DatasetOut, "description": "the run already is a dataset: that one"},
        **WRITE_ERRORS,
        **error_responses(404, 413),
    },
    summary="Make a recorded run a lab dataset (201; 200 if it already is one)",
)
async def post_run_dataset(request: Request, response: Response, run_id: str) -> DatasetOut:
    """The run's CSV becomes a dataset of the model lab, checked by the engine's reader as an upload is, with its
    robot, run id, controller and time span on the record; the same run again answers its dataset (200). 409 while
    the run records, 404 for an unknown run. Then compare, diagnose or fit it: /datasets/{id}/..."""
    svc = service(request)
    run = await run_in_threadpool(svc.run, run_id)
    record, created = await run_in_threadpool(lab(request).add_run_dataset, svc.store.run_path(run_id), svc.robot, run)
    response.status_code = 201 if created else 200
    response.headers["Location"] = request.url_for("get_dataset", dataset_id=record["id"]).path
    return DatasetOut(**record)
