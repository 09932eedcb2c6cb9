"""One browser's claim on the rig: the token it entered and the control lease it holds (server.security).

The console unlocks a browser only while it holds *the* control lease, the same one REST clients take with
POST /lease: so REST and console operators exclude each other, and everyone sees who holds it. While the
browser stays connected the lease is renewed; closing the tab releases it; if it expires or is released
anyway (a stalled renewal, DELETE /lease/{id}), the browser locks again.
"""

from __future__ import annotations

import threading
import time

from pydantic import ValidationError

from server.errors import ServiceError
from server.schemas import LeaseIn
from server.security import Lease, Security

#: Lease lifetime the console asks for, and how long before its end it renews, s.
LEASE_TTL_S = 30.0
RENEW_MARGIN_S = 20.0


class Locked(Exception):
    """A command from a browser that does not hold the lease; the message says why."""


class OperatorSession:
    """Token + lease of one browser client (thread-safe: GUI callbacks and the console thread use it)."""

    def __init__(self, security: Security, ttl_s: float = LEASE_TTL_S, clock=time.time) -> None:
        self._sec = security
        self._ttl = ttl_s
        self._clock = clock
        self._lock = threading.Lock()
        self._token = ""
        self._lease: Lease | None = None

    def take(self, token: str, holder: str) -> Lease:
        """Check the token and acquire the lease under `holder`; ServiceError 401 / 409 / 422 as REST gives."""
        with self._lock:
            token = token.strip()
            if not self._sec.token_matches(token):
                raise ServiceError(
                    401, "token", "wrong token: enter the service token (UMM_TOKEN, or the file DATA_DIR/token)"
                )
            try:
                body = LeaseIn(holder=holder.strip() or "console", ttl_s=self._ttl)  # REST's bounds on the name
            except ValidationError as exc:
                raise ServiceError(422, "holder", f"your name: {exc.errors()[0]['msg']}") from None
            self._lease = self._sec.acquire(body.holder, body.ttl_s)
            self._token = token
            return self._lease

    def release(self) -> None:
        """Give the lease back (if still ours) and forget the token."""
        with self._lock:
            lease, self._lease, self._token = self._lease, None, ""
        if lease is not None and self._holds(lease):
            try:
                self._sec.release(lease.lease_id)
            except ServiceError:
                pass

    def rebind(self, security: Security) -> None:
        """Follow another robot's lease (the console switched robots): this browser's lease on the old one is
        released, so nobody holds a robot they no longer see."""
        self.release()
        with self._lock:
            self._sec = security

    def _holds(self, lease: Lease | None) -> bool:
        now = self._sec.current()
        return lease is not None and now is not None and now.lease_id == lease.lease_id

    @property
    def holding(self) -> bool:
        """True while the lease this browser took is the live one."""
        return self._holds(self._lease)

    @property
    def lease(self) -> Lease | None:
        return self._lease

    def keep_alive(self) -> bool:
        """Renew the lease when it nears its end; False (and the token forgotten) once it is lost."""
        with self._lock:
            lease = self._lease
            if lease is None:
                return False
            if not self._holds(lease):
                self._lease, self._token = None, ""
                return False
            if lease.expires_at - self._clock() < RENEW_MARGIN_S:
                try:
                    self._lease = self._sec.renew(lease.lease_id, self._ttl)
                except ServiceError:
                    self._lease, self._token = None, ""
                    return False
            return True

    def authorize(self) -> None:
        """Raise Locked unless this browser holds the lease; then the service's own check (token, lease)."""
        lease, token = self._lease, self._token
        if not self._holds(lease):
            raise Locked("locked: enter the token and take control first")
        assert lease is not None
        try:
            self._sec.check(token, lease.lease_id)
        except ServiceError as exc:
            raise Locked(exc.message) from None
