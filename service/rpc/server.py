"""The gRPC server: a thin ``vprloc.v1.Localization`` servicer over :class:`service.serving.localizer.Localizer`.

- **Auth** (:class:`AuthInterceptor`): ``authorization: Bearer <key>`` metadata is checked before a
  handler runs (so a stream reads nothing without a valid key); robot scope or higher. Health checks
  and reflection are open. The verified key travels to the handler as a :class:`Caller` in a context
  variable set around the handler (:func:`current_caller`); with auth off every caller is the local
  admin (:data:`service.auth.AUTH_DISABLED`). A verified key is cached for ``key_cache_s``; an open
  stream re-checks its key every half of that, so a revoked key's streams end with UNAUTHENTICATED
  within ``key_cache_s`` of the revocation (new calls too).
- **Ownership**: a session belongs to the key that opened it; another non-admin key gets
  PERMISSION_DENIED for opening, resuming, resetting or reading it (see service.serving.sessions).
- **Bounds per key**: at most ``max_streams_per_key`` concurrent Localize streams and LocalizeOnce
  calls per key (RESOURCE_EXHAUSTED beyond), counted before anything is read; a stream that sends
  no message for ``stream_idle_s`` (OpenSession included) ends with DEADLINE_EXCEEDED. A stream
  holds its session from the moment it opens it, so an open stream's session is never evicted.
- **Streams**: the first message opens the session; frames are read by a separate task into a small
  mailbox of ``mailbox_depth`` frames. When a newer frame arrives and the mailbox is full, the oldest
  waiting frame is dropped (the newest frame wins), counted, and reported in the next answer: server
  memory per stream is bounded whatever the client's rate. A frame that waited longer than
  ``max_frame_age_ms`` for the technique workers gets a ``STALE`` error answer instead of a late match
  (under overload the answered frames stay fresh rather than all frames queueing).
- **Errors**: a frame that cannot be used gets a ``FrameError`` answer and the stream goes on. A
  call that fails is answered by :class:`~service.rpc.errors.ErrorInterceptor` from the one table
  :data:`service.errors.ERRORS` (the HTTP API uses the same): an unknown map or version is NOT_FOUND,
  a map still training FAILED_PRECONDITION, bad options INVALID_ARGUMENT, too many sessions
  RESOURCE_EXHAUSTED, a server fault INTERNAL with an error id (details in the log). Names in an
  OpenSession are checked for length before anything is looked up, and no status detail is longer
  than one bounded line.
- **Health**: the standard ``grpc.health.v1`` service, overall and per map (service name
  ``vprloc.map.<map>``), plus reflection; overall NOT_SERVING until the served maps are loaded
  (:meth:`GrpcServer.set_serving`) and again from the start of a drain; keepalive, message-size limits and
  ``maximum_concurrent_rpcs`` from the settings.
- **Graceful shutdown** (:meth:`GrpcServer.stop`): health goes NOT_SERVING, streams stop reading,
  answer the frames they already accepted and end with UNAVAILABLE ("reconnect to resume"), then the
  server stops.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import contextvars
import inspect
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Awaitable, Callable

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection

from ..auth import AUTH_DISABLED, KeyStoreUnavailable, Principal, well_formed
from ..errors import RequestRejected
from ..logs import Throttle
from ..serving.frames import FrameInput, FrameRejected
from ..serving.localizer import Localizer
from ..serving.sessions import SessionOptions
from ..store.models_store import MAP_NAME_PATTERN
from .errors import ErrorInterceptor, method_kinds
from .gen.vprloc.v1 import localization_pb2 as pb
from .gen.vprloc.v1 import localization_pb2_grpc as pb_grpc
from .poses import pose_message

log = logging.getLogger("vprloc.rpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Localization"].full_name
OPEN_METHODS = ("/grpc.health.v1.Health/", "/grpc.reflection.")
_rejections = Throttle(10.0)  # "frame rejected" lines, per error code
KEY_CACHE_S = 5.0  # default of Settings.key_cache_s: a revoked key stops working within this long


def map_health_name(map_id: str) -> str:
    return f"vprloc.map.{map_id}"


async def _always_valid() -> bool:
    return True


@dataclass(frozen=True)
class Caller:
    """The verified key of one call: who it is, and how to ask whether it is still valid."""

    principal: Principal
    #: re-checks the key (a cached answer no older than half the key cache's TTL); False once revoked
    still_valid: Callable[[], Awaitable[bool]] = _always_valid


#: The caller of the call being handled, set by the auth interceptor around the handler.
_CALLER: contextvars.ContextVar[Caller | None] = contextvars.ContextVar("vprloc_rpc_caller", default=None)
LOCAL_ADMIN = Caller(AUTH_DISABLED)


def current_caller() -> Caller | None:
    """The :class:`Caller` of the call being handled (None outside an authenticated call)."""
    return _CALLER.get()


def _with_caller(handler, caller: Caller, guard=None):
    """``handler`` with ``caller`` set in the context variable around its behaviour (and inside
    ``guard(context)``, an async context manager, when given). Each call runs in a task of its own,
    so the value is seen by this call (and tasks it starts) only."""
    guard = guard or (lambda context: contextlib.nullcontext())

    def unary_response(behavior):
        async def wrapped(request, context):
            _CALLER.set(caller)
            async with guard(context):
                return await behavior(request, context)
        return wrapped

    def stream_response(behavior):
        async def wrapped(request, context):
            _CALLER.set(caller)
            async with guard(context):
                result = behavior(request, context)
                if inspect.isasyncgen(result):
                    async for response in result:
                        yield response
                else:  # a handler writing with context.write
                    await result
        return wrapped

    kw = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(stream_response(handler.stream_stream), **kw)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(stream_response(handler.unary_stream), **kw)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(unary_response(handler.stream_unary), **kw)
    return grpc.unary_unary_rpc_method_handler(unary_response(handler.unary_unary), **kw)


class AuthInterceptor(grpc.aio.ServerInterceptor):
    """Rejects calls without a valid ``authorization: Bearer <key>`` of a sufficient scope, and keeps
    the server's concurrency for the calls that have one.

    - **Key checks off the event loop**: a key not in the cache is looked up on a small thread pool of
      its own, one lookup in flight per key however many calls present it, at most ``max_lookups``
      calls waiting on lookups at once, each at most ``verify_timeout_s``: a hung or failed database
      answers those calls UNAVAILABLE (logged once per interval) while every stream whose key is
      cached goes on; a malformed key is refused without a lookup.
    - **Open methods** (health, reflection) have ``max_open_calls`` concurrent calls of their own
      (RESOURCE_EXHAUSTED beyond), and a health watch or reflection stream ends after
      ``open_lifetime_s``: a flood of key-less streams cannot hold the server's calls.
    - **Authenticated calls** get ``max_calls`` concurrent calls; the gRPC server's own limit is
      the sum of the three, so neither of the others can take them.
    """

    def __init__(self, verify: Callable[[str], object | None], required_scope: str = "robot",
                 scope_allows: Callable[[str, str], bool] | None = None, cache_s: float = KEY_CACHE_S, *,
                 verify_timeout_s: float = 3.0, max_lookups: int = 64, lookup_threads: int = 4,
                 max_open_calls: int = 32, open_lifetime_s: float = 60.0, max_calls: int = 512):
        self.verify = verify
        self.required_scope = required_scope
        self.scope_allows = scope_allows or (lambda granted, required: True)
        self.cache_s = float(cache_s)
        self.verify_timeout_s = float(verify_timeout_s)
        self.max_lookups = int(max_lookups)
        self.max_open_calls = int(max_open_calls)
        self.open_lifetime_s = float(open_lifetime_s)
        self.max_calls = int(max_calls)
        self._cache: dict[str, tuple[float, object]] = {}
        self._checking: dict[str, asyncio.Future] = {}
        self._lookup_pool = ThreadPoolExecutor(max(1, int(lookup_threads)), thread_name_prefix="key-check")
        self.waiting = 0  # calls waiting on a key lookup
        self.open_calls = 0  # health / reflection calls running
        self.calls = 0  # authenticated calls running
        self._throttle = Throttle(10.0)

    def close(self) -> None:
        self._lookup_pool.shutdown(wait=False, cancel_futures=True)

    def _lookup(self, token: str) -> asyncio.Future:
        """The key store's answer for ``token``: one lookup in flight per key, on the lookup threads."""
        pending = self._checking.get(token)
        if pending is None:
            pending = asyncio.get_running_loop().run_in_executor(self._lookup_pool, self.verify, token)
            self._checking[token] = pending

            def done(fut, token=token):
                if self._checking.get(token) is fut:
                    del self._checking[token]
                if not fut.cancelled():
                    fut.exception()  # retrieved here: a failure is reported to each waiting call
            pending.add_done_callback(done)
        return pending

    async def _verified(self, token: str):
        """The key's answer from the key store, within ``verify_timeout_s``; KeyStoreUnavailable if
        it fails, hangs or too many calls wait on lookups already."""
        if self.waiting >= self.max_lookups:
            self._throttle.log(log, logging.WARNING, "busy", "%d calls wait on API key checks: refusing more "
                               "(UNAVAILABLE) until they finish", self.waiting)
            raise KeyStoreUnavailable("too many API key checks in flight")
        self.waiting += 1
        try:
            async with asyncio.timeout(self.verify_timeout_s):
                return await asyncio.shield(self._lookup(token))
        except TimeoutError:
            self._throttle.log(log, logging.WARNING, "timeout", "an API key check took longer than %g s (the "
                               "database hangs?): answering UNAVAILABLE", self.verify_timeout_s)
            raise KeyStoreUnavailable("the key check timed out") from None
        except Exception as exc:
            reason = str(getattr(exc, "orig", None) or exc).strip().splitlines()[:1]
            self._throttle.log(log, logging.WARNING, "failed", "an API key check failed (%s: %s): answering "
                               "UNAVAILABLE", type(exc).__name__, reason[0] if reason else "")
            raise KeyStoreUnavailable(f"the key check failed: {type(exc).__name__}") from exc
        finally:
            self.waiting -= 1

    async def _principal(self, token: str):
        now = time.monotonic()
        hit = self._cache.get(token)
        if hit and now - hit[0] < self.cache_s:
            return hit[1]
        if not well_formed(token):
            return None  # no lookup for what cannot be a key
        principal = await self._verified(token)
        if principal is not None:
            self._cache[token] = (time.monotonic(), principal)
        else:
            self._cache.pop(token, None)
        return principal

    async def still_valid(self, token: str) -> bool:
        """Whether ``token`` still verifies: the cached answer if at most half the TTL old, else the
        key store, off the event loop and once for all the streams of that key. A failing key
        store (database down) keeps open streams going: it is not a revocation."""
        hit = self._cache.get(token)
        if hit and time.monotonic() - hit[0] < self.cache_s / 2:
            return True
        try:
            async with asyncio.timeout(self.verify_timeout_s):  # a hung database is not a revocation either
                principal = await asyncio.shield(self._lookup(token))
        except Exception as exc:
            self._throttle.log(log, logging.WARNING, "recheck", "re-checking an API key failed (%s); its open "
                               "streams go on", type(exc).__name__)
            return True
        if principal is None:
            self._cache.pop(token, None)
            return False
        self._cache[token] = (time.monotonic(), principal)
        return True

    async def intercept_service(self, continuation, details):
        if details.method.startswith(OPEN_METHODS):
            handler = await continuation(details)
            return None if handler is None else self._open_handler(handler)
        metadata = {k.lower(): v for k, v in (details.invocation_metadata or ())}
        header = metadata.get("authorization", "")
        code, message = None, None
        if not header:
            code, message = grpc.StatusCode.UNAUTHENTICATED, "missing 'authorization: Bearer <key>' metadata"
        elif not header.startswith("Bearer ") or not header[7:].strip():
            code, message = grpc.StatusCode.UNAUTHENTICATED, "authorization metadata must be 'Bearer <key>'"
        else:
            token = header[7:].strip()
            principal = await self._principal(token)  # KeyStoreUnavailable: UNAVAILABLE (ErrorInterceptor)
            if principal is None:
                code, message = grpc.StatusCode.UNAUTHENTICATED, "invalid or revoked API key"
            elif not self.scope_allows(getattr(principal, "scope", ""), self.required_scope):
                code, message = grpc.StatusCode.PERMISSION_DENIED, f"key scope lacks '{self.required_scope}'"
        handler = await continuation(details)
        if handler is None:
            return handler
        if code is None:
            return _with_caller(handler, Caller(principal, lambda: self.still_valid(token)), self._counted)
        return _aborting_handler(handler, code, message)

    @contextlib.asynccontextmanager
    async def _counted(self, context):
        """One authenticated call: refused RESOURCE_EXHAUSTED beyond ``max_calls``."""
        if self.calls >= self.max_calls:
            self._throttle.log(log, logging.WARNING, "calls", "the server holds its maximum of %d calls: "
                               "refusing more (RESOURCE_EXHAUSTED)", self.max_calls)
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                f"the server holds its maximum of {self.max_calls} calls; try again later")
        self.calls += 1
        try:
            yield
        finally:
            self.calls -= 1

    def _open_handler(self, handler):
        """A health or reflection handler under the open methods' own cap and lifetime."""
        interceptor = self

        async def enter(context) -> None:
            if interceptor.open_calls >= interceptor.max_open_calls:
                interceptor._throttle.log(log, logging.WARNING, "open", "%d health/reflection calls open: "
                                          "refusing more (RESOURCE_EXHAUSTED)", interceptor.open_calls)
                await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                    f"at most {interceptor.max_open_calls} health and reflection calls at once; "
                                    "try again later")
            interceptor.open_calls += 1

        lifetime = self.open_lifetime_s
        ended = f"health and reflection streams end after {lifetime:g} s; open another"

        def coroutine(behavior):  # unary answers, and Health.Watch (it writes with context.write)
            async def wrapped(request, context):
                await enter(context)
                try:
                    async with asyncio.timeout(lifetime):
                        return await behavior(request, context)
                except TimeoutError:
                    await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, ended)
                finally:
                    interceptor.open_calls -= 1
            return wrapped

        def generator(behavior):  # reflection: a stream of requests, answered one by one
            async def wrapped(request_iterator, context):
                await enter(context)
                try:
                    async for response in behavior(_until(request_iterator, time.monotonic() + lifetime), context):
                        yield response
                finally:
                    interceptor.open_calls -= 1
            return wrapped

        def wrap(behavior):
            if behavior is None:
                return None
            if inspect.isasyncgenfunction(behavior):
                return generator(behavior)
            if inspect.iscoroutinefunction(behavior):
                return coroutine(behavior)
            return behavior

        return handler._replace(unary_unary=wrap(handler.unary_unary), unary_stream=wrap(handler.unary_stream),
                                stream_unary=wrap(handler.stream_unary), stream_stream=wrap(handler.stream_stream))


