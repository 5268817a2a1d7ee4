"""The gRPC side of :mod:`service.errors`: an interceptor that answers a handler's exception from the table.

:class:`ErrorInterceptor` wraps every method handler of the server. An exception a handler raises
(before or during a stream) becomes ``context.abort`` with the table's code and one-line message; a
server fault also carries its error id in the ``x-vprloc-error-id`` trailer, and its details go to the
log. Handlers therefore raise the store's and the sessions' exceptions as they are and never build
statuses from them. Registered first, it answers the key check's failure too (the database cannot
be read: UNAVAILABLE with an error id, not a raw exception).

The context a handler gets bounds every status detail it sets itself (``context.abort``,
``set_details``) to one line of :data:`service.errors.MAX_MESSAGE` characters: a message echoing a
client string can never outgrow the 8 KB trailer limit and reach the client as RESOURCE_EXHAUSTED.
"""
from __future__ import annotations

import inspect
import logging
from collections.abc import Mapping

import grpc

from .. import errors
from ..logs import Throttle

log = logging.getLogger("vprloc.rpc")
_throttle = Throttle(10.0)


class ErrorInterceptor(grpc.aio.ServerInterceptor):
    """Maps exceptions escaping a handler to a status through :func:`service.errors.answer`.

    Registered first, it also answers an exception raised by the interceptors after it (e.g. the
    key check when the database cannot be read) for the methods of ``kinds`` (method path ->
    (request streaming, response streaming), see :func:`method_kinds`)."""

    def __init__(self, kinds: Mapping[str, tuple[bool, bool]] | None = None) -> None:
        self.kinds = dict(kinds or {})

    async def intercept_service(self, continuation, details):
        method = details.method
        try:
            handler = await continuation(details)
        except Exception as exc:  # noqa: BLE001
            if method not in self.kinds:
                raise
            return _answering_handler(self.kinds[method], exc, method)
        if handler is None:
            return None
        if handler.request_deserializer is not None:
            handler = handler._replace(request_deserializer=_tolerant(handler.request_deserializer))
        streaming = handler.request_streaming
        if handler.unary_unary is not None:
            return handler._replace(unary_unary=_unary(handler.unary_unary, method))
        if handler.stream_unary is not None:
            return handler._replace(stream_unary=_unary(handler.stream_unary, method, streaming))
        if handler.unary_stream is not None:
            return handler._replace(unary_stream=_streaming(handler.unary_stream, method))
        if handler.stream_stream is not None:
            return handler._replace(stream_stream=_streaming(handler.stream_stream, method, streaming))
        return handler


class Undecodable:
    """What the request deserializer hands over for bytes that are not a message of the method's type
    (gRPC would otherwise answer UNKNOWN "Unexpected <class DecodeError>" and log a traceback)."""

    __slots__ = ("size",)

    def __init__(self, size: int) -> None:
        self.size = size


def _tolerant(deserializer):
    def deserialize(data: bytes):
        try:
            return deserializer(data)
        except Exception:  # noqa: BLE001 - protobuf's DecodeError, or anything a parser raises on garbage
            return Undecodable(len(data or b""))
    return deserialize


def undecodable(request: Undecodable, index: int | None = None) -> errors.RequestRejected:
    """The INVALID_ARGUMENT refusal of a message that does not decode (one line, nothing echoed)."""
    which = "the request" if index is None else f"message {index} of the stream"
    _throttle.log(log, logging.INFO, "undecodable", "refused %s: %d bytes that do not decode", which, request.size)
    return errors.RequestRejected(400, f"{which} ({request.size} bytes) is not a valid protobuf message of "
                                       "this method's type")


class _Checked:
    """A request stream whose messages that do not decode raise :func:`undecodable` when reached."""

    def __init__(self, requests) -> None:
        self._source = requests
        self._requests = None  # gRPC's receiver starts reading when iterated: only once a handler asks
        self._index = 0

    def __aiter__(self):
        return self

    async def __anext__(self):
        if self._requests is None:
            self._requests = self._source.__aiter__()
        request = await self._requests.__anext__()
        self._index += 1
        if isinstance(request, Undecodable):
            raise undecodable(request, self._index)
        return request

    def __getattr__(self, name):  # read() and the rest of the request iterator's interface
        return getattr(self._source, name)


class BoundedContext:
    """A handler's ``ServicerContext`` whose status details are always one bounded line."""

    def __init__(self, context) -> None:
        self._context = context

    def __getattr__(self, name):
        return getattr(self._context, name)

    async def abort(self, code, details: str = "", trailing_metadata=()):
        await self._context.abort(code, errors.bounded(details), trailing_metadata)

    def set_details(self, details: str) -> None:
        self._context.set_details(errors.bounded(details))


async def abort_with(context, exc: Exception, method: str) -> None:
    """End the call with the table's answer to ``exc`` (raises, as ``context.abort`` does)."""
    answer = errors.answer(exc, method)
    trailer = ((errors.ERROR_ID_KEY, answer.error_id),) if answer.error_id else ()
    await context.abort(answer.grpc, answer.message, trailer)


def method_kinds(*services) -> dict[str, tuple[bool, bool]]:
    """``{"/package.Service/Method": (request streaming, response streaming)}`` of service descriptors."""
    return {f"/{service.full_name}/{m.name}": (m.client_streaming, m.server_streaming)
            for service in services for m in service.methods}


def _answering_handler(kind: tuple[bool, bool], exc: Exception, method: str):
    """A handler of the method's kind that only ends the call with the table's answer to ``exc``."""
    async def unary(request, context):
        await abort_with(context, exc, method)

    async def streaming(request, context):
        await abort_with(context, exc, method)
        yield  # pragma: no cover - makes this an async generator

    request_streaming, response_streaming = kind
    if request_streaming and response_streaming:
        return grpc.stream_stream_rpc_method_handler(streaming)
    if response_streaming:
        return grpc.unary_stream_rpc_method_handler(streaming)
    if request_streaming:
        return grpc.stream_unary_rpc_method_handler(unary)
    return grpc.unary_unary_rpc_method_handler(unary)


def _request(request, streaming: bool):
    """The request as the handler gets it: a stream's messages checked as they come, a unary request
    that does not decode refused before the handler runs."""
    if streaming:
        return _Checked(request)
    if isinstance(request, Undecodable):
        raise undecodable(request)
    return request


def _unary(behavior, method: str, streaming: bool = False):
    if not inspect.iscoroutinefunction(behavior):
        return behavior  # a synchronous handler (none in this service) is left as it is

    async def handle(request, context):
        try:
            return await behavior(_request(request, streaming), BoundedContext(context))
        except grpc.aio.AbortError:
            raise
        except Exception as exc:  # noqa: BLE001 - every exception is answered from the table
            await abort_with(context, exc, method)

    return handle


def _streaming(behavior, method: str, streaming: bool = False):
    if inspect.isasyncgenfunction(behavior):
        async def stream(request, context):
            try:
                responses = behavior(_request(request, streaming), BoundedContext(context))
            except Exception as exc:  # noqa: BLE001 - a unary request that does not decode
                await abort_with(context, exc, method)
            try:
                async for response in responses:
                    yield response
            except grpc.aio.AbortError:
                raise
            except Exception as exc:  # noqa: BLE001
                await abort_with(context, exc, method)
            finally:
                await responses.aclose()

        return stream
    if inspect.iscoroutinefunction(behavior):  # a streaming handler that writes with context.write
        return _unary(behavior, method, streaming)
    return behavior
