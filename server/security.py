"""Who may change the rig: the bearer token and the single control lease (issue 4, "Security").

Reading is open; every state-changing request needs `Authorization: Bearer <token>`. The token comes from
the environment variable UMM_TOKEN, else from `<data dir>/token` (generated and printed on first start).
While an operator holds the control lease, state changes also need `X-UMM-Lease: <lease_id>`; anyone else
gets 409 naming the holder. With no lease held, the token alone suffices.
"""

from __future__ import annotations

import hmac
import os
import secrets
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request
from starlette.requests import HTTPConnection

from server.errors import ServiceError

TOKEN_ENV = "UMM_TOKEN"
TOKEN_FILE = "token"
LEASE_HEADER = "X-UMM-Lease"
#: How a change refused at apply time for another holder's lease begins (`Security.refusal`).
LEASE_REFUSAL = "the control lease is held by"
#: Lease lifetimes a client may ask for, s.
LEASE_TTL_MIN, LEASE_TTL_MAX, LEASE_TTL_DEFAULT = 1.0, 3600.0, 60.0


def load_token(data_dir: Path) -> tuple[str, bool]:
    """(token, generated): UMM_TOKEN if set, else the data dir's token file, created (mode 0600) if absent."""
    env = os.environ.get(TOKEN_ENV, "").strip()
    if env:
        return env, False
    path = data_dir / TOKEN_FILE
    if path.exists():
        token = path.read_text().strip()
        if token:
            return token, False
    token = secrets.token_urlsafe(24)
    data_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token, True


@dataclass(frozen=True)
class Lease:
    """The control lease: one holder at a time, until released or expired."""

    lease_id: str
    holder: str  #: free-text name the operator gave
    acquired_at: float  #: unix time, s
    expires_at: float  #: unix time, s

    def as_dict(self) -> dict[str, object]:
        return {
            "lease_id": self.lease_id,
            "holder": self.holder,
            "acquired_at": self.acquired_at,
            "expires_at": self.expires_at,
            "remaining_s": max(0.0, self.expires_at - time.time()),
        }


class Security:
    """Token check and lease bookkeeping (thread-safe: HTTP handlers run in several threads)."""

    def __init__(self, token: str, clock=time.time) -> None:
        self._token = token.encode()
        self._clock = clock
        self._lock = threading.Lock()
        self._lease: Lease | None = None

    # ----------------------------------------------------------------------------------- token
    def token_ok(self, request: HTTPConnection) -> bool:
        auth = request.headers.get("authorization", "")
        scheme, _, value = auth.partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), self._token)

    def token_matches(self, token: str) -> bool:
        """The token check for in-process callers (the console), which have no HTTP request."""
        return hmac.compare_digest(token.strip().encode(), self._token)

    def require_token(self, request: HTTPConnection) -> None:
        if not self.token_ok(request):
            raise ServiceError(
                401,
                "Authorization",
                "state changes need the header 'Authorization: Bearer <token>' "
                "(UMM_TOKEN, or the token file in the data dir)",
                headers={"WWW-Authenticate": "Bearer"},
            )

    # ----------------------------------------------------------------------------------- lease
    def current(self) -> Lease | None:
        with self._lock:
            return self._live()

    def _live(self) -> Lease | None:
        if self._lease is not None and self._lease.expires_at <= self._clock():
            self._lease = None
        return self._lease

    def refusal(self, lease_id: str | None) -> str | None:
        """Why a change made under `lease_id` may not be applied now (another holder's lease), else None.

        Lock-free (the engine loop calls it when it applies a change): one read of the immutable current lease.
        """
        lease = self._lease
        if lease is None or lease.expires_at <= self._clock():
            return None
        if lease_id is not None and hmac.compare_digest(lease_id.encode(), lease.lease_id.encode()):
            return None
        return f"{LEASE_REFUSAL} {lease.holder!r} now (taken after this request was accepted)"

    def _busy(self, lease: Lease) -> ServiceError:
        return ServiceError(
            409,
            LEASE_HEADER,
            f"the control lease is held by {lease.holder!r} until "
            f"{time.strftime('%H:%M:%S', time.localtime(lease.expires_at))}"
            f"; send its lease id in {LEASE_HEADER} or wait",
            holder=lease.holder,
            expires_at=lease.expires_at,
        )

    def acquire(self, holder: str, ttl_s: float) -> Lease:
        with self._lock:
            lease = self._live()
            if lease is not None:
                raise self._busy(lease)
            now = self._clock()
            self._lease = Lease(uuid.uuid4().hex, holder, now, now + ttl_s)
            return self._lease

    def _own(self, lease_id: str) -> Lease:
        lease = self._live()
        if lease is None:
            raise ServiceError(404, "lease_id", f"lease {lease_id!r} is not held (released or expired)")
        if not hmac.compare_digest(lease.lease_id.encode(), lease_id.encode()):
            raise self._busy(lease)
        return lease

    def renew(self, lease_id: str, ttl_s: float) -> Lease:
        with self._lock:
            lease = self._own(lease_id)
            self._lease = Lease(lease.lease_id, lease.holder, lease.acquired_at, self._clock() + ttl_s)
            return self._lease

    def release(self, lease_id: str) -> None:
        with self._lock:
            self._own(lease_id)
            self._lease = None

    def require_lease(self, request: Request) -> None:
        """A held lease must be named in X-UMM-Lease; no lease held: pass."""
        with self._lock:
            lease = self._live()
            if lease is None:
                return
            given = request.headers.get(LEASE_HEADER, "")
            if not hmac.compare_digest(given.encode(), lease.lease_id.encode()):
                raise self._busy(lease)

    def check(self, token: str, lease_id: str | None) -> None:
        """`require_write` for in-process callers (the console): 401 unless the token matches, then 409 if a
        lease is held under another id (no lease held: the token suffices)."""
        if not self.token_matches(token):
            raise ServiceError(
                401, "token", "state changes need the service token (UMM_TOKEN, or the token file in the data dir)"
            )
        with self._lock:
            lease = self._live()
            if lease is not None and not hmac.compare_digest((lease_id or "").encode(), lease.lease_id.encode()):
                raise self._busy(lease)


async def require_write(request: Request) -> None:
    """FastAPI dependency of every state-changing route: the token, then the lease of the path's robot (or of the
    only robot). A fleet's shared routes (the lab) need the token only: a lease gates one robot's motion."""
    fleet = request.app.state.fleet  # server.fleet.Fleet
    fleet.token.require_token(request)
    robot = request.path_params.get("robot")
    if robot is not None or fleet.single is not None:
        fleet.member(robot).security.require_lease(request)


async def require_token(request: Request) -> None:
    """FastAPI dependency of the lease routes themselves: the token only."""
    request.app.state.fleet.token.require_token(request)


def new_secret() -> str:
    """A fresh random token (for tests and first start)."""
    return secrets.token_urlsafe(24)
