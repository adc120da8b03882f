"""Ending a gRPC call with the right status and a message that names the field; never a traceback.

Servicer methods wrap their body in ``with rpc_errors(context):`` (or use ``@handle_errors()``): TensorError and
ValueError become INVALID_ARGUMENT with their "field: problem" message; a request whose deadline passed while it
waited for a batch (QueueDeadlineExceeded) DEADLINE_EXCEEDED; other exceptions listed in ``extra`` get
their mapped code; anything unexpected is logged here and answered INTERNAL with a one-line message.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Callable, Iterator, Mapping
from typing import Any, TypeVar

import grpc

from services.common.batching import QueueDeadlineExceeded

logger = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])


def _already_aborted(context: grpc.ServicerContext) -> bool:
    # context.abort() raises a bare Exception after recording the code; let that one through untouched.
    code = context.code()
    return code is not None and code != grpc.StatusCode.OK


@contextlib.contextmanager
def rpc_errors(
    context: grpc.ServicerContext,
    extra: Mapping[type[Exception], grpc.StatusCode] | None = None,
) -> Iterator[None]:
    """Maps exceptions raised inside the block to statuses (see the module docstring)."""
    try:
        yield
    except Exception as exc:
        if _already_aborted(context):
            raise
        for exc_type, code in (extra or {}).items():
            if isinstance(exc, exc_type):
                context.abort(code, _message(exc))
        if isinstance(exc, QueueDeadlineExceeded):  # the caller's deadline passed while it waited for a batch
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, _message(exc))
        if isinstance(exc, ValueError):  # TensorError is a ValueError with "field: problem"
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, _message(exc))
        if isinstance(exc, grpc.RpcError) and isinstance(exc, grpc.Call):
            # A downstream call failed and nobody handled it: say which status it had, as UNAVAILABLE.
            logger.warning("unhandled downstream error: %s %s", exc.code(), exc.details())
            context.abort(
                grpc.StatusCode.UNAVAILABLE, f"downstream call failed: {exc.code().name}: {exc.details()}"
            )
        logger.exception("internal error")
        context.abort(grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}: {_message(exc)}")


def handle_errors(extra: Mapping[type[Exception], grpc.StatusCode] | None = None) -> Callable[[F], F]:
    """Decorator form of ``rpc_errors`` for servicer methods ``(self, request, context)``."""

    def decorate(method: F) -> F:
        @functools.wraps(method)
        def wrapper(self: Any, request: Any, context: grpc.ServicerContext) -> Any:
            with rpc_errors(context, extra):
                return method(self, request, context)

        return wrapper  # type: ignore[return-value]

    return decorate


def _message(exc: BaseException) -> str:
    text = str(exc)
    if isinstance(exc, KeyError) and exc.args:
        text = str(exc.args[0])  # KeyError's str() adds quotes
    return text.splitlines()[0][:1000] if text else type(exc).__name__