async def _until(request_iterator, deadline: float):
    """The requests of ``request_iterator`` until ``deadline`` (monotonic): then the request stream ends."""
    iterator = request_iterator.__aiter__()
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        try:
            async with asyncio.timeout(remaining):
                request = await iterator.__anext__()
        except (StopAsyncIteration, TimeoutError):
            return
        yield request


def _aborting_handler(handler, code, message):
    async def abort_unary(request, context):
        await context.abort(code, message)

    async def abort_stream(request_iterator, context):
        await context.abort(code, message)
        yield  # pragma: no cover - makes this an async generator

    async def abort_unary_stream(request, context):
        await context.abort(code, message)
        yield  # pragma: no cover

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort_stream)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort_unary_stream)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort_unary)
    return grpc.unary_unary_rpc_method_handler(abort_unary)


def _frame_input(frame: pb.Frame, received: float, max_age_s: float = 0.0) -> FrameInput:
    which = frame.WhichOneof("image")
    deadline = received + max_age_s if max_age_s > 0 else None
    if which == "raw":
        return FrameInput(frame.seq, raw=(frame.raw.width, frame.raw.height, frame.raw.data), received=received,
                          deadline=deadline, sent_at=frame.timestamp)
    return FrameInput(frame.seq, encoded=frame.encoded if which == "encoded" else b"", received=received,
                      deadline=deadline, sent_at=frame.timestamp)


