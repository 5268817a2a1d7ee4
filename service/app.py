"""The server process: one asyncio loop serving HTTP (uvicorn) and gRPC (grpc.aio) over shared state.

:class:`ServiceContext` builds every long-lived part once — models store, map registry, database and
API keys, session registry, technique worker pools, metrics, the localizer — and both transports use
it. ``vprloc serve`` runs :func:`serve`; tests start a context on free ports with :meth:`start`.

Start-up is all or nothing: the exposure policy and the TLS files are checked and both ports bound
(exclusively) before anything is announced or a worker process spawned; a failure stops what was
started and raises :class:`StartupError`, one line naming the port or the file.
"""
from __future__ import annotations

import asyncio
import logging
import signal
import socket
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .config import Settings
from .metrics import Metrics
from .startup import StartupError, bind_port, check_exposure, preflight  # noqa: F401 (StartupError: the API)
from .serving.localizer import Localizer
from .serving.pools import WorkerPools
from .serving.session_store import FileSessionStore
from .serving.sessions import SessionRegistry
from .vpr.images import set_decode_concurrency

if TYPE_CHECKING:  # imported where they are used: `vprloc --help` stays fast
    import uvicorn

    from .rpc.server import GrpcServer

log = logging.getLogger("vprloc")


class ServiceContext:
    def __init__(self, settings: Settings, executor_settings=None):
        from .auth import KeyStore, scope_allows
        from .db.engine import ensure_schema, make_engine, session_factory
        from .store import MapRegistry, ModelsStore

        import torch

        torch.set_num_threads(1)  # frames run in parallel on the worker pools; see techniques/droso.py
        self.settings = settings
        self.data_dir = Path(settings.data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.store = ModelsStore(self.data_dir)
        self.store.recover()
        self.registry = MapRegistry(self.store, capacity=settings.registry_capacity)
        self.database_url = settings.resolved_database_url
        from sqlalchemy.exc import OperationalError

        try:
            migrated = ensure_schema(self.database_url)  # an empty or older schema: to head, under the migration lock
        except OperationalError as exc:  # unreachable or unreadable now (a full disk): serve, and say so per call
            log.error("the database is unavailable at start (%s); calls that need it answer UNAVAILABLE / 503 "
                      "until it is back", type(exc.orig).__name__ if exc.orig is not None else "OperationalError")
            migrated = None
        if migrated:
            log.info("%s", migrated)
        self.engine = make_engine(self.database_url)
        self.db = session_factory(self.engine)
        from .db.live import server_id

        self.server_id = server_id()  # its rows in live_sessions (service.db.live)
        self.keys = KeyStore(self.db)
        self.scope_allows = scope_allows
        self.metrics = Metrics()
        self.sessions = SessionRegistry(settings.session_ttl_s, settings.max_sessions,
                                        store=self._session_store(settings),
                                        write_every=settings.session_write_every,
                                        candidates=settings.session_candidates)
        restored = self.sessions.restore()
        if restored:
            log.info("restored %d saved sessions", restored)
        set_decode_concurrency(settings.max_decodes)
        self.pools = WorkerPools(settings.technique_workers, settings.technique_queue,
                                 process_techniques=settings.process_techniques,
                                 processes=settings.technique_processes, data_dir=str(self.data_dir),
                                 max_frame_bytes=settings.max_frame_bytes, max_frame_pixels=settings.max_frame_pixels,
                                 max_batch=settings.max_batch, max_batch_delay_us=settings.max_batch_delay_us)
        from .api.uploads import UploadLimits
        from .jobs import ExecutorSettings

        self.upload_limits = UploadLimits()
        from .decoding import DecoderPool
        from .vpr.images import DECODE_BYTES_PER_PIXEL

        largest = max(settings.max_frame_pixels, self.upload_limits.max_image_pixels)
        self.decoders = DecoderPool(settings.decoder_processes, settings.decode_cpu_s, settings.decodes_per_key,
                                    memory_bytes=DECODE_BYTES_PER_PIXEL * largest + (64 << 20),
                                    inline_work=settings.decode_inline_work)
        self.executor_settings = executor_settings or ExecutorSettings()
        from .ops import OpsContext

        #: what the use cases (service.ops) work on: the front doors reach the store and the database through it
        self.ops = OpsContext(store=self.store, db=self.db, data_dir=self.data_dir,
                              default_techniques=tuple(settings.default_techniques),
                              max_attempts=self.executor_settings.max_attempts,
                              timeout_s=self.executor_settings.default_timeout_s,
                              session_ttl_s=settings.session_ttl_s, sessions_on=self.robots_on, registry=self.registry,
                              live=self.sessions)
        self.executor: Any = None  # a service.jobs executor once started (unless VPRLOC_JOBS_EMBEDDED=0)
        self.localizer = Localizer(self.registry, self.sessions, self.pools, self.metrics,
                                   settings.max_frame_bytes, settings.max_frame_pixels, decoders=self.decoders)
        self.grpc: GrpcServer | None = None
        self.http: uvicorn.Server | None = None
        self.tls = None  # service.tls.ServerTLS once started over TLS
        self.started = False
        self.draining = False
        self.maps_ready = False  # the served maps are loaded and warmed: readiness (service.api health)
        self.maps_pending: list[str] = []
        self.preload_passes = 0  # attempts to load the pending maps so far
        self.grpc_port: int | None = None
        self.http_port: int | None = None

    def _session_store(self, settings: Settings):
        """The file store in the data dir (one server), or the shared Redis store (replicas)."""
        if not settings.session_store:
            return FileSessionStore(self.sessions_dir)
        from .serving.redis_store import load_secret, open_store
        from .serving.sessions import SessionStoreUnavailable

        try:
            secret = load_secret(self.data_dir, settings.session_store_secret)
            return open_store(settings.session_store, prefix=settings.session_store_prefix,
                              lease_ms=settings.session_lease_ms, ttl_s=settings.session_ttl_s, secret=secret)
        except OSError as exc:
            raise StartupError(f"--session-store: the data dir's session_store.key: {exc.strerror}") from None
        except (ValueError, SessionStoreUnavailable) as exc:
            raise StartupError(f"--session-store: {exc}") from None

    @property
    def sessions_dir(self) -> Path:
        return self.data_dir / "sessions"

    def verify_key(self, token: str):
        return self.keys.verify(token)

    def _job_finished(self, job) -> None:
        """Executor hook: a map whose new version was trained swaps it in for new sessions."""
        from .db.models import JobStatus
        from .jobs.worker import KINDS

        if job.kind in KINDS and KINDS[job.kind].writes_version and job.status == JobStatus.SUCCEEDED:
            try:
                self.registry.refresh(job.params["map"])
            except Exception:  # the registry records why; serving keeps the old version
                log.exception("loading map %s after training failed", job.params.get("map"))

    async def start(self, grpc_port: int | None = None, http_port: int | None = None) -> None:
        """Bind both ports, then start the worker processes, gRPC, HTTP and the job executor. On any
        failure what was started is stopped (sessions are not saved: nothing was served) and the
        error raised; a port in use or a bad TLS file is a :class:`StartupError`."""
        import ssl

        import uvicorn

        from .api import create_app
        from .web import mount_dashboard
        from .rpc.server import GrpcServer

        s = self.settings
        grpc_port = s.grpc_port if grpc_port is None else grpc_port
        http_port = s.http_port if http_port is None else http_port
        http_sockets: list[socket.socket] = []
        try:
            tls = self.tls = check_exposure(s)
            if grpc_port and grpc_port == http_port:
                raise StartupError(f"--grpc-port and --http-port are both {grpc_port}: give them different ports")
            http_sockets = bind_port(s.host, http_port, "HTTP", "--http-port", keep=True)
            self.grpc = GrpcServer(s, self.localizer, verify=self.verify_key, scope_allows=self.scope_allows,
                                   maps=self.store.list_maps, tls=tls)
            try:
                self.grpc_port = self.grpc.bind(s.host, grpc_port)
            except OSError:
                bind_port(s.host, grpc_port, "gRPC", "--grpc-port")  # raises naming the port when it is taken
                raise StartupError(f"cannot bind gRPC to {s.host}:{grpc_port}") from None
            await self.pools.start_processes()  # technique worker processes up before the first robot
            self.decoders.start()  # decoder processes spawn in their own threads
            await self.grpc.start(s.host, self.grpc_port, serving=False)
            app = create_app(self)
            mount_dashboard(app, self)
            ssl_options: dict[str, Any] = {}
            if tls is not None:
                ssl_options = {"ssl_certfile": str(tls.cert_file), "ssl_keyfile": str(tls.key_file),
                               "ssl_ca_certs": str(tls.client_ca_file) if tls.mutual else None,
                               "ssl_cert_reqs": ssl.CERT_REQUIRED if tls.mutual else ssl.CERT_NONE}
            from .api.http_server import install_log_throttles, throttled_exception_handler, uvicorn_options

            asyncio.get_running_loop().set_exception_handler(throttled_exception_handler())  # accept errors (EMFILE)
            config = uvicorn.Config(app, host=s.host, port=http_port, log_level="warning", lifespan="off",
                                    **uvicorn_options(s), **ssl_options)
            install_log_throttles()
            self.http = uvicorn.Server(config)
            self._http_task = asyncio.create_task(self.http.serve(sockets=http_sockets))
            while not self.http.started:
                if self._http_task.done():
                    self._http_task.result()  # raises the start error
                    raise StartupError("the HTTP server exited at start")
                await asyncio.sleep(0.02)
            self.http_port = self.http.servers[0].sockets[0].getsockname()[1]
            if self.executor_settings.embedded:
                from .ops.jobs import make_executor

                # started once gRPC is up; workers are spawned (never forked) so serving latency holds;
                # with the Ray executor each worker is a Ray driver (this process never connects to Ray)
                self.executor = make_executor(self.database_url, self.data_dir, self.executor_settings,
                                              on_finished=self._job_finished)
                self.executor.start()
        except BaseException:
            await self._abort_start(http_sockets)
            raise
        self._failed_versions: dict[str, int] = {}
        self._preload_task = asyncio.create_task(self._preload_maps())
        self._watch_task = asyncio.create_task(self._watch_versions())
        self._checkpoint_task = asyncio.create_task(self._checkpoint_sessions())
        self._loop_task = asyncio.create_task(self.metrics.watch_loop())  # vprloc_event_loop_lag_seconds
        self.metrics.watch_gc()
        self._sessions_changed = asyncio.Event()
        loop = asyncio.get_running_loop()

        def opened() -> None:  # from any thread: publish the sessions now
            loop.call_soon_threadsafe(self._sessions_changed.set)

        self.sessions.on_open = opened
        self._publish_task = asyncio.create_task(self._publish_sessions())
        self.started = True
        log.info("HTTP listening on %s://%s:%s", self.http_scheme, s.host, self.http_port)

    @property
    def http_scheme(self) -> str:
        return "http" if getattr(self, "tls", None) is None else "https"

    async def _abort_start(self, http_sockets: list[socket.socket]) -> None:
        """Undo a start that failed part-way: nothing stays bound, running or spawned."""
        if self.executor is not None:
            await asyncio.to_thread(self.executor.stop)
            self.executor = None
        task = getattr(self, "_http_task", None)
        if self.http is not None and task is not None and not task.done():
            self.http.should_exit = True
            try:
                await asyncio.wait_for(task, 10)
            except BaseException:  # already failing: the original error is the one to report
                pass
        if self.grpc is not None:
            await self.grpc.server.stop(None)
        for sock in http_sockets:
            sock.close()
        self.pools.shutdown()
        await asyncio.to_thread(self.decoders.close)
        self.engine.dispose()

    async def _preload_maps(self) -> None:
        """Load and warm the served maps (``serve_maps``; default every map with a ready version, at
        most ``registry_capacity``), then report ready on gRPC health and ``/api/v1/health/ready``. A
        named map that does not load is retried every ``version_watch_s`` (the server stays not
        ready); in the default mode a map without a loadable version is skipped."""
        named = list(self.settings.serve_maps)
        names = named or sorted(await asyncio.to_thread(self.store.list_maps))
        loaded = 0
        self.maps_pending = list(names)
        while self.maps_pending:
            for name in list(self.maps_pending):
                if not named and loaded >= self.settings.registry_capacity:
                    self.maps_pending.remove(name)
                    continue
                try:
                    await self.localizer.preload(name)
                    loaded += 1
                    self.maps_pending.remove(name)
                except Exception as exc:
                    if not named:
                        self.maps_pending.remove(name)
                        log.info("map %s not preloaded: %s", name, exc, extra={"map_id": name})
                    else:
                        log.warning("map %s does not load yet (%s); not ready", name, exc, extra={"map_id": name})
            self.preload_passes += 1
            if self.maps_pending:
                await asyncio.sleep(self.settings.version_watch_s)
        self.maps_ready = True
        if self.grpc is not None:
            await self.grpc.set_serving()
        self._ready_event().set()
        log.info("ready: %d maps loaded", loaded)

    def _ready_event(self) -> asyncio.Event:
        if getattr(self, "_ready", None) is None:
            self._ready = asyncio.Event()
        return self._ready

    async def wait_ready(self) -> None:
        """Until the served maps are loaded (readiness)."""
        await self._ready_event().wait()

    async def _watch_versions(self) -> None:
        """Swap in newer ready versions of loaded maps, however they were trained (a job of this
        server, `vprloc map train` on the data dir, a worker on another machine). Open streams keep the
        version they opened with; new sessions get the new one; a version that fails to load leaves
        the old one serving (the registry records why)."""
        from .store.errors import MapNotFound, VersionNotReady

        self._watch_errors: dict[str, str] = {}
        while True:
            await asyncio.sleep(self.settings.version_watch_s)
            for name in {loaded.map for loaded in self.registry.loaded()}:
                try:
                    before = self.registry.current_version(name)
                    newest = (await asyncio.to_thread(self.store.version_info, name)).version
                    if newest == before or newest == self._failed_versions.get(name):
                        continue
                    await asyncio.to_thread(self.registry.refresh, name)
                    after = self.registry.current_version(name)
                    if after == before:  # the newer version did not load: don't retry it every tick
                        self._failed_versions[name] = newest
                        log.warning("map %s v%s failed to load; v%s keeps serving: %s", name, newest, before,
                                    self.registry.last_error(name), extra={"map_id": name})
                    else:
                        log.info("map %s now serves version %s", name, after, extra={"map_id": name})
                except (MapNotFound, VersionNotReady) as exc:  # deleted behind this server's back
                    why = f"map '{name}' was deleted from the store ({exc}); this server no longer serves it"
                    self.registry.forget(name, why)
                    self._watch_errors.pop(name, None)
                    log.warning("%s: new sessions and open streams on it answer NOT_FOUND", why,
                                extra={"map_id": name})
                except Exception as exc:  # said once per distinct failure, not on every tick
                    said = f"{type(exc).__name__}: {exc}"
                    if self._watch_errors.get(name) != said:
                        self._watch_errors[name] = said
                        log.error("checking map %s for a new version failed (%s); retrying every %g s quietly",
                                  name, said, self.settings.version_watch_s, extra={"map_id": name})
                else:
                    self._watch_errors.pop(name, None)

    async def _publish_sessions(self) -> None:
        """Keep this server's live sessions in the database (:mod:`service.db.live`): on every opened
        session at once, and every few seconds (their heartbeat), so that a delete through any door —
        the local ``vprloc map delete``, another replica's API — refuses a version a robot is on."""
        from .db import live

        from concurrent.futures import ThreadPoolExecutor

        interval = min(self.settings.version_watch_s, 10.0)
        failing = False
        loop = asyncio.get_running_loop()
        # a thread of its own: map loads and warm-ups on the default executor never delay a heartbeat
        writer = ThreadPoolExecutor(1, thread_name_prefix="live-sessions")
        while True:
            self._sessions_changed.clear()
            rows = [(s.robot, s.map_id, s.map_version, s.last_seen) for s in self.sessions.list()]
            try:
                await loop.run_in_executor(writer, live.publish, self.db, self.server_id, rows,
                                           self.settings.session_ttl_s)
                if failing:
                    log.info("publishing the live sessions to the database works again")
                failing = False
            except Exception as exc:
                if not failing:  # once, not every interval
                    log.warning("publishing the live sessions to the database failed (%s); until it works, "
                                "deletes through other doors do not see this server's robots", type(exc).__name__)
                failing = True
            try:
                await asyncio.wait_for(self._sessions_changed.wait(), interval)
            except TimeoutError:
                pass

    def robots_on(self, map_name: str, version: int) -> list[str]:
        """The robots on ``map_name`` v``version``: this server's sessions and every other server's
        published ones (what a delete through this server's API refuses on)."""
        from .db import live

        mine = {s.robot for s in self.sessions.list() if s.map_id == map_name and s.map_version == version}
        try:
            others = live.robots_on(self.db, map_name, version, exclude_server=self.server_id)
        except Exception:  # the database is down: the delete itself will say so
            others = []
        return sorted(mine | set(others))

    async def _checkpoint_sessions(self) -> None:
        """Every ``session_checkpoint_s``, write the sessions that changed (in a thread: the loop
        never waits on the disk; each tick's writes stop starting after one interval, the rest
        follow on the next tick), so a crash costs a robot at most a few seconds of sequence state."""
        interval = self.settings.session_checkpoint_s
        if self.sessions.store.lease_ms:  # renews the leases of streaming sessions well before they lapse
            interval = min(interval, self.sessions.store.lease_ms / 3000)
        while True:
            await asyncio.sleep(interval)
            try:
                with self.metrics.checkpoint_seconds.time():
                    await asyncio.to_thread(self.sessions.checkpoint, interval)
            except Exception:
                log.exception("checkpointing sessions failed; retrying in %g s", interval)

    async def stop(self) -> None:
        """Graceful: gRPC drains first (accepted frames answered), sessions are saved, HTTP stops."""
        self.draining = True
        for task in (getattr(self, "_watch_task", None), getattr(self, "_checkpoint_task", None),
                     getattr(self, "_preload_task", None), getattr(self, "_publish_task", None),
                     getattr(self, "_loop_task", None)):
            if task is not None:
                task.cancel()
        self.metrics.unwatch_gc()
        if self.executor is not None:
            await asyncio.to_thread(self.executor.stop)  # running jobs are requeued for the next start
            self.executor = None
        if self.grpc is not None:
            await self.grpc.stop()
        saved = await asyncio.to_thread(self.sessions.checkpoint)  # waits for a tick's checkpoint in flight
        log.info("saved %d sessions", saved)
        from .db import live

        try:
            await asyncio.to_thread(live.withdraw, self.db, self.server_id)
        except Exception as exc:  # they stop counting once their heartbeat is stale
            log.warning("withdrawing the live sessions from the database failed (%s)", type(exc).__name__)
        if self.http is not None:
            self.http.should_exit = True
            await self._http_task
        self.pools.shutdown()
        await asyncio.to_thread(self.decoders.close)
        self.engine.dispose()
        self.started = False


async def _freeze_when_ready(ctx: ServiceContext) -> None:
    """Once the served maps are loaded, take what this process holds out of the garbage collector's
    full passes (:mod:`service.heap`: those passes stalled every robot for ~270 ms twice a minute)."""
    from .heap import freeze_startup_heap

    await ctx.wait_ready()
    log.info("garbage collector: %d start-up objects frozen", freeze_startup_heap())


async def serve(settings: Settings, ready_message: bool = True, executor_settings=None) -> None:
    preflight(settings)  # ServiceContext.start binds for real (and checks again)
    ctx = ServiceContext(settings, executor_settings)
    await ctx.start()
    if ready_message:
        tls = "" if ctx.tls is None else " (mutual TLS)" if ctx.tls.mutual else " (TLS)"
        print(f"vprloc serving: gRPC {settings.host}:{ctx.grpc_port}{tls}, HTTP {ctx.http_scheme}://{settings.host}:"
              f"{ctx.http_port} (data in {ctx.data_dir})", flush=True)
    freeze = asyncio.create_task(_freeze_when_ready(ctx))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    freeze.cancel()
    print("vprloc: shutting down (draining streams)", flush=True)
    await ctx.stop()
