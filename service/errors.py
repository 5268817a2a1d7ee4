"""One mapping from the service's exceptions to what a client is told: an HTTP status, a gRPC code, a message.

Both front doors answer a failure through :func:`answer`: the FastAPI exception handlers
(:func:`service.api.app.create_app`) and the gRPC :class:`service.rpc.errors.ErrorInterceptor`. So an
unknown map is 404 over HTTP and NOT_FOUND over gRPC, a map version still training 409 and
FAILED_PRECONDITION, whichever door a client used. :data:`ERRORS` is the one table; a type missing
from it is an unexpected failure. The table is matched along the exception's class hierarchy (its
most specific listed class wins), never by class name.

What a client gets:

- **A client error** (the request names an unknown map, has bad parameters, is too large, ...): its
  status and the exception's message as one line (at most :data:`MAX_MESSAGE` characters, absolute
  paths cut down to their last part, so an echoed client string cannot overflow a gRPC header).
- **A server fault** (a damaged model file, the database unavailable or read-only, and every
  exception the table does not list): its status (500 / INTERNAL, or 503 / UNAVAILABLE for the
  database), a one-line message and an **error id**. The exception, its traceback and the paths in it
  go to the log (logger ``vprloc.errors``, at ERROR, the id in the message), so the id a client
  quotes finds the details; the client never sees a raw exception or a server path.

The lower layers raise their own exceptions and know nothing of this module; it sits above them
(beside the serving layer) and below the front doors, which import it.
"""
from __future__ import annotations

import logging
import re
import secrets
from dataclasses import dataclass

import grpc
from sqlalchemy import exc as sa_exc

from .auth import KeyStoreUnavailable
from .jobs.manage import JobActive, JobNotFound
from .logs import Throttle
from .ops.errors import Conflict, Forbidden, Invalid, NotFound, TooLarge
from .recordings.errors import ImageMessageTooLarge, RecordingError
from .serving.sessions import (
    LeaseLost,
    SessionBusy,
    SessionError,
    SessionNotFound,
    SessionNotYours,
    SessionStoreUnavailable,
    TooManySessions,
)
from .store.models_store import (
    InvalidParameters,
    InvalidUpload,
    MapNotFound,
    StoreError,
    VersionConflict,
    VersionNotFound,
    VersionNotReady,
)
from .vpr.artifacts import ModelFileError
from .vpr.poses import PosesError

log = logging.getLogger("vprloc.errors")
_tracebacks = Throttle(10.0)

#: Longest message a client gets (characters). gRPC sends it percent-encoded in a trailer, which
#: clients cap at 8 KB; 400 characters stay below that even when every one is a 4-byte character.
MAX_MESSAGE = 400
#: Metadata key (gRPC trailer) and HTTP header carrying the error id of a server fault.
ERROR_ID_KEY = "x-vprloc-error-id"

Code = grpc.StatusCode


class RequestRejected(Exception):
    """A request refused by a front door before anything happened; ``status`` is the HTTP status.

    The gRPC code follows from the status (:data:`GRPC_OF_HTTP`): 400 INVALID_ARGUMENT, 403
    PERMISSION_DENIED, 404 NOT_FOUND, 409 FAILED_PRECONDITION, 413 RESOURCE_EXHAUSTED.
    """

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Rule:
    """How one exception type is answered.

    ``message``: None shows the exception's own (one-lined, bounded, path-free) message; a string is
    shown instead of it. ``fault``: a server-side failure, logged with its traceback and answered
    with an error id. ``names``: the message holds names that look like absolute paths but are not
    (ROS topics, ``/camera/image``) and carries no path of ours (a recording's errors name the file
    only), so absolute-looking parts are kept.
    """

    http: int
    grpc: grpc.StatusCode
    fault: bool = False
    message: str | None = None
    names: bool = False


#: The one table: exception type -> how it is answered. Subclasses follow their listed parent
#: unless listed themselves.
ERRORS: dict[type[Exception], Rule] = {
    # the models store
    MapNotFound: Rule(404, Code.NOT_FOUND),
    VersionNotFound: Rule(404, Code.NOT_FOUND),
    VersionNotReady: Rule(409, Code.FAILED_PRECONDITION),
    VersionConflict: Rule(409, Code.FAILED_PRECONDITION),
    InvalidUpload: Rule(400, Code.INVALID_ARGUMENT),
    InvalidParameters: Rule(400, Code.INVALID_ARGUMENT),
    # server-side damage: a fixed message and an error id; the parser's text and the files' paths only in the log
    StoreError: Rule(500, Code.INTERNAL, fault=True,  # a damaged version (unreadable manifest, ...)
                     message="a stored map version cannot be read (damaged files on the server)"),
    ModelFileError: Rule(500, Code.INTERNAL, fault=True,  # a model file fails its checks
                         message="a model file of the map version failed its checks on the server"),
    # what a client sends: a recording (truncated, unknown topic, bad image message, ...), poses
    RecordingError: Rule(400, Code.INVALID_ARGUMENT, names=True),  # topics: /camera/image
    ImageMessageTooLarge: Rule(413, Code.RESOURCE_EXHAUSTED, names=True),  # as a too-large image upload
    PosesError: Rule(400, Code.INVALID_ARGUMENT),
    # robot sessions
    SessionNotFound: Rule(404, Code.NOT_FOUND),
    SessionNotYours: Rule(403, Code.PERMISSION_DENIED),  # another API key's robot
    TooManySessions: Rule(503, Code.RESOURCE_EXHAUSTED),
    # replicas: UNAVAILABLE, so a client moves on (or retries) and resumes from the shared store
    SessionBusy: Rule(503, Code.UNAVAILABLE),  # another replica holds the robot's lease
    LeaseLost: Rule(503, Code.UNAVAILABLE),  # another replica took the robot over
    SessionStoreUnavailable: Rule(503, Code.UNAVAILABLE, fault=True,
                                  message="the shared session store is unavailable; try again later"),
    SessionError: Rule(400, Code.INVALID_ARGUMENT),
    # jobs (deleting one that is queued or running, or one that does not exist)
    JobNotFound: Rule(404, Code.NOT_FOUND),
    JobActive: Rule(409, Code.FAILED_PRECONDITION),
    # the use cases' refusals (service.ops)
    NotFound: Rule(404, Code.NOT_FOUND),
    Forbidden: Rule(403, Code.PERMISSION_DENIED),
    Conflict: Rule(409, Code.FAILED_PRECONDITION),
    Invalid: Rule(400, Code.INVALID_ARGUMENT),
    TooLarge: Rule(413, Code.RESOURCE_EXHAUSTED),
    # the front doors' own refusals (status from the instance, see RequestRejected)
    RequestRejected: Rule(400, Code.INVALID_ARGUMENT),
    # the key check could not be done (the database hung or is down): logged, throttled, where it happened
    KeyStoreUnavailable: Rule(503, Code.UNAVAILABLE, fault=True,
                              message="the database is unavailable: API keys cannot be checked right now; "
                                      "try again later"),
    # the database: down, full or read-only
    sa_exc.OperationalError: Rule(503, Code.UNAVAILABLE, fault=True,
                                  message="the database is unavailable, full or read-only; try again later"),
    sa_exc.InternalError: Rule(503, Code.UNAVAILABLE, fault=True,
                               message="the database is unavailable, full or read-only; try again later"),
    sa_exc.TimeoutError: Rule(503, Code.UNAVAILABLE, fault=True,
                              message="the database is busy (no connection free); try again later"),
}

