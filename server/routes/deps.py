"""What every router shares: the service objects of the app, the read guard, the lease header, error responses."""

from __future__ import annotations

from fastapi import Request
from starlette.requests import HTTPConnection

from server.lab import LabService
from server.schemas import error_responses
from server.security import LEASE_HEADER, Security
from server.service import Service

#: What every live route may answer besides success (reads: 401 with --guard-reads, 404 for unknown ids).
READ_ERRORS = error_responses(400, 401, 404, 422, 503)
#: What state changes may answer besides success.
WRITE_ERRORS = error_responses(401, 409, 422, 429, 503)


def service(request: Request) -> Service:
    """The app's engine service."""
    return request.app.state.service


def lab(request: Request) -> LabService:
    """The app's model-lab service."""
    return request.app.state.lab


def security(request: Request) -> Security:
    """The app's token and lease keeper."""
    return request.app.state.security


def lease_id(request: Request) -> str | None:
    """The lease id the request came with; the loop checks it again when it applies the change."""
    return request.headers.get(LEASE_HEADER) or None


async def require_read(conn: HTTPConnection) -> None:
    """Reads are open unless the service was started with --guard-reads (HTTP and WebSocket alike)."""
    if conn.app.state.config.guard_reads:
        conn.app.state.security.require_token(conn)
