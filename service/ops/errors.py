"""The refusals of the use cases (:mod:`service.ops`); :data:`service.errors.ERRORS` maps each one.

Each message is one line that says what holds the request back and, where there is one, what to do.
"""
from __future__ import annotations


class OpsError(Exception):
    """A use case refused its arguments or the state it found."""


class NotFound(OpsError, LookupError):
    """What the request names does not exist (404 / NOT_FOUND)."""


class Forbidden(OpsError, PermissionError):
    """The caller's key may not do this to that (403 / PERMISSION_DENIED)."""


class Conflict(OpsError):
    """The state forbids it now: already trained, already running, already finished (409 / FAILED_PRECONDITION)."""


class Invalid(OpsError, ValueError):
    """An argument is malformed or out of its bounds (400 / INVALID_ARGUMENT)."""


class TooLarge(Invalid):
    """An argument is larger than its limit (413 / RESOURCE_EXHAUSTED)."""
