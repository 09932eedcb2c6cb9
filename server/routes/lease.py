"""Lease routes: who holds the control lease, taking, renewing and releasing it (the token only, no lease)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from server.routes.deps import READ_ERRORS, WRITE_ERRORS, require_read, security
from server.schemas import LeaseIn, LeaseOut, LeaseStateOut, ReleasedOut, RenewIn
from server.security import require_token

router = APIRouter(dependencies=[Depends(require_read)], responses=READ_ERRORS, tags=["lease"])
_token = [Depends(require_token)]


@router.get("/lease", response_model=LeaseStateOut, summary="Who holds the control lease (null: nobody)")
async def get_lease(request: Request) -> dict:
    lease = security(request).current()
    return {"lease": None if lease is None else {"holder": lease.holder, "expires_at": lease.expires_at}}


@router.post(
    "/lease",
    status_code=201,
    response_model=LeaseOut,
    dependencies=_token,
    summary="Take the control lease",
    responses=WRITE_ERRORS,
)
async def post_lease(request: Request, body: LeaseIn) -> dict:
    return security(request).acquire(body.holder, body.ttl_s).as_dict()


@router.post(
    "/lease/{lease_id}/renew",
    response_model=LeaseOut,
    dependencies=_token,
    summary="Extend the lease",
    responses=WRITE_ERRORS,
)
async def renew_lease(request: Request, lease_id: str, body: RenewIn) -> dict:
    return security(request).renew(lease_id, body.ttl_s).as_dict()


@router.delete(
    "/lease/{lease_id}",
    response_model=ReleasedOut,
    dependencies=_token,
    summary="Release the lease",
    responses=WRITE_ERRORS,
)
async def release_lease(request: Request, lease_id: str) -> dict:
    security(request).release(lease_id)
    return {"released": lease_id}
