"""Job routes: queue, list, read and cancel pick-and-place jobs, and the safe stop that ends them all."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool

from server.routes.deps import READ_ERRORS, WRITE_ERRORS, lease_id, require_read, service
from server.schemas import JobIn, JobOut, StopOut
from server.security import require_write
from server.service import LOOP_WAIT_S

router = APIRouter(dependencies=[Depends(require_read)], responses=READ_ERRORS, tags=["jobs"])
_write = [Depends(require_write)]


@router.post(
    "/jobs",
    status_code=201,
    response_model=JobOut,
    response_model_exclude_unset=True,
    dependencies=_write,
    summary="Queue a pick-and-place job",
    responses=WRITE_ERRORS,
)
async def post_job(request: Request, job: JobIn) -> dict:
    moves = [m.model_dump() for m in job.moves]
    return await run_in_threadpool(service(request).submit_job, moves, job.name, lease_id(request))


@router.get("/jobs", response_model=list[JobOut], response_model_exclude_unset=True, summary="Jobs, newest first")
async def get_jobs(
    request: Request, limit: int = Query(100, ge=1, le=1000), offset: int = Query(0, ge=0, le=10**9)
) -> list[dict]:
    svc = service(request)

    def listing() -> list[dict]:
        jobs = svc.store.jobs(limit, offset)
        return [svc.job(j["id"]) if j["status"] in ("queued", "running") else j for j in jobs]

    return await run_in_threadpool(listing)


@router.get(
    "/jobs/{job_id}",
    response_model=JobOut,
    response_model_exclude_unset=True,
    summary="One job with its per-move metrics",
)
async def get_job(request: Request, job_id: str) -> dict:
    return await run_in_threadpool(service(request).job, job_id)


@router.delete(
    "/jobs/{job_id}",
    response_model=JobOut,
    response_model_exclude_unset=True,
    dependencies=_write,
    summary="Cancel a queued or running job",
    responses=WRITE_ERRORS,
)
async def delete_job(request: Request, job_id: str) -> dict:
    return await run_in_threadpool(service(request).cancel_job, job_id)


@router.post(
    "/stop",
    response_model=StopOut,
    response_model_exclude_unset=True,
    dependencies=_write,
    responses=WRITE_ERRORS,
    summary="Safe stop: cancel jobs, hold the slider, pendulums to equilibrium",
)
async def stop(request: Request) -> dict:
    # Not in the thread pool: pending retunes may fill it, and a stop must never wait behind them.
    svc = service(request)
    cmd = svc.stop_command()
    deadline = asyncio.get_running_loop().time() + LOOP_WAIT_S
    while not cmd.done.is_set() and asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.002)
    return svc.stopped(cmd)
