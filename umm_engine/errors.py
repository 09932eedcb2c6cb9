"""The engine's refusal of a bad input: a ValueError that names the field at fault, so callers (the service, the
CLI) can say which input was wrong without parsing the message."""

from __future__ import annotations


class FieldError(ValueError):
    """A bad value: `.field` names it ('Q', 'moves[0].p_s_target'); the message says the value and what is allowed."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
