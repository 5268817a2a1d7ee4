"""The ``vprloc.v1.Localization`` servicer: a thin layer over :class:`service.serving.localizer.Localizer`.

- **Ownership**: a session belongs to the key that opened it; another non-admin key gets
  PERMISSION_DENIED for opening, resuming, resetting or reading it (see service.serving.sessions).
- **Bounds per key**: at most ``max_streams_per_key`` concurrent Localize streams and LocalizeOnce
  calls per key (RESOURCE_EXHAUSTED beyond), counted before anything is read; a stream that sends
  no message for ``stream_idle_s`` (OpenSession included) ends with DEADLINE_EXCEEDED. A stream
  holds its session from the moment it opens it, so an open stream's session is never evicted.
- **Streams** (:class:`LocalizeStream`): the first message opens the session; frames are read by a
  separate task into a small mailbox of ``mailbox_depth`` frames. When a newer frame arrives and the
  mailbox is full, the oldest waiting frame is dropped (the newest frame wins), counted, and reported
  in the next answer: server memory per stream is bounded whatever the client's rate. A frame that
  waited longer than ``max_frame_age_ms`` for the technique workers gets a ``STALE`` error answer
  instead of a late match (under overload the answered frames stay fresh rather than all frames
  queueing).
- **Errors**: a frame that cannot be used gets a ``FrameError`` answer and the stream goes on. A
  call that fails is answered by :class:`~service.rpc.errors.ErrorInterceptor` from the one table
  :data:`service.errors.ERRORS` (the HTTP API uses the same): an unknown map or version is NOT_FOUND,
  a map still training FAILED_PRECONDITION, bad options INVALID_ARGUMENT, too many sessions
  RESOURCE_EXHAUSTED, a server fault INTERNAL with an error id (details in the log). Names in an
  OpenSession are checked for length before anything is looked up, and no status detail is longer
  than one bounded line.
- **Drain** (:meth:`LocalizationServicer.begin_drain`): streams stop reading, answer the frames they
  already accepted and end with UNAVAILABLE ("reconnect to resume").
"""
from __future__ import annotations

import asyncio
import collections
import logging
import time

import grpc

from ..errors import RequestRejected
from ..logs import Throttle
from ..serving.frames import FrameInput, FrameRejected
from ..serving.localizer import Localizer
from ..serving.sessions import Session, SessionOptions
from ..store.models_store import MAP_NAME_PATTERN
from .auth import KEY_CACHE_S, LOCAL_ADMIN, Caller, current_caller
from .gen.vprloc.v1 import localization_pb2 as pb
from .gen.vprloc.v1 import localization_pb2_grpc as pb_grpc
from .poses import pose_message

log = logging.getLogger("vprloc.rpc")
_rejections = Throttle(10.0)  # "frame rejected" lines, per error code
UNAVAILABLE_DRAINING = "server is shutting down; reconnect to resume"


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


