"""``vprloc serve`` (gRPC localization, the HTTP API and the dashboard in one process) and
``vprloc migrate`` (the database schema to its latest migration).

Every setting of the server is a flag of ``serve`` (:mod:`service.cli.settings`); a taken port or a
bad TLS file is refused in one line before anything is logged, and an empty or older database is
migrated first.
"""
from __future__ import annotations

import sys
from pathlib import Path

from .failures import CLIError
from .settings import EXECUTOR, PORTS, SERVER_TLS, STORE, every_other_setting, executor_settings_from, flags
from .settings import settings_from


def register(sub) -> None:
    sv = sub.add_parser("serve", help="run the server: gRPC localization and the HTTP API in one process")
    flags(sv, *STORE, *PORTS, "auth", help={"auth": "accept calls without API keys (local experiments only)"})
    flags(sv.add_argument_group("TLS (gRPC, HTTP API and dashboard)"), *SERVER_TLS)
    flags(sv.add_argument_group("jobs"), *EXECUTOR)
    every_other_setting(sv)
    sv.set_defaults(func=serve, computes=True)

    mg = sub.add_parser("migrate", help="bring the database schema to the latest migration")
    flags(mg, *STORE)
    mg.set_defaults(func=migrate)


def serve(args) -> int:
    import asyncio

    from .. import logs
    from ..startup import StartupError, preflight

    settings = settings_from(args)
    try:
        preflight(settings)  # a taken port or a bad TLS file: one line, in a moment, before any log line
        from ..db.engine import ensure_schema

        Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
        migrated = ensure_schema(settings.resolved_database_url)  # empty or older: to head; newer: one line
        if migrated:
            print(f"vprloc serve: {migrated}", file=sys.stderr, flush=True)
        logs.configure()
        from ..app import serve as run_server

        asyncio.run(run_server(settings, executor_settings=executor_settings_from(args)))
    except StartupError as exc:
        raise CLIError(str(exc)) from None
    return 0


def migrate(args) -> int:
    from sqlalchemy.engine import make_url

    from ..db.engine import migrate as to_head

    settings = settings_from(args)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    to_head(settings.resolved_database_url)
    print(f"database at head: {make_url(settings.resolved_database_url).render_as_string(hide_password=True)}")
    return 0
