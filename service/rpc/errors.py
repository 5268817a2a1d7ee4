"""The gRPC side of :mod:`service.errors`: an interceptor that answers a handler's exception from the table.

:class:`ErrorInterceptor` wraps every method handler of the server. An exception a handler raises
(before or during a stream) becomes ``context.abort`` with the table's code and one-line message; a
server fault also carries its error id in the ``x-vprloc-error-id`` trailer, and its details go to the
log. Handlers therefore raise the store's and the sessions' exceptions as they are and never build
statuses from them.

The context a handler gets bounds every status detail it sets itself (``context.abort``,
``set_details``) to one line of :data:`service.errors.MAX_MESSAGE` characters: a message echoing a
client string can never outgrow the 8 KB trailer limit and reach the client as RESOURCE_EXHAUSTED.
"""
from __future__ import annotations

import inspect

import grpc

from .. import errors


class ErrorInterceptor(grpc.aio.ServerInterceptor):
    """Maps exceptions escaping a handler to a status through :func:`service.errors.answer`."""

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None:
            return None
        method = details.method
        if handler.unary_unary is not None:
            return handler._replace(unary_unary=_unary(handler.unary_unary, method))
        if handler.stream_unary is not None:
            return handler._replace(stream_unary=_unary(handler.stream_unary, method))
        if handler.unary_stream is not None:
            return handler._replace(unary_stream=_streaming(handler.unary_stream, method))
        if handler.stream_stream is not None:
            return handler._replace(stream_stream=_streaming(handler.stream_stream, method))
        return handler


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


def _unary(behavior, method: str):
    if not inspect.iscoroutinefunction(behavior):
        return behavior  # a synchronous handler (none in this service) is left as it is

    async def handle(request, context):
        try:
            return await behavior(request, BoundedContext(context))
        except grpc.aio.AbortError:
            raise
        except Exception as exc:  # noqa: BLE001 - every exception is answered from the table
            await abort_with(context, exc, method)

    return handle


def _streaming(behavior, method: str):
    if inspect.isasyncgenfunction(behavior):
        async def stream(request, context):
            responses = behavior(request, BoundedContext(context))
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
        return _unary(behavior, method)
    return behavior
