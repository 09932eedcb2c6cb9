"""Controller routes: the running controller and switching it, its tuning and retuning, disturbance pulses."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool

from server.routes.deps import READ_ERRORS, WRITE_ERRORS, lease_id, require_read, service
from server.schemas import ControllerIn, ControllerOut, DisturbanceIn, DisturbanceOut, TuneOut, TuningIn, TuningOut
from server.security import require_write

router = APIRouter(dependencies=[Depends(require_read)], responses=READ_ERRORS, tags=["controller"])
_write = [Depends(require_write)]


@router.get(
    "/controller", response_model=ControllerOut, summary="The running controller and its stability over the travel"
)
async def get_controller(request: Request) -> dict:
    return service(request).controller()


@router.put(
    "/controller",
    response_model=ControllerOut,
    dependencies=_write,
    summary="Switch controller/preset (checked, bumpless)",
    responses=WRITE_ERRORS,
)
async def put_controller(request: Request, body: ControllerIn) -> dict:
    return await run_in_threadpool(
        service(request).set_controller, body.name, body.preset, body.policy, lease_id(request), body.shaper
    )


@router.get("/tuning", response_model=TuningOut, summary="The running controller's tunable values")
async def get_tuning(request: Request) -> dict:
    return service(request).tuning()


@router.patch(
    "/tuning",
    response_model=TuneOut,
    dependencies=_write,
    responses=WRITE_ERRORS,
    summary="Retune: checked over the travel (stability and input headroom), 409 if refused",
)
async def patch_tuning(request: Request, body: TuningIn, dry_run: bool = Query(False)) -> dict:
    changes = body.model_dump(exclude_unset=True)
    return await run_in_threadpool(service(request).tune, changes, dry_run, lease_id(request))


@router.post(
    "/disturbance",
    response_model=DisturbanceOut,
    dependencies=_write,
    summary="Pendulum torque pulse (simulator only)",
    responses=WRITE_ERRORS,
)
async def disturbance(request: Request, body: DisturbanceIn) -> dict:
    return await run_in_threadpool(
        service(request).disturb, body.pendulum, body.torque, body.duration_s, lease_id(request)
    )