def _options(open_msg: pb.OpenSession) -> SessionOptions:
    o = open_msg.options
    return SessionOptions(tuple(o.techniques), float(o.latency_budget_ms), o.method or "a_music")


def _session_info(session, resumed: bool = False) -> pb.SessionInfo:
    info = session.info()
    return pb.SessionInfo(
        session_id=info["session_id"], robot_id=info["robot_id"], map_id=info["map_id"],
        map_version=info["map_version"], n_places=info["n_places"], techniques=info["techniques"],
        active=info["active"], resumed=resumed, frames=info["frames"], dropped_frames=info["dropped_frames"],
        method=info["method"], latency_budget_ms=info["latency_budget_ms"], last_seen=info["last_seen"],
    )


def _match(answer: dict) -> pb.Match:
    match = pb.Match(**{k: answer[k] for k in (
        "seq", "place_index", "place_name", "confidence", "technique", "active", "reselected", "reliable",
        "latency_ms", "failed", "dropped_before")})
    if answer.get("pose") is not None:  # the matched place's pose, when the map's places have poses
        match.pose.CopyFrom(pose_message(answer["pose"]))
    return match


class Mailbox:
    """Frames waiting for a stream's processor: at most ``depth``; the oldest is dropped on overflow."""

    def __init__(self, depth: int):
        self.frames: collections.deque = collections.deque()
        self.depth = depth
        self.dropped = 0
        self.closed = False
        self._event = asyncio.Event()

    def put(self, item) -> None:
        if self.closed:  # after a drain, a revocation or an idle close nothing more is accepted
            return
        if len(self.frames) >= self.depth:
            self.frames.popleft()
            self.dropped += 1
        self.frames.append(item)
        self._event.set()

    def close(self, discard: bool = False) -> None:
        """No more frames; with ``discard`` the waiting ones are dropped unanswered too."""
        self.closed = True
        if discard:
            self.frames.clear()
        self._event.set()

    async def get(self):
        """The next frame, or None once closed and empty."""
        while not self.frames:
            if self.closed:
                return None
            self._event.clear()
            await self._event.wait()
        return self.frames.popleft()

    def take_dropped(self) -> int:
        n, self.dropped = self.dropped, 0
        return n


