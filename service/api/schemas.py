"""Request and response bodies of the HTTP API (pydantic), kept apart from the ORM models."""
from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import Path
from pydantic import BaseModel, ConfigDict, Field

from .. import errors
from ..db.models import Job, JobKind, JobStatus
from ..ops.jobs import CREATOR_PARAM
from ..ops.maps import MapState
from ..store.models_store import VersionInfo

MAP_NAME = r"^[a-z0-9][a-z0-9_.-]{0,63}$"


class Problem(BaseModel):
    """Every error answer: ``{"detail": "what went wrong"}``; a server fault adds ``error_id`` (also in the
    ``x-vprloc-error-id`` header), which finds the details in the server's log."""

    detail: str | list[Any]
    error_id: str | None = None


class VersionOut(BaseModel):
    """One map version, as the models store records it."""

    map: str
    version: int
    status: str = Field(description="created | training | ready | failed | cancelled")
    n_places: int
    techniques: dict[str, dict[str, Any]] = Field(
        description="technique -> {fit_seconds, bytes, resident_bytes, params}; resident_bytes: what the "
                    "loaded technique holds in memory (null for versions trained before it was recorded)")
    created_at: str
    ready_at: str | None
    error: str | None
    description: str
    extends: int | None = Field(None, description="the version whose places this one starts with")
    has_poses: bool = Field(False, description="whether each place has a pose (answers then carry it)")
    poses: dict[str, Any] | None = Field(
        None, description='the places\' poses: {"kind": "xyz" | "geo", "frame_id", "orientation": bool}; null: none')

    @classmethod
    def of(cls, info: VersionInfo) -> VersionOut:
        return cls(
            map=info.map, version=info.version, status=info.status, n_places=info.n_places,
            techniques={name: {"fit_seconds": r.fit_seconds, "bytes": r.bytes, "resident_bytes": r.resident_bytes,
                               "params": dict(r.params)}
                        for name, r in info.techniques.items()},
            created_at=info.created_at, ready_at=info.ready_at, error=info.error, description=info.description,
            extends=info.extends, has_poses=info.has_poses,
            poses=None if info.poses is None else {k: info.poses[k] for k in ("kind", "frame_id", "orientation")},
        )


class MapOut(BaseModel):
    """A map and its versions, oldest first."""

    name: str
    versions: list[VersionOut]
    ready_version: int | None = Field(description="the newest ready version (what robots localize against)")

    @classmethod
    def of(cls, state: MapState) -> MapOut:
        """A map's versions from the store, with its newest ready one."""
        return cls(name=state.name, versions=[VersionOut.of(v) for v in state.versions],
                   ready_version=state.ready_version)


class MapList(BaseModel):
    maps: list[MapOut]


class TrainRequest(BaseModel):
    """Start training a map version."""

    model_config = ConfigDict(extra="forbid")

    map: str = Field(pattern=MAP_NAME, description="map name")
    version: int | None = Field(None, ge=1, le=2**31 - 1, description="default: the newest version")
    techniques: list[str] | None = Field(None, min_length=1, max_length=16,
                                         description="default: the server's default techniques")
    params: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description='per technique, e.g. {"region_drosonet": {"epochs": 40, "lr": 0.005}}')
    seed: int = Field(0, ge=0, le=2**31 - 1)
    max_attempts: int | None = Field(None, ge=1, le=10, description="attempts when a worker dies")
    timeout_seconds: int | None = Field(None, ge=1, le=7 * 24 * 3600, description="limit of one attempt")


