"""Executor settings: environment variables ``VPRLOC_JOBS_<NAME>`` (pydantic-settings).

Kept apart from :class:`service.config.Settings` so the executor can run in a process of its own
(``vprloc worker``) with nothing but a database URL and a models store.
"""
from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ExecutorSettings(BaseSettings):
    """How the local executor runs jobs."""

    model_config = SettingsConfigDict(env_prefix="VPRLOC_JOBS_", extra="ignore")

    embedded: bool = Field(True, description="the server runs an executor itself (off: only `vprloc worker`s run jobs)")
    concurrency: int = Field(1, ge=1, description="jobs run at once by one executor (one process each)")
    poll_s: float = Field(0.5, gt=0, description="how often the executor looks for queued jobs")
    heartbeat_s: float = Field(2.0, gt=0, description="how often a running job writes its heartbeat")
    stale_s: float = Field(30.0, gt=0, description="a running job without a heartbeat this long is recovered")
    cancel_grace_s: float = Field(3.0, ge=0, description="after a cancel request, wait this long, then terminate")
    progress_interval_s: float = Field(0.5, ge=0, description="at most one progress write per this interval")
    default_timeout_s: int | None = Field(None, gt=0, description="wall-clock limit of one attempt (None: no limit)")
    max_attempts: int = Field(3, ge=1, description="attempts of a job before a dead worker marks it failed")