class LocalizationServicer(pb_grpc.LocalizationServicer):
    def __init__(self, localizer: Localizer, mailbox_depth: int = 1, max_frame_age_ms: float = 0.0, *,
                 auth: bool = True, max_streams_per_key: int = 16, stream_idle_s: float = 30.0,
                 key_cache_s: float = KEY_CACHE_S):
        self.localizer = localizer
        self.mailbox_depth = mailbox_depth
        self.max_frame_age_s = max_frame_age_ms / 1e3  # streams only: a unary call's frame is answered however late
        self.auth = auth
        self.max_streams_per_key = int(max_streams_per_key)
        self.stream_idle_s = float(stream_idle_s)  # 0: never
        self.key_check_s = float(key_cache_s) / 2
        self.draining = asyncio.Event()
        self._streams: set[Mailbox] = set()
        self._calls_per_key: collections.Counter = collections.Counter()

    async def _caller(self, context) -> Caller:
        caller = current_caller()
        if caller is not None:
            return caller
        if not self.auth:
            return LOCAL_ADMIN
        # auth is on but the interceptor did not hand a verified key over: refuse, never guess
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, "no verified API key for this call")
        raise AssertionError("context.abort returns by raising")

    async def _take_slot(self, caller: Caller, context) -> int:
        """Count one more localization call of the caller's key (no await between check and count)."""
        key_id = caller.principal.key_id
        if self._calls_per_key[key_id] >= self.max_streams_per_key:
            log.info("key %s refused a stream: %d open", caller.principal.prefix or "-", self._calls_per_key[key_id])
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                f"API key {caller.principal.prefix or '-'} has its maximum of "
                                f"{self.max_streams_per_key} open streams; close one before opening another")
        self._calls_per_key[key_id] += 1
        return key_id

    def _free_slot(self, key_id: int) -> None:
        self._calls_per_key[key_id] -= 1
        if self._calls_per_key[key_id] <= 0:
            del self._calls_per_key[key_id]

    async def _open(self, open_msg: pb.OpenSession, context, caller: Caller, hold: bool = False):
        """Open or resume the session; the store's and the sessions' errors are answered by the
        :class:`~service.rpc.errors.ErrorInterceptor` from :data:`service.errors.ERRORS`."""
        problem = _open_problem(open_msg)
        if problem:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, problem)
        return await self.localizer.open(open_msg.robot_id, open_msg.map_id, open_msg.map_version,
                                         _options(open_msg), reset=open_msg.reset, caller=caller.principal,
                                         hold=hold)

    async def Localize(self, request_iterator, context):
        if self.draining.is_set():
            await context.abort(grpc.StatusCode.UNAVAILABLE, "server is shutting down; reconnect to resume")
        caller = await self._caller(context)
        key_id = await self._take_slot(caller, context)
        try:
            async for response in self._localize(request_iterator, context, caller):
                yield response
        finally:
            self._free_slot(key_id)

    def _idle_message(self, what: str) -> str:
        return f"no {what} for {self.stream_idle_s:g} s: stream closed; reconnect to resume the session"

    async def _localize(self, request_iterator, context, caller: Caller):
        try:
            async with asyncio.timeout(self.stream_idle_s or None):
                first = await request_iterator.__anext__()
        except StopAsyncIteration:
            return
        except TimeoutError:
            first = None
        if first is None:
            await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, self._idle_message("OpenSession"))
        if first.WhichOneof("msg") != "open":
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the first message must be OpenSession")
        session, loaded, resumed = await self._open(first.open, context, caller, hold=True)
        metrics = self.localizer.metrics
        ids = {"robot_id": session.robot, "session_id": session.session_id, "map_id": session.map_id,
               "map_version": session.map_version}
        mailbox = Mailbox(self.mailbox_depth)
        self._streams.add(mailbox)
        metrics.open_streams.inc()
        loop = asyncio.get_running_loop()
        protocol_error: list[str] = []
        ended: list[tuple[grpc.StatusCode, str]] = []  # why the guard closed the stream
        activity = {"last": loop.time(), "busy": False}

        async def reader():
            try:
                async for req in request_iterator:
                    if self.draining.is_set():
                        break
                    if req.WhichOneof("msg") != "frame":
                        protocol_error.append("OpenSession may only be the first message")
                        break
                    activity["last"] = loop.time()
                    mailbox.put(_frame_input(req.frame, time.perf_counter(), self.max_frame_age_s))
            except RequestRejected as exc:  # a message that does not decode: the stream ends INVALID_ARGUMENT
                protocol_error.append(exc.message)
            except (asyncio.CancelledError, grpc.aio.AioRpcError):
                pass
            finally:
                mailbox.close()

        async def guard():
            """Closes the stream when it idles for stream_idle_s or its key is revoked."""
            next_check = loop.time() + self.key_check_s
            while not mailbox.closed:
                now = loop.time()
                wake = next_check
                if self.stream_idle_s:
                    idle_at = now + self.stream_idle_s if activity["busy"] else activity["last"] + self.stream_idle_s
                    if idle_at <= now:
                        ended.append((grpc.StatusCode.DEADLINE_EXCEEDED, self._idle_message("frame")))
                        mailbox.close()
                        return
                    wake = min(wake, idle_at)
                await asyncio.sleep(max(0.0, wake - now))
                if loop.time() >= next_check and not mailbox.closed:
                    next_check = loop.time() + self.key_check_s
                    if not await caller.still_valid():
                        ended.append((grpc.StatusCode.UNAUTHENTICATED,
                                      f"API key {caller.principal.prefix or '-'} was revoked: stream closed"))
                        mailbox.close(discard=True)
                        return

        tasks = []
        try:
            log.info("stream opened%s", " (resumed)" if resumed else "", extra=ids)
            yield pb.LocalizeResponse(session=_session_info(session, resumed))
            tasks = [asyncio.create_task(reader()), asyncio.create_task(guard())]
            while True:
                frame = await mailbox.get()
                if frame is None or ended:
                    break
                dropped = mailbox.take_dropped()
                if dropped:
                    session.dropped += dropped
                    metrics.dropped.labels(session.map_id).inc(dropped)
                activity["busy"] = True
                try:
                    answer = await self.localizer.process(session, loaded, frame, dropped_before=dropped)
                    response = pb.LocalizeResponse(match=_match(answer))
                except FrameRejected as exc:
                    # STALE comes in bursts under overload: not a line per frame at the default level
                    # and a key sending bad frames by the thousand writes a line per interval, not per frame
                    _rejections.log(log, logging.DEBUG if exc.code == "STALE" else logging.INFO, exc.code,
                                    "frame rejected: %s", exc.message, extra=ids)
                    response = pb.LocalizeResponse(error=pb.FrameError(seq=frame.seq, code=exc.code,
                                                                       message=exc.message, dropped_before=dropped))
                finally:
                    activity["busy"], activity["last"] = False, loop.time()
                if ended and ended[0][0] == grpc.StatusCode.UNAUTHENTICATED:
                    break  # revoked while this frame was scored: its answer is not sent
                yield response
            if ended:
                log.info("stream ended: %s", ended[0][1], extra=ids)
                await context.abort(*ended[0])
            if protocol_error:
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, protocol_error[0])
            if self.draining.is_set():
                await context.abort(grpc.StatusCode.UNAVAILABLE, "server is shutting down; reconnect to resume")
        finally:
            for task in tasks:
                task.cancel()
            mailbox.close()
            self._streams.discard(mailbox)
            self.localizer.sessions.release(session)
            metrics.open_streams.dec()
            log.info("stream closed", extra={**ids, "frames": session.frames, "dropped": session.dropped})

    async def LocalizeOnce(self, request, context):
        caller = await self._caller(context)
        key_id = await self._take_slot(caller, context)
        try:
            session, loaded, _ = await self._open(request.open, context, caller, hold=True)
            try:
                answer = await self.localizer.process(session, loaded,
                                                      _frame_input(request.frame, time.perf_counter()))
                return pb.LocalizeResponse(match=_match(answer))
            except FrameRejected as exc:
                return pb.LocalizeResponse(error=pb.FrameError(seq=request.frame.seq, code=exc.code,
                                                               message=exc.message))
            finally:
                self.localizer.sessions.release(session)
        finally:
            self._free_slot(key_id)

    async def _session(self, request, context, reset: bool):
        caller = await self._caller(context)
        sessions = self.localizer.sessions  # SessionNotFound / SessionNotYours: answered from service.errors
        if reset:
            return _session_info(sessions.reset(request.robot_id, request.map_id, caller=caller.principal))
        return _session_info(sessions.get(request.robot_id, request.map_id, caller=caller.principal))

    async def GetSession(self, request, context):
        return await self._session(request, context, reset=False)

    async def ResetSession(self, request, context):
        return await self._session(request, context, reset=True)

    def begin_drain(self) -> None:
        """Stop reading new frames on every stream; accepted frames are still answered."""
        self.draining.set()
        for mailbox in list(self._streams):
            mailbox.close()