class JobOut(BaseModel):
    """A training or evaluation job: its state, progress, timings and log tail."""

    id: int
    kind: JobKind
    status: JobStatus
    map: str | None
    version: int | None
    stage: str | None
    progress: float = Field(ge=0, le=1)
    message: str | None
    error: str | None
    attempts: int
    max_attempts: int
    worker_id: str | None
    cancel_requested: bool
    timeout_seconds: int | None
    created_at: datetime
    started_at: datetime | None
    heartbeat_at: datetime | None
    finished_at: datetime | None
    queued_seconds: float | None = Field(description="created -> started (current attempt)")
    run_seconds: float | None = Field(description="started -> finished, or -> now while running")
    params: dict[str, Any] = Field(description="what the job was asked to do (server-side folders are not shown)")
    result: dict[str, Any] | None
    log_tail: str = Field(description="the last lines of its log, absolute paths cut to their last part")
    created_by: str | None = Field(None, description="prefix of the API key that started the job (None: started "
                                   "on the server's data directory); only that key or an admin key may cancel or "
                                   "delete it")

    @classmethod
    def of(cls, job: Job, now: datetime) -> JobOut:
        params = dict(job.params or {})
        end = job.finished_at or (now if job.status == JobStatus.RUNNING else None)
        return cls(
            id=job.id, kind=job.kind, status=job.status, map=params.get("map"), version=params.get("version"),
            stage=job.stage, progress=job.progress, message=scrub(job.message), error=scrub(job.error),
            attempts=job.attempts,
            max_attempts=job.max_attempts, worker_id=job.worker_id, cancel_requested=job.cancel_requested,
            timeout_seconds=job.timeout_seconds, created_at=job.created_at, started_at=job.started_at,
            heartbeat_at=job.heartbeat_at, finished_at=job.finished_at,
            queued_seconds=(job.started_at - job.created_at).total_seconds() if job.started_at else None,
            run_seconds=(end - job.started_at).total_seconds() if job.started_at and end else None,
            params={k: scrub(v) for k, v in params.items() if k not in HIDDEN_PARAMS},
            result=scrub(job.result), log_tail=scrub(job.log_tail or ""), created_by=creator_of(job),
        )


#: Job parameters a client never sees: the server's folders, the uploaded ground truth (large), who started it.
HIDDEN_PARAMS = frozenset({"ground_truth", "queries_dir", "output_dir", "created_by"})
#: A job's id in a route's path.
JobId = Annotated[int, Path(ge=1, le=2**31 - 1)]


def creator_of(job: Job) -> str | None:
    """The prefix of the API key that started ``job`` (None: started on the data directory)."""
    creator = (job.params or {}).get(CREATOR_PARAM)
    return str(creator.get("prefix") or "-") if isinstance(creator, dict) else None


def scrub(value: Any) -> Any:
    """``value`` with every absolute path in its strings cut to its last part (nested lists and dicts too)."""
    if isinstance(value, str):
        return errors.strip_paths(value)
    if isinstance(value, list):
        return [scrub(v) for v in value]
    if isinstance(value, dict):
        return {k: scrub(v) for k, v in value.items()}
    return value


class JobList(BaseModel):
    jobs: list[JobOut]


class EvaluationOut(BaseModel):
    """An evaluation job and, once it succeeded, ``vprloc eval``'s JSON and links to the plots."""

    job: JobOut
    results: dict[str, Any] | None = Field(description="{dataset, seed, methods: {method: metrics + per_query}}")
    plots: dict[str, str] = Field(description="plot name -> URL (pr, selection)")


class EvaluationList(BaseModel):
    evaluations: list[JobOut]


class SessionOut(BaseModel):
    """A live robot session: its map, techniques, the active subset and recent answers."""

    model_config = ConfigDict(extra="allow")

    session_id: str
    robot_id: str
    map_id: str
    map_version: int
    n_places: int
    techniques: list[str]
    active: list[str]
    frames: int
    dropped_frames: int
    method: str
    last_seen: float
    recent: list[dict[str, Any]]
    estimate: dict[str, Any] | None = Field(
        None, description="the robot's estimated position: {place_index, place_name, pose, reliable, seq} of its "
                          "latest reliable answer (else its latest); null when the map's places have no poses")


class SessionList(BaseModel):
    sessions: list[SessionOut]
