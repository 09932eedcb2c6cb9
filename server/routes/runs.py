"""Run routes: the recorded runs (one per job), their metrics and their samples as CSV."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from server.routes.deps import READ_ERRORS, require_read, service
from server.schemas import RunOut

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
