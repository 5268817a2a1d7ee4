"""Executor settings: environment variables ``VPRLOC_JOBS_<NAME>`` (pydantic-settings).

Kept apart from :class:`service.config.Settings` so the executor can run in a process of its own
(``vprloc worker``) with nothing but a database URL and a models store.

Which executor: ``VPRLOC_JOBS_EXECUTOR`` (``local`` or ``ray``); unset, it is ``ray`` when a Ray
address is given (``RAY_ADDRESS``, Ray's own variable, or ``VPRLOC_JOBS_RAY_ADDRESS``), else ``local``.
"""
from __future__ import annotations

from typing import Literal

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ExecutorSettings(BaseSettings):
    """How the executor runs jobs."""

    model_config = SettingsConfigDict(env_prefix="VPRLOC_JOBS_", extra="ignore", populate_by_name=True)

    executor: Literal["local", "ray"] | None = Field(
        None, description="local worker processes, or a Ray cluster (None: ray when a Ray address is set)")
    ray_address: str | None = Field(
        None, validation_alias=AliasChoices("ray_address", "VPRLOC_JOBS_RAY_ADDRESS", "RAY_ADDRESS"),
        description="the Ray cluster to connect to (host:port of its GCS; 'auto': one started on this machine)")
    ray_slices: int | None = Field(
        None, ge=1, description="Ray tasks one ensemble's training is split into (None: the cluster's CPUs)")
    ray_task_threads: int | None = Field(
        None, ge=1, description="torch threads of one training task (None: this host's CPU count, so that the "
                                "model is byte-identical to the local executor's here; the float sums of a "
                                "training depend on the thread count)")
    ray_task_retries: int = Field(
        2, ge=0, description="times Ray reruns a training task whose worker process died")

    embedded: bool = Field(True, description="the server runs an executor itself (off: only `vprloc worker`s run jobs)")
    concurrency: int = Field(1, ge=1, description="jobs run at once by one executor (one process each)")
    poll_s: float = Field(0.5, gt=0, description="how often the executor looks for queued jobs")
    heartbeat_s: float = Field(2.0, gt=0, description="how often a running job writes its heartbeat")
    stale_s: float = Field(30.0, gt=0, description="a running job without a heartbeat this long is recovered")
    cancel_grace_s: float = Field(3.0, ge=0, description="after a cancel request, wait this long, then terminate")
    progress_interval_s: float = Field(0.5, ge=0, description="at most one progress write per this interval")
    default_timeout_s: int | None = Field(None, gt=0, description="wall-clock limit of one attempt (None: no limit)")
    max_attempts: int = Field(3, ge=1, description="attempts of a job before a dead worker marks it failed")

    @property
    def resolved_executor(self) -> Literal["local", "ray"]:
        """``executor``, or ``ray`` when unset and a Ray address is given, else ``local``."""
        if self.executor is not None:
            return self.executor
        return "ray" if self.ray_address else "local"
