"""Where a management verb acts: the data directory and its database (:class:`Local`, through the use
cases of :mod:`service.ops`), or a server's HTTP API (:class:`Remote`, ``--http``), with the same
answers either way (the routers answer from the same use cases and schemas).

The embedded SQLite default migrates itself; a ``--database-url`` must be migrated already
(``vprloc migrate``). Running servers publish their live sessions to the database
(:mod:`service.db.live`): deleting a version a robot is on is refused here as through ``--http``.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from .failures import MIGRATE_HINT, CLIError, RuntimeFailure
from .remote import api_client
from .settings import CLIENT_TLS, MANAGE_HELP, STORE, flags, settings_from


def over_http(args, settings, directly: str = "the files directly") -> bool:
    """Whether a verb goes through the HTTP API: ``--http`` (or VPRLOC_HTTP without ``--data-dir`` /
    ``--database-url`` on the command line, which name the data directly)."""
    direct = bool(getattr(args, "data_dir", None) or getattr(args, "database_url", None))
    if getattr(args, "http", None) and direct:
        raise CLIError(f"give either --http URL (through the server's API) or --data-dir/--database-url "
                       f"({directly}), not both")
    return bool(settings.http) and not direct


def manage_flags(p, json_flag: bool = True) -> None:
    """The flags of a verb that acts on the data directory or through the API (``map list``, ``jobs show``)."""
    flags(p, *STORE, "http", "api_key", *CLIENT_TLS, help=MANAGE_HELP)
    if json_flag:
        p.add_argument("--json", action="store_true", help="print JSON (for scripts) instead of text")


def manager(args):
    """:class:`Remote` with ``--http`` (or VPRLOC_HTTP), else :class:`Local`."""
    settings = settings_from(args)
    return Remote(settings) if over_http(args, settings) else Local(settings)


def answer(args, get, text) -> int:
    """Print ``get(where)`` from where the verb acts: as JSON with ``--json``, else ``text(doc)``."""
    with manager(args) as where:
        doc = get(where)
    if getattr(args, "json", False):
        print(json.dumps(doc, indent=1))
    else:
        text(doc)
    return 0


def require_migrated(settings) -> None:
    """A ``--database-url`` (or VPRLOC_DATABASE_URL) is not migrated by the local verbs: it must be at head."""
    if settings.database_url is not None:
        from ..db.engine import schema_behind

        behind = schema_behind(settings.database_url)
        if behind:
            raise RuntimeFailure(f"{behind}: {MIGRATE_HINT}")


def open_database(settings):
    """(session factory, engine) on the settings' database; the embedded SQLite default is migrated."""
    from ..db.engine import make_engine, migrate, session_factory

    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    url = settings.resolved_database_url
    if settings.database_url is None:
        migrate(url)
    engine = make_engine(url)
    return session_factory(engine), engine


class Here:
    """The use cases' context (:class:`service.ops.OpsContext`) over the data directory and its database,
    opened on first use: no loaded maps, and the robots a delete refuses on are those the running
    servers publish."""

    def __init__(self, settings) -> None:
        require_migrated(settings)
        self.settings = settings
        self._ops = None
        self._engine = None

    @property
    def ops(self):
        if self._ops is None:
            from ..config import ExecutorSettings
            from ..db import live
            from ..ops import OpsContext
            from ..store import ModelsStore

            db, self._engine = open_database(self.settings)
            executor = ExecutorSettings()
            self._ops = OpsContext(
                store=ModelsStore(self.settings.data_dir), db=db, data_dir=Path(self.settings.data_dir),
                default_techniques=tuple(self.settings.default_techniques), max_attempts=executor.max_attempts,
                timeout_s=executor.default_timeout_s, session_ttl_s=self.settings.session_ttl_s,
                sessions_on=lambda map_name, version: live.robots_on(db, map_name, version))
        return self._ops

    def close(self) -> None:
        if self._engine is not None:
            self._engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Local(Here):
    """The management verbs on an existing data directory (no server)."""

    def __init__(self, settings) -> None:
        data_dir = Path(settings.data_dir)
        if not data_dir.is_dir():  # a typo'd --data-dir: say so instead of making that folder
            raise CLIError(f"no data directory at {data_dir.resolve()}: give the real one with --data-dir DIR "
                           "(VPRLOC_DATA_DIR; default ./models_store), or make a new one with "
                           f"`vprloc map create NAME --reference DIR --data-dir {settings.data_dir}`")
        super().__init__(settings)

    def list_maps(self) -> list[dict]:
        from ..ops import maps

        return [_map_doc(state) for state in maps.list_all(self.ops)]

    def get_map(self, name: str) -> dict:
        from ..ops import maps

        return _map_doc(maps.read(self.ops, name))

    def _deleting(self, map_name: str):
        """The context of a delete on ``map_name``: a refusal names the session TTL of the servers holding it."""
        from ..db import live

        return replace(self.ops, session_ttl_s=live.session_ttl(self.ops.db, map_name) or self.settings.session_ttl_s)

    def delete_map(self, name: str) -> None:
        from ..ops import maps

        maps.delete(self._deleting(name), name)

    def delete_version(self, name: str, version: int) -> None:
        from ..ops import versions

        versions.delete(self._deleting(name), name, version)

    def list_jobs(self, kind=None, status=None, map_name=None, limit=50) -> list[dict]:
        from ..db.models import JobKind, JobStatus
        from ..ops import jobs

        found = jobs.list_jobs(self.ops, JobKind(kind) if kind else None, JobStatus(status) if status else None,
                               map_name, limit)
        return [_job_doc(j) for j in found]

    def job(self, job_id: int) -> dict:
        from ..ops import jobs

        return _job_doc(jobs.get(self.ops, job_id))

    def cancel_job(self, job_id: int) -> dict:
        from ..ops import jobs

        return _job_doc(jobs.cancel(self.ops, job_id))

    def delete_job(self, job_id: int) -> None:
        from ..ops import jobs

        jobs.delete(self.ops, job_id)


def _map_doc(state) -> dict:
    """A map as the API answers it (:class:`service.api.schemas.MapOut`)."""
    from ..api.schemas import MapOut

    return MapOut.of(state).model_dump(mode="json")


def _job_doc(job) -> dict:
    """A job as the API answers it (:class:`service.api.schemas.JobOut`)."""
    from ..api.schemas import JobOut
    from ..db.models import utcnow

    return JobOut.of(job, utcnow()).model_dump(mode="json")


class Remote:
    """The same verbs through the HTTP API (``--http``)."""

    def __init__(self, settings) -> None:
        self.api = api_client(settings)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.api.close()

    def list_maps(self) -> list[dict]:
        return self.api.list_maps()

    def get_map(self, name: str) -> dict:
        return self.api.get_map(name)

    def delete_map(self, name: str) -> None:
        self.api.delete_map(name)

    def delete_version(self, name: str, version: int) -> None:
        self.api.delete_version(name, version)

    def list_jobs(self, kind=None, status=None, map_name=None, limit=50) -> list[dict]:
        return self.api.list_jobs(kind=kind, status=status, map_name=map_name, limit=limit)

    def job(self, job_id: int) -> dict:
        return self.api.job(job_id)

    def cancel_job(self, job_id: int) -> dict:
        return self.api.cancel_job(job_id)

    def delete_job(self, job_id: int) -> None:
        self.api.delete_job(job_id)
