"""Status routes: the service at a glance, the latest sample, the signal names, health for probes, the alarm."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from server.routes.deps import READ_ERRORS, WRITE_ERRORS, lease_id, require_read, security, service
from server.schemas import AckOut, HealthOut, SignalsOut, StateOut, StatusOut
from server.security import require_write
from umm_engine.sim.run import SIGNALS

router = APIRouter(dependencies=[Depends(require_read)], responses=READ_ERRORS, tags=["status"])


@router.get("/status", response_model=StatusOut, summary="Backend, controller, job, loop health, lease holder")
async def status(request: Request) -> dict:
    out = service(request).status()
    lease = security(request).current()
    out["lease"] = None if lease is None else {"holder": lease.holder, "expires_at": lease.expires_at}
    out["console_url"] = getattr(request.app.state, "console_url", None)
    return out


@router.get("/state", response_model=StateOut, summary="Latest sample, keyed by the run CSV's signal names")
async def state(request: Request) -> dict:
    return service(request).state()


@router.get("/signals", response_model=SignalsOut, summary="Signal names and their order in telemetry and run CSVs")
async def signals() -> dict:
    return {"signals": list(SIGNALS)}


@router.get(
    "/health", response_model=HealthOut, summary="200 while the loop runs unalarmed, else 503 naming why (for probes)"
)
async def health(request: Request) -> dict:
    return service(request).health()


@router.post(
    "/alarm/ack",
    response_model=AckOut,
    dependencies=[Depends(require_write)],
    responses=WRITE_ERRORS,
    summary="Acknowledge the alarm once its cause is gone (409 while it is present); then jobs run again",
)
async def ack_alarm(request: Request) -> dict:
    return await run_in_threadpool(service(request).ack_alarm, lease_id(request))
