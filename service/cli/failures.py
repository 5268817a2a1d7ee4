"""How a failure ends a command: one line ``vprloc: error: ...`` and an exit status.

Exit status 2 (:data:`EXIT_USAGE`) for a usage error (bad arguments, a missing folder, an unreadable
image, an unknown method), 1 (:data:`EXIT_RUNTIME`) for a runtime one (a refusal, an unreachable
server or database, a failed job), 130 for Ctrl-C.

The service's own exceptions are classified by :data:`service.errors.ERRORS`, the table both servers
answer with: one it lists as a client error of status 400, 413 or 422 is a usage error, any other
listed one a runtime error, and the line is the exception's own message (this is the operator's
machine: paths stay). What a server answered is classified by its status the same way (an HTTP
status, or gRPC INVALID_ARGUMENT), with a hint for the failures a setup causes (no key, TLS on one
side only). A database failure names ``vprloc migrate`` when the schema is missing or behind. An
exception nothing classifies is a bug: one line naming the file its traceback went to.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from .parsing import EXIT_USAGE

#: Exit status of an expected failure that is not a usage error.
EXIT_RUNTIME = 1
#: HTTP statuses that say the request itself was wrong (413: the input is too large).
USAGE_STATUSES = (400, 413, 422)
KEY_HINT = "give an API key with --key KEY or VPRLOC_API_KEY"
MIGRATE_HINT = "run `vprloc migrate` with the same --database-url (or --data-dir)"


class CLIError(Exception):
    """A usage error (bad arguments, a missing input file): printed as one line, exit status 2."""


class RuntimeFailure(Exception):
    """An expected failure that is not a usage error (a refused delete, a failed job): one line, exit 1."""


def exit_status(http_status: int) -> int:
    return EXIT_USAGE if http_status in USAGE_STATUSES else EXIT_RUNTIME


def failure(exc: Exception) -> tuple[str, int] | None:
    """(one line, exit status) for a failure a user can meet, None for a bug."""
    if isinstance(exc, CLIError):
        return str(exc), EXIT_USAGE
    if isinstance(exc, RuntimeFailure):
        return str(exc), EXIT_RUNTIME
    answered = _server_answer(exc)
    if answered is not None:
        return answered
    from sqlalchemy import exc as sa_exc

    from ..db.engine import SchemaTooNew

    if isinstance(exc, sa_exc.DBAPIError):
        return _database_error(exc), EXIT_RUNTIME
    if isinstance(exc, SchemaTooNew):
        return str(exc), EXIT_RUNTIME
    from .. import errors

    rule = errors.rule_for(exc)
    if rule is not errors.UNEXPECTED:
        return str(exc), exit_status(rule.http)
    # what the user named on this machine: a bad value or file, or the machine's side (a full disk)
    if isinstance(exc, (ValueError, FileNotFoundError, NotADirectoryError, PermissionError, FileExistsError)):
        return str(exc), EXIT_USAGE
    if isinstance(exc, OSError):
        return str(exc), EXIT_RUNTIME
    return None


def _server_answer(exc: Exception) -> tuple[str, int] | None:
    """A server's refusal (gRPC status, HTTP error) or a server out of reach."""
    import grpc

    if isinstance(exc, grpc.RpcError) and hasattr(exc, "code"):
        code = exc.code()
        text = f"{code.name}: {exc.details()}"
        if code == grpc.StatusCode.UNAUTHENTICATED:
            text += f" ({KEY_HINT})"
        elif code == grpc.StatusCode.UNAVAILABLE:
            text += f" ({_grpc_unavailable_hint(exc.details() or '')})"
        return text, EXIT_USAGE if code == grpc.StatusCode.INVALID_ARGUMENT else EXIT_RUNTIME
    from ..http_client import ApiError

    if isinstance(exc, ApiError):
        return str(exc) + (f" ({KEY_HINT})" if exc.status == 401 else ""), exit_status(exc.status)
    import httpx

    if isinstance(exc, httpx.TransportError):  # unreachable, refused, or a TLS handshake that failed
        where = f" {exc.request.url.scheme}://{exc.request.url.netloc.decode()}" if _has_request(exc) else ""
        text = f"cannot talk to the HTTP API{where}: {str(exc) or type(exc).__name__}"
        return text + _http_transport_hint(exc, where), EXIT_RUNTIME
    return None


def _grpc_unavailable_hint(details: str) -> str:
    """What to do about a gRPC UNAVAILABLE: most often a plaintext client at a TLS server or back."""
    lowered = details.lower()
    if "socket closed" in lowered or "connection reset" in lowered or "end of file" in lowered:
        return ("the server closed the connection: if it serves TLS, give its CA with --tls-ca FILE "
                "(VPRLOC_TLS_CA)")
    if "ssl" in lowered or "handshake" in lowered or "certificate" in lowered:
        return ("the TLS handshake failed: check --tls-ca FILE is the CA that signed the server's certificate, "
                "that the certificate names this host, or that the server serves TLS at all")
    return "is `vprloc serve` running at that --grpc address (VPRLOC_GRPC)?"


def _http_transport_hint(exc, where: str) -> str:
    """What to do about an HTTP transport failure: http:// to a TLS server, an unverified certificate."""
    import httpx

    text = str(exc).lower()
    if "certificate verify failed" in text or "certificate_verify_failed" in text:
        return (" (the server's certificate is not signed by a CA this client trusts: give that CA with "
                "--tls-ca FILE, VPRLOC_TLS_CA; the certificate must name the host in the URL)")
    if where.startswith(" http://") and isinstance(exc, (httpx.RemoteProtocolError, httpx.ReadError)):
        return f" (if the server serves TLS, use https://{where[len(' http://'):]} with --tls-ca FILE)"
    if "wrong version number" in text or "record layer" in text:
        return " (the server does not serve TLS there: use http://)"
    if isinstance(exc, httpx.ConnectError):
        return " (is `vprloc serve` running at that --http URL, VPRLOC_HTTP?)"
    return ""


def _has_request(exc) -> bool:
    try:
        exc.request
    except RuntimeError:  # httpx raises when the error carries no request
        return False
    return True


def _database_error(exc) -> str:
    """One line for a database failure: a schema missing or behind names ``vprloc migrate``."""
    text = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
    lowered = text.lower()
    if "no such table" in lowered or "does not exist" in lowered and ("relation" in lowered or "column" in lowered) \
            or "no such column" in lowered or "undefined" in lowered:
        return f"the database has no vprloc tables or an older schema ({text}): {MIGRATE_HINT}"
    if "connect" in lowered:
        return f"cannot connect to the database ({text}); check --database-url / VPRLOC_DATABASE_URL"
    return f"the database failed: {text}"


def crash_report(exc: BaseException) -> str:
    """Write the traceback of an unexpected failure to a file; returns its path."""
    import tempfile
    import traceback

    folder = Path(tempfile.gettempdir()) / "vprloc"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"crash-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    path.write_text("vprloc " + " ".join(sys.argv[1:]) + "\n" + "".join(traceback.format_exception(exc)))
    return str(path)


def report(exc: Exception) -> int:
    """Print the one line for ``exc`` and return the exit status."""
    known = failure(exc)
    if known is None:
        if os.environ.get("VPRLOC_TRACEBACK"):
            raise exc
        print(f"vprloc: internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:200]} "
              f"(traceback in {crash_report(exc)}; please report it)", file=sys.stderr)
        return EXIT_RUNTIME
    print(f"vprloc: error: {known[0]}", file=sys.stderr)
    return known[1]
