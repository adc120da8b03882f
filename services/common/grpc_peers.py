"""RpcError -> PeerError, for servicer-side adapters of remote peers."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import grpc

from services.common.peers import PeerError, no_time_left

T = TypeVar("T")

_KINDS = {
    grpc.StatusCode.UNAVAILABLE: "unavailable",
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline",
    grpc.StatusCode.INVALID_ARGUMENT: "invalid",
}


def peer_error(peer: str, exc: grpc.RpcError) -> PeerError:
    code = exc.code() if isinstance(exc, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = (exc.details() if isinstance(exc, grpc.Call) else str(exc)) or ""
    return PeerError(
        peer, _KINDS.get(code, "failed"), f"{code.name}: {details}", code=code.name, remote_detail=details
    )


def call_peer[T](peer: str, timeout_s: float, call: Callable[[float], T]) -> T:
    """Runs ``call(timeout)``; a non-positive timeout fails as 'deadline' without calling at all."""
    if timeout_s <= 0:
        raise no_time_left(peer)
    try:
        return call(timeout_s)
    except grpc.RpcError as exc:
        raise peer_error(peer, exc) from None