#: Longest robot id (the session registry's limit) and most techniques an OpenSession may name.
MAX_ROBOT_ID = 128
MAX_TECHNIQUES = 16


def _open_problem(open_msg: pb.OpenSession) -> str | None:
    """Why an OpenSession cannot be used as sent, checked before anything is looked up; None if it can.
    The client's strings are described (their length), never echoed."""
    map_id, robot_id, options = open_msg.map_id, open_msg.robot_id, open_msg.options
    if not map_id:
        return "OpenSession.map_id is required"
    if not MAP_NAME_PATTERN.match(map_id):
        return (f"OpenSession.map_id is not a map name ({len(map_id)} characters): map names are 1 to 64 "
                "lower-case letters, digits, '_', '.' or '-', starting with a letter or digit")
    if not robot_id:
        return "OpenSession.robot_id is required"
    if len(robot_id) > MAX_ROBOT_ID:
        return f"OpenSession.robot_id is {len(robot_id)} characters long; at most {MAX_ROBOT_ID}"
    if len(options.techniques) > MAX_TECHNIQUES or any(len(t) > 64 for t in options.techniques):
        return f"OpenSession.options.techniques: at most {MAX_TECHNIQUES} technique names of at most 64 characters"
    if len(options.method) > 64:
        return f"OpenSession.options.method is {len(options.method)} characters long; at most 64"
    return None


