"""The one refusal of the service: the domain (service, lab, security) raises `ServiceError`, the app maps it to
HTTP in one exception handler (server/app.py), the console shows it; nobody raises FastAPI's HTTPException."""

from __future__ import annotations


class ServiceError(Exception):
    """A refused request: HTTP status, the field at fault, a message saying what is allowed, details for the body
    (e.g. the unstable points, the lease holder) and headers for the answer (e.g. Retry-After)."""

    def __init__(
        self, status: int, field: str | None, message: str, *, headers: dict[str, str] | None = None, **extra: object
    ) -> None:
        super().__init__(message)
        self.status, self.field, self.message, self.extra = status, field, message, extra
        self.headers = headers

    def body(self) -> dict[str, object]:
        """The JSON error body every refusal answers: `{"detail": {"field", "message", ...details}}`."""
        return {"detail": {"field": self.field, "message": self.message, **self.extra}}
