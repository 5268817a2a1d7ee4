"""The gRPC server's door: who is calling (:class:`Caller`) and whether they may (:class:`AuthInterceptor`).

- **Auth**: ``authorization: Bearer <key>`` metadata is checked before a handler runs (so a stream
  reads nothing without a valid key); robot scope or higher. Health checks and reflection are open.
  The verified key travels to the handler as a :class:`Caller` in a context variable set around the
  handler (:func:`current_caller`); with auth off every caller is the local admin
  (:data:`service.auth.AUTH_DISABLED`). A verified key is cached for ``key_cache_s``; an open stream
  re-checks its key every half of that (:meth:`Caller.still_valid`), so a revoked key's streams end
  with UNAUTHENTICATED within ``key_cache_s`` of the revocation (new calls too).
- **Key checks off the event loop**, one lookup in flight per key, each within a timeout: a hung
  database answers the uncached keys UNAVAILABLE while every stream whose key is cached goes on.
- **Fair share**: the open methods (health, reflection) have a small cap and a lifetime of their own,
  the authenticated calls theirs, so a flood of key-less streams cannot hold the robots' calls.
"""
from __future__ import annotations

import asyncio
import contextlib
import contextvars
import inspect
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Awaitable, Callable

import grpc

from ..auth import AUTH_DISABLED, KeyStoreUnavailable, Principal, well_formed
from ..logs import Throttle

log = logging.getLogger("vprloc.rpc")
OPEN_METHODS = ("/grpc.health.v1.Health/", "/grpc.reflection.")
KEY_CACHE_S = 5.0  # default of Settings.key_cache_s: a revoked key stops working within this long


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
      A refused reflection stream's first request is read (for at most 2 s; at most ``max_open_calls``
      such calls at once) before its status, so the client sees RESOURCE_EXHAUSTED, not INTERNAL.
    - **Authenticated calls** get ``max_calls`` concurrent calls; the gRPC server's own limit is
      the sum of these shares, so none of the others can take them.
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
        self.refusing = 0  # refused open streams waiting for their first message (_first_message)
        self.refusal_read_s = 2.0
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

    async def _first_message(self, request_iterator) -> None:
        """Wait (at most ``refusal_read_s``, at most ``max_open_calls`` refused calls at once: a
        client that sends nothing holds a call that long, within a share of its own) for a refused
        stream's first request before its status is sent. grpc's asyncio client reports a
        request write that completes after the server's status as INTERNAL "Internal error from
        Core" instead of the status (grpc/grpc#36066): without this wait a refused reflection stream
        reached the client as INTERNAL about once in fifty, not RESOURCE_EXHAUSTED."""
        if self.refusing >= self.max_open_calls:
            return  # a flood of refusals: answer at once rather than hold more calls
        self.refusing += 1
        try:
            async with asyncio.timeout(self.refusal_read_s):
                await request_iterator.__anext__()
        except Exception:  # noqa: BLE001 - no first message (ended, undecodable, too slow): refused all the same
            pass
        finally:
            self.refusing -= 1

    def _open_handler(self, handler):
        """A health or reflection handler under the open methods' own cap and lifetime."""
        interceptor = self

        async def enter(context, request_iterator=None) -> None:
            if interceptor.open_calls >= interceptor.max_open_calls:
                interceptor._throttle.log(log, logging.WARNING, "open", "%d health/reflection calls open: "
                                          "refusing more (RESOURCE_EXHAUSTED)", interceptor.open_calls)
                if request_iterator is not None:
                    await interceptor._first_message(request_iterator)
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
                await enter(context, request_iterator)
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