class GrpcServer:
    """Owns the grpc.aio server, the health service and the servicer."""

    def __init__(self, settings, localizer: Localizer, verify=None, scope_allows=None,
                 maps: Callable[[], list] | None = None, tls=None):
        """``tls``: a :class:`service.tls.ServerTLS` (checked PEM material) to serve over TLS, mutual TLS
        when it carries a client CA; None: plaintext."""
        self.settings = settings
        self.localizer = localizer
        self.tls = tls
        interceptors: list[grpc.aio.ServerInterceptor] = []
        self.auth: AuthInterceptor | None = None
        lookups = 64  # calls waiting on key checks at most (AuthInterceptor.max_lookups)
        if settings.auth:
            if verify is None:
                raise ValueError("auth is on but no key verifier was given")
            self.auth = AuthInterceptor(verify, "robot", scope_allows, cache_s=settings.key_cache_s,
                                        verify_timeout_s=settings.key_check_timeout_s, max_lookups=lookups,
                                        max_open_calls=settings.max_open_rpcs,
                                        open_lifetime_s=settings.open_stream_lifetime_s,
                                        max_calls=settings.max_concurrent_rpcs)
            interceptors.append(self.auth)
        # The transport limit sits well above the frame limit, so an oversized frame gets a per-frame
        # TOO_LARGE answer and the stream goes on; only a message past twice the limit ends the stream.
        limit = 2 * settings.max_frame_bytes + 64 * 1024
        self.server = grpc.aio.server(
            # errors first: it answers the handlers' and the key check's exceptions from service.errors.ERRORS
            interceptors=[ErrorInterceptor(method_kinds(pb.DESCRIPTOR.services_by_name["Localization"])),
                          *interceptors],
            # the authenticated calls' share, the open methods' share and the calls waiting on a key check:
            # the interceptor keeps each within its own (so a key-less flood cannot take the robots' calls)
            maximum_concurrent_rpcs=settings.max_concurrent_rpcs + settings.max_open_rpcs + lookups,
            options=[
                ("grpc.max_receive_message_length", limit),
                ("grpc.max_send_message_length", 4 << 20),
                ("grpc.keepalive_time_ms", settings.keepalive_time_ms),
                ("grpc.keepalive_timeout_ms", settings.keepalive_timeout_ms),
                ("grpc.keepalive_permit_without_calls", 1),
                ("grpc.http2.min_ping_interval_without_data_ms", 5000),
                ("grpc.http2.max_pings_without_data", 0),
                # the port is this server's alone: with grpc's default SO_REUSEPORT a second server on
                # the same port would bind too and robots would reach either at random
                ("grpc.so_reuseport", 0),
            ],
        )
        self.servicer = LocalizationServicer(
            localizer, max_frame_age_ms=settings.max_frame_age_ms, auth=settings.auth,
            max_streams_per_key=settings.max_streams_per_key, stream_idle_s=settings.stream_idle_s,
            key_cache_s=settings.key_cache_s)
        pb_grpc.add_LocalizationServicer_to_server(self.servicer, self.server)
        self.health = health_aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
            self.server,
        )
        self._maps = maps or (lambda: [])
        self._health_task: asyncio.Task | None = None
        self.port: int | None = None

    def bind(self, host: str, port: int) -> int:
        """Bind the port (exclusively; over TLS when configured) without serving yet; returns the port.
        Raises ``OSError`` when it cannot be bound."""
        address = f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"
        try:
            if self.tls is None:
                bound = self.server.add_insecure_port(address)
            else:
                credentials = grpc.ssl_server_credentials(
                    [(self.tls.key_pem, self.tls.cert_pem)], root_certificates=self.tls.client_ca_pem,
                    require_client_auth=self.tls.mutual)
                bound = self.server.add_secure_port(address, credentials)
        except RuntimeError as exc:  # grpc: "Failed to bind to address ..."
            raise OSError(f"cannot bind gRPC to {address}") from exc
        if not bound:
            raise OSError(f"cannot bind gRPC to {address}")
        self.port = bound
        return bound

    async def start(self, host: str, port: int, serving: bool = True) -> int:
        """Serve; with ``serving=False`` the overall health stays NOT_SERVING until :meth:`set_serving`
        (a load balancer sends no robot before the maps are loaded)."""
        bound = self.port if self.port is not None else self.bind(host, port)
        await self.server.start()
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        await self.health.set("", status)
        await self.health.set(SERVICE_NAME, status)
        await self.refresh_map_health()
        self._health_task = asyncio.create_task(self._health_loop())
        log.info("gRPC listening on %s:%s%s", host, self.port,
                 "" if self.tls is None else " (mutual TLS)" if self.tls.mutual else " (TLS)")
        return bound

    async def set_serving(self) -> None:
        if not self.servicer.draining.is_set():
            await self.health.set("", health_pb2.HealthCheckResponse.SERVING)
            await self.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
            await self.refresh_map_health()

    async def refresh_map_health(self) -> None:
        registry = self.localizer.registry
        for map_id in self._maps():
            ready = False
            try:
                ready = bool(registry.ready(map_id))
            except Exception:  # a broken map is simply not ready
                ready = False
            status = health_pb2.HealthCheckResponse.SERVING if ready else health_pb2.HealthCheckResponse.NOT_SERVING
            await self.health.set(map_health_name(map_id), status)

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(5.0)
            try:
                await self.refresh_map_health()
            except Exception:
                log.exception("refreshing per-map health failed")

    async def stop(self, grace: float | None = None) -> None:
        """Graceful shutdown: NOT_SERVING, drain the streams, then stop."""
        grace = self.settings.shutdown_grace_s if grace is None else grace
        if self._health_task:
            self._health_task.cancel()
        await self.health.enter_graceful_shutdown()
        self.servicer.begin_drain()
        await self.server.stop(grace)
        if self.auth is not None:
            self.auth.close()
