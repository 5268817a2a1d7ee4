"""Service configuration: every setting is an environment variable ``VPRLOC_<NAME>`` and a flag of
``vprloc serve`` (``--<name>``, generated from the fields here for those the CLI does not spell itself).

:class:`ExecutorSettings` is how the job executor runs jobs: environment variables
``VPRLOC_JOBS_<NAME>``, kept apart from :class:`Settings` so the executor can run in a process of its
own (``vprloc worker``) with nothing but a database URL and a models store. Which executor:
``VPRLOC_JOBS_EXECUTOR`` (``local`` or ``ray``); unset, it is ``ray`` when a Ray address is given
(``RAY_ADDRESS``, Ray's own variable, or ``VPRLOC_JOBS_RAY_ADDRESS``), else ``local``.

Precedence: command-line flag > environment variable > default. The defaults are the embedded,
single-node setup: data (models store and SQLite database) under ``./models_store``, HTTP on 8000,
gRPC on 50051, auth on.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from .vpr.techniques import DEFAULT_TECHNIQUES, TECHNIQUE_NAMES


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VPRLOC_", extra="ignore")

    data_dir: Path = Field(Path("models_store"), description="models store and SQLite file")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default sqlite:///<data_dir>/vprloc.sqlite")
    host: str = Field("127.0.0.1", description="address both servers bind to")
    http_port: int = Field(8000, ge=0, le=65535, description="HTTP API and dashboard port (0: any free one)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port robots stream to (0: any free one)")
    auth: bool = Field(True, description="require API keys (off only for local experiments)")
    # TLS (server side): both gRPC and HTTP (and so the dashboard) over TLS when a certificate is given
    tls_cert: Path | None = Field(None, description="server certificate chain (PEM); with tls_key: TLS on")
    tls_key: Path | None = Field(None, description="the server certificate's private key (PEM, unencrypted)")
    tls_client_ca: Path | None = Field(
        None, description="CA bundle (PEM) client certificates must be signed by: mutual TLS, every client "
        "needs a certificate")
    insecure: bool = Field(False, description="allow serving a non-loopback host without TLS (plaintext)")

    # sessions
    session_ttl_s: float = Field(300.0, gt=0, description="an idle session (no open stream) lives this long after "
                                 "its last frame: a robot reconnecting within it resumes its sequence, and a "
                                 "delete of its map version is refused until it ends")
    max_sessions: int = Field(256, ge=1, description="live sessions this server holds at most (the idle one of "
                              "the key holding most is evicted first)")
    session_checkpoint_s: float = Field(
        5.0, gt=0, description="live sessions that changed are written to <data_dir>/sessions this often "
        "(atomically), so after a crash a robot resumes from a state at most this old")
    session_store: str | None = Field(
        None, description="where sessions live: none (the default) keeps them in this process with file "
        "checkpoints; redis://HOST:PORT/DB shares them between replicas (leased, written through)")
    session_store_prefix: str = Field(
        "vprloc:", min_length=1, max_length=64, description="shared store: prefix of every key it writes "
        "(several deployments on one Redis each take their own)")
    session_store_secret: str | None = Field(
        None, min_length=16, repr=False, description="shared store: the key its fields are signed with, the "
        "same on every replica (environment only, never a flag: VPRLOC_SESSION_STORE_SECRET); default: "
        "<data_dir>/session_store.key, made on first use, so replicas sharing a data dir agree")
    session_lease_ms: int = Field(
        3000, ge=200, description="shared store: a replica's lease on a robot's session lapses this long after "
        "its last frame or renewal, so the robot of a killed replica resumes on another within it")
    session_write_every: int = Field(
        1, ge=1, description="shared store: write a session through every this many frames (1: every frame)")
    # per-key bounds and revocation
    max_streams_per_key: int = Field(16, ge=1, description="concurrent Localize streams (and LocalizeOnce "
                                     "calls) one API key may hold; more get RESOURCE_EXHAUSTED")
    stream_idle_s: float = Field(30.0, ge=0, description="a stream that sends no message for this long is "
                                 "closed with DEADLINE_EXCEEDED; 0: never")
    key_cache_s: float = Field(5.0, gt=0, description="a verified API key is trusted this long before it is "
                               "checked again: a revoked key's calls and open streams end within it")
    key_check_timeout_s: float = Field(3.0, gt=0, description="a key check waits this long for the database; "
                                       "then the call gets UNAVAILABLE (streams with a cached key go on)")
    # frames
    max_frame_bytes: int = Field(8 << 20, ge=1024, description="an encoded frame larger than this gets a "
                                 "TOO_LARGE answer")
    max_frame_pixels: int = Field(4096 * 4096, ge=64, description="width x height a frame's header may declare")
    max_decodes: int = Field(
        default_factory=lambda: max(1, os.cpu_count() or 1), ge=1,
        description="pixel decodes (frames and uploads) running at once in the server process; default: cores")
    decoder_processes: int = Field(2, ge=1, description="processes that decode the frames and uploads whose "
                                   "header declares more work than decode_inline_work, each stopped at decode_cpu_s")
    decode_cpu_s: float = Field(2.0, gt=0, description="CPU seconds one decode in a decoder process may take; past "
                                "it the process is killed and replaced and the image refused (TOO_LARGE / 413)")
    decodes_per_key: int = Field(1, ge=1, description="decoder processes one API key may hold at once; its other "
                                 "decodes wait for its own")
    decode_inline_work: int = Field(8_000_000, ge=0, description="pixels x JPEG scans (x 4 for WebP, the slowest "
                                    "decoder per pixel) up to which a decode runs in the server's threads (its CPU "
                                    "bounded by this through the header pass: 0.45-0.6 s at 8 M measured here); above, "
                                    "in a decoder process; 0: every encoded frame and upload")
    session_candidates: int | None = Field(
        None, ge=0, le=100_000, description="places SIC keeps per frame and technique in a session (candidate "
        "sets, service/vpr/candidates.py); 0: whole vectors; default: whole vectors up to 20 000 places, 200 above")
    # gRPC server
    max_concurrent_rpcs: int = Field(512, ge=1, description="concurrent authenticated gRPC calls")
    max_open_rpcs: int = Field(32, ge=1, description="concurrent calls of the methods open without a key "
                               "(health, reflection), on top of max_concurrent_rpcs")
    open_stream_lifetime_s: float = Field(60.0, gt=0, description="a health watch or reflection stream ends "
                                          "after this long (the client opens another)")
    keepalive_time_ms: int = Field(30_000, ge=1000, description="gRPC keepalive pings this often")
    keepalive_timeout_ms: int = Field(10_000, ge=1000, description="a connection whose ping is not answered "
                                      "within this is closed")
    shutdown_grace_s: float = Field(5.0, ge=0, description="on SIGTERM, frames already accepted are answered "
                                    "for up to this long")
    max_frame_age_ms: float = Field(
        250.0, ge=0, description="a streamed frame that waited this long for the technique workers gets a "
        "STALE error answer instead of a late match; 0: never")
    # HTTP server (service/api/http_server.py)
    http_header_timeout_s: float = Field(10.0, gt=0, description="a request's line and headers must arrive within "
                                         "this long of its first byte, or the connection is closed (slow clients)")
    http_max_connections: int = Field(1024, ge=1, description="open HTTP connections at most; beyond, a new one is "
                                      "closed at once")
    http_keep_alive_s: int = Field(5, ge=1, description="an idle kept-alive HTTP connection is closed after this long")
    http_max_header_bytes: int = Field(16 * 1024, ge=1024, description="largest request line + headers")
    # technique workers and models
    technique_workers: int = Field(2, ge=1, description="threads per technique worker pool")
    technique_queue: int = Field(64, ge=1, description="frames waiting per technique before new ones fail fast")
    max_batch: int = Field(
        16, ge=1, le=1024, description="frames of different robots waiting for the same technique and map version "
        "scored together, at most (dynamic batching; only techniques whose batch scores equal single-frame "
        "ones bit for bit); 1: every frame alone")
    max_batch_delay_us: int = Field(
        0, ge=0, le=1_000_000, description="how long a worker waits after a batch's first frame for more to arrive "
        "(microseconds); 0: it takes what is waiting (under load frames queue while the workers are busy)")
    process_techniques: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="techniques scored in worker processes (decode included), outside the server's GIL")
    technique_processes: int = Field(2, ge=1, description="worker processes per technique in process_techniques")
    registry_capacity: int = Field(4, ge=1, description="map versions kept loaded (LRU)")
    serve_maps: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="maps loaded (and warmed) before this server reports ready (env: a,b); none (the "
        "default): every map that has a ready version, at most registry_capacity of them")
    version_watch_s: float = Field(5.0, gt=0, description="how often loaded maps are checked for a newer version")
    default_techniques: Annotated[tuple[str, ...], NoDecode] = Field(
        DEFAULT_TECHNIQUES, description="what `map train` fits unless told otherwise (env: a,b,c)")
    # server-side datasets
    dataset_roots: Annotated[tuple[Path, ...], NoDecode] = Field(
        (), description="folders under which an admin's evaluation may name a server-side query folder "
        "(query_path); env: paths separated by ':'; none (the default): query_path is refused")

    # client side
    grpc: str = Field("127.0.0.1:50051", description="client verbs: gRPC target HOST:PORT, or several "
                      "separated by commas (replicas: a robot's stream fails over between them)")
    http: str | None = Field(None, description="client verbs: HTTP API base URL")
    api_key: str | None = Field(None, description="client verbs: API key")
    tls_ca: Path | None = Field(None, description="client verbs: CA bundle (PEM) the server's certificate must "
                                "chain to; gRPC then uses TLS (HTTP: an https:// URL)")
    tls_client_cert: Path | None = Field(None, description="client verbs: this client's certificate (PEM), "
                                         "for a server with a client CA (mutual TLS)")
    tls_client_key: Path | None = Field(None, description="client verbs: the client certificate's key (PEM)")

    @field_validator("default_techniques", "process_techniques", "serve_maps", mode="before")
    @classmethod
    def _split(cls, value):
        if isinstance(value, str):
            return tuple(v.strip() for v in value.split(",") if v.strip())
        return value

    @field_validator("dataset_roots", mode="before")
    @classmethod
    def _split_paths(cls, value):
        if isinstance(value, (str, Path)):
            return tuple(Path(v.strip()) for v in str(value).split(os.pathsep) if v.strip())
        return value

    @field_validator("dataset_roots")
    @classmethod
    def _absolute_roots(cls, value):
        relative = [str(v) for v in value if not v.is_absolute()]
        if relative:
            raise ValueError(f"dataset roots must be absolute paths, got {', '.join(relative)}")
        return value

    @field_validator("process_techniques", "default_techniques")
    @classmethod
    def _known_techniques(cls, value):
        unknown = [v for v in value if v not in TECHNIQUE_NAMES]
        if unknown:
            raise ValueError(f"unknown technique(s) {unknown}; known: {', '.join(TECHNIQUE_NAMES)}")
        return value

    @property
    def resolved_database_url(self) -> str:
        from .db.engine import default_database_url

        return self.database_url or default_database_url(self.data_dir)


def load_settings(**overrides) -> Settings:
    """Settings from the environment, with non-None ``overrides`` (CLI flags) on top."""
    return Settings(**{k: v for k, v in overrides.items() if v is not None})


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
