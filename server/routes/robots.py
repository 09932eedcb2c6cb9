"""Robot routes: the robots this service drives, each at a glance (state, job, alarm, lease, loop health)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from server.routes.deps import READ_ERRORS, fleet, require_read, robot_path
from server.schemas import RobotOut

router = APIRouter(dependencies=[Depends(require_read)], responses=READ_ERRORS, tags=["robots"])


@router.get("/robots", response_model=list[RobotOut], summary="The robots this service drives, each at a glance")
async def get_robots(request: Request) -> list[dict]:
    return fleet(request).overview()


@router.get("/robots/{robot}", response_model=RobotOut, summary="One robot at a glance")
async def get_robot(request: Request, robot: str = Depends(robot_path)) -> dict:
    f = fleet(request)
    return f.summary(f.member(robot))