#: gRPC code of a :class:`RequestRejected` with this HTTP status.
GRPC_OF_HTTP: dict[int, grpc.StatusCode] = {
    400: Code.INVALID_ARGUMENT, 401: Code.UNAUTHENTICATED, 403: Code.PERMISSION_DENIED, 404: Code.NOT_FOUND,
    409: Code.FAILED_PRECONDITION, 413: Code.RESOURCE_EXHAUSTED, 429: Code.RESOURCE_EXHAUSTED,
    503: Code.UNAVAILABLE,
}

UNEXPECTED = Rule(500, Code.INTERNAL, fault=True, message="internal error")


@dataclass(frozen=True)
class Answer:
    """What a client is told about one failure."""

    http: int
    grpc: grpc.StatusCode
    message: str  # one line; for a fault it ends with "(error id ...)"
    error_id: str | None = None


def rule_for(exc: BaseException) -> Rule:
    """The table's rule for ``exc`` (its most specific listed class), or :data:`UNEXPECTED`."""
    if isinstance(exc, RequestRejected):
        return Rule(exc.status, GRPC_OF_HTTP.get(exc.status, Code.INVALID_ARGUMENT), fault=exc.status >= 500)
    for cls in type(exc).__mro__:
        rule = ERRORS.get(cls)
        if rule is not None:
            return rule
    return UNEXPECTED


def answer(exc: BaseException, where: str = "") -> Answer:
    """The answer to ``exc``; a fault is logged here, with its traceback, under a new error id.

    ``where`` names the call for the log (e.g. ``"GET /api/v1/maps"`` or a gRPC method).
    """
    rule = rule_for(exc)
    own = str(exc) or type(exc).__name__
    text = rule.message if rule.message is not None else bounded(own) if rule.names else public_text(own)
    if not rule.fault:
        log.debug("%s refused: %s", where or "request", text)
        return Answer(rule.http, rule.grpc, text)
    error_id = new_error_id()
    # every fault gets its line (the id finds it); its traceback at most once per interval per kind of
    # failure, so an outage or a flood of one failure does not write a traceback per request
    with_traceback = _tracebacks.allow(_fault_site(exc)) is not None
    log.error("%s failed (error id %s): %s: %s", where or "request", error_id, type(exc).__name__,
              " ".join(str(exc).split())[:2000],
              exc_info=(type(exc), exc, exc.__traceback__) if with_traceback else None)
    return Answer(rule.http, rule.grpc, bounded(f"{text} (error id {error_id})"), error_id)


def _fault_site(exc: BaseException) -> str:
    """The kind of a fault for the traceback throttle: its type and where it was raised."""
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    where = f"{tb.tb_frame.f_code.co_filename}:{tb.tb_lineno}" if tb is not None else ""
    return f"{type(exc).__qualname__}@{where}"


def new_error_id() -> str:
    """A random id of 12 hex digits, quoted by clients and found in the log."""
    return secrets.token_hex(6)


# An absolute path's folders: a "/" not inside a word or a URL, then one or more "name/" parts.
_ABS_DIRS = re.compile(r"(?<![\w.:/~-])/(?:[^\s/'\"`:;,()\[\]{}]+/)+")


def public_text(text: str) -> str:
    """``text`` as a client may see it: one line, absolute paths cut to their last part
    (``/srv/data/maps/m/v1/artifacts/hog.safetensors`` -> ``hog.safetensors``), bounded length."""
    return bounded(_ABS_DIRS.sub("", " ".join(str(text).split())))


def strip_paths(text: str) -> str:
    """``text`` with every absolute path cut to its last part, its lines kept (a log tail stays a log)."""
    return _ABS_DIRS.sub("", str(text))


def bounded(text: str, limit: int = MAX_MESSAGE) -> str:
    """``text`` on one line and at most ``limit`` characters (cut with "...")."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