class LocalizeStream:
    """One Localize stream once its session is open: a reader task fills the mailbox, a guard task
    closes the stream when it idles or its key is revoked, and :meth:`responses` answers the frames.

    The stream's named state: :attr:`ended` (why the guard closed it: a status and its message),
    :attr:`protocol_error` (a message the reader could not use), :attr:`last_activity` and
    :attr:`busy` (a frame being scored counts as activity)."""

    def __init__(self, servicer: "LocalizationServicer", requests, caller: Caller, session: Session, loaded):
        self.servicer = servicer
        self.requests = requests
        self.caller = caller
        self.session = session
        self.loaded = loaded
        self.mailbox = Mailbox(servicer.mailbox_depth)
        self.loop = asyncio.get_running_loop()
        self.ended: tuple[grpc.StatusCode, str] | None = None
        self.protocol_error: str | None = None
        self.last_activity = self.loop.time()
        self.busy = False
        self.ids = {"robot_id": session.robot, "session_id": session.session_id, "map_id": session.map_id,
                    "map_version": session.map_version}

    def _end(self, code: grpc.StatusCode, message: str, discard: bool = False) -> None:
        self.ended = (code, message)
        self.mailbox.close(discard=discard)

    async def read(self) -> None:
        """Frames from the client into the mailbox until the stream ends, a drain starts or a
        message cannot be used (:attr:`protocol_error`)."""
        servicer = self.servicer
        try:
            async for req in self.requests:
                if servicer.draining.is_set():
                    break
                if req.WhichOneof("msg") != "frame":
                    self.protocol_error = "OpenSession may only be the first message"
                    break
                self.last_activity = self.loop.time()
                self.mailbox.put(_frame_input(req.frame, time.perf_counter(), servicer.max_frame_age_s))
        except RequestRejected as exc:  # a message that does not decode: the stream ends INVALID_ARGUMENT
            self.protocol_error = exc.message
        except (asyncio.CancelledError, grpc.aio.AioRpcError):
            pass
        finally:
            self.mailbox.close()

    async def guard(self) -> None:
        """Closes the stream when it idles for ``stream_idle_s`` or its key is revoked."""
        servicer, loop, mailbox = self.servicer, self.loop, self.mailbox
        next_check = loop.time() + servicer.key_check_s
        while not mailbox.closed:
            now = loop.time()
            wake = next_check
            if servicer.stream_idle_s:
                idle_at = (now if self.busy else self.last_activity) + servicer.stream_idle_s
                if idle_at <= now:
                    self._end(grpc.StatusCode.DEADLINE_EXCEEDED, servicer.idle_message("frame"))
                    return
                wake = min(wake, idle_at)
            await asyncio.sleep(max(0.0, wake - now))
            if loop.time() >= next_check and not mailbox.closed:
                next_check = loop.time() + servicer.key_check_s
                if not await self.caller.still_valid():
                    self._end(grpc.StatusCode.UNAUTHENTICATED,
                              f"API key {self.caller.principal.prefix or '-'} was revoked: stream closed",
                              discard=True)
                    return

    async def answer(self, frame: FrameInput) -> pb.LocalizeResponse:
        """The answer to one frame: its match, or a ``FrameError`` when it cannot be used."""
        session, metrics = self.session, self.servicer.localizer.metrics
        dropped = self.mailbox.take_dropped()
        if dropped:
            session.dropped += dropped
            metrics.dropped.labels(session.map_id).inc(dropped)
        self.busy = True
        try:
            answer = await self.servicer.localizer.process(session, self.loaded, frame, dropped_before=dropped)
            return pb.LocalizeResponse(match=_match(answer))
        except FrameRejected as exc:
            # STALE comes in bursts under overload: not a line per frame at the default level
            # and a key sending bad frames by the thousand writes a line per interval, not per frame
            _rejections.log(log, logging.DEBUG if exc.code == "STALE" else logging.INFO, exc.code,
                            "frame rejected: %s", exc.message, extra=self.ids)
            return pb.LocalizeResponse(error=pb.FrameError(seq=frame.seq, code=exc.code, message=exc.message,
                                                           dropped_before=dropped))
        finally:
            self.busy, self.last_activity = False, self.loop.time()

    async def responses(self, context, resumed: bool):
        """The session's info, then one answer per accepted frame; ends with the status the stream
        ended with (the guard's, a protocol error's, or UNAVAILABLE in a drain)."""
        session, servicer = self.session, self.servicer
        metrics = servicer.localizer.metrics
        servicer.streams.add(self.mailbox)
        metrics.open_streams.inc()
        tasks: list[asyncio.Task] = []
        try:
            log.info("stream opened%s", " (resumed)" if resumed else "", extra=self.ids)
            yield pb.LocalizeResponse(session=_session_info(session, resumed))
            tasks = [asyncio.create_task(self.read()), asyncio.create_task(self.guard())]
            while True:
                frame = await self.mailbox.get()
                if frame is None or self.ended:
                    break
                response = await self.answer(frame)
                if self.ended and self.ended[0] == grpc.StatusCode.UNAUTHENTICATED:
                    break  # revoked while this frame was scored: its answer is not sent
                yield response
            if self.ended:
                log.info("stream ended: %s", self.ended[1], extra=self.ids)
                await context.abort(*self.ended)
            if self.protocol_error:
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, self.protocol_error)
            if servicer.draining.is_set():
                await context.abort(grpc.StatusCode.UNAVAILABLE, UNAVAILABLE_DRAINING)
        finally:
            for task in tasks:
                task.cancel()
            self.mailbox.close()
            servicer.streams.discard(self.mailbox)
            servicer.localizer.sessions.release(session)
            metrics.open_streams.dec()
            log.info("stream closed", extra={**self.ids, "frames": session.frames, "dropped": session.dropped})


class LocalizationServicer(pb_grpc.LocalizationServicer):
    """``Localize`` (a :class:`LocalizeStream` per call), ``LocalizeOnce``, ``GetSession`` and
    ``ResetSession``, each under its caller's key (:func:`service.rpc.auth.current_caller`)."""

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
        self.streams: set[Mailbox] = set()  # the open streams' mailboxes (closed in a drain)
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
            await context.abort(grpc.StatusCode.UNAVAILABLE, UNAVAILABLE_DRAINING)
        caller = await self._caller(context)
        key_id = await self._take_slot(caller, context)
        try:
            try:
                async with asyncio.timeout(self.stream_idle_s or None):
                    first = await request_iterator.__anext__()
            except StopAsyncIteration:
                return
            except TimeoutError:
                await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, self.idle_message("OpenSession"))
            if first.WhichOneof("msg") != "open":
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the first message must be OpenSession")
            session, loaded, resumed = await self._open(first.open, context, caller, hold=True)
            stream = LocalizeStream(self, request_iterator, caller, session, loaded)
            async for response in stream.responses(context, resumed):
                yield response
        finally:
            self._free_slot(key_id)

    def idle_message(self, what: str) -> str:
        return f"no {what} for {self.stream_idle_s:g} s: stream closed; reconnect to resume the session"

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
        for mailbox in list(self.streams):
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
