"""Where a management verb acts: the data directory and its database (:class:`Local`), or a server's
HTTP API (:class:`Remote`, ``--http``), with the same answers either way.

The embedded SQLite default migrates itself; a ``--database-url`` must be migrated already
(``vprloc migrate``). Running servers publish their live sessions to the database
(:mod:`service.db.live`): deleting a version a robot is on is refused here as through ``--http``.
"""
from __future__ import annotations

import json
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


def fetch(args, get):
    """``get(where)`` from where the verb acts; with ``--json`` it is printed as JSON and None returned."""
    with manager(args) as where:
        doc = get(where)
    if getattr(args, "json", False):
        print(json.dumps(doc, indent=1))
        return None
    return doc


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


class Local:
    """The management verbs on the data directory and its database directly (no server)."""

    def __init__(self, settings) -> None:
        from ..store import ModelsStore

        self.settings = settings
        data_dir = Path(settings.data_dir)
        if not data_dir.is_dir():  # a typo'd --data-dir: say so instead of making that folder
            raise CLIError(f"no data directory at {data_dir.resolve()}: give the real one with --data-dir DIR "
                           "(VPRLOC_DATA_DIR; default ./models_store), or make a new one with "
                           f"`vprloc map create NAME --reference DIR --data-dir {settings.data_dir}`")
        require_migrated(settings)
        self.store = ModelsStore(settings.data_dir)
        self._engine = None
        self._db = None

    @property
    def db(self):
        if self._db is None:
            self._db, self._engine = open_database(self.settings)
        return self._db

    def close(self) -> None:
        if self._engine is not None:
            self._engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def list_maps(self) -> list[dict]:
        return [self.get_map(name) for name in self.store.list_maps()]

    def get_map(self, name: str) -> dict:
        from ..api.schemas import VersionOut

        versions = self.store.versions(name)
        ready = [v.version for v in versions if v.ready]
        return {"name": name, "versions": [VersionOut.of(v).model_dump(mode="json") for v in versions],
                "ready_version": max(ready) if ready else None}

    def _robots_on(self, map_name: str, version: int) -> list[str]:
        from ..db import live

        return live.robots_on(self.db, map_name, version)  # what every running server published

    def _ttl(self, map_name: str) -> float:
        """The session TTL of the servers holding the map (what a refusal names), else this one's."""
        from ..db import live

        return live.session_ttl(self.db, map_name) or self.settings.session_ttl_s

    def delete_map(self, name: str) -> None:
        from ..jobs import manage

        manage.delete_map(self.store, self.db, name, sessions_on=self._robots_on, ttl_s=self._ttl(name))

    def delete_version(self, name: str, version: int) -> None:
        from ..jobs import manage

        manage.delete_version(self.store, self.db, name, version, sessions_on=self._robots_on, ttl_s=self._ttl(name))

    def list_jobs(self, kind=None, status=None, map_name=None, limit=50) -> list[dict]:
        from sqlalchemy import select

        from ..db.models import Job, JobKind, JobStatus

        query = select(Job).order_by(Job.created_at.desc(), Job.id.desc())
        if kind:
            query = query.where(Job.kind == JobKind(kind))
        if status:
            query = query.where(Job.status == JobStatus(status))
        with self.db() as session:
            jobs = [j for j in session.scalars(query) if map_name is None or (j.params or {}).get("map") == map_name]
        return [self._out(j) for j in jobs[:limit]]

    def job(self, job_id: int) -> dict:
        from ..db.models import Job
        from ..jobs.manage import JobNotFound

        with self.db() as session:
            job = session.get(Job, job_id)
        if job is None:
            raise JobNotFound(f"no job {job_id}")
        return self._out(job)

    def cancel_job(self, job_id: int) -> dict:
        from ..jobs.queue import JobQueue

        job = self.job(job_id)
        if job["status"] not in ("queued", "running"):
            raise RuntimeFailure(f"job {job_id} has already {job['status']}")
        JobQueue(self.db).cancel(job_id)
        return self.job(job_id)

    def delete_job(self, job_id: int) -> None:
        from ..jobs import manage

        manage.delete_job(self.db, job_id, Path(self.settings.data_dir))

    @staticmethod
    def _out(job) -> dict:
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
