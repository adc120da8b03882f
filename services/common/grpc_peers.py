"""RpcError -> PeerError, for servicer-side adapters of remote peers; a call retried once a dropped connection is back."""

from __future__ import annotations

import time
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


# The channels cap their reconnect backoff at 1 s (att_wire.channel): a peer that is back is connected by then.
RECONNECT_WAIT_S = 1.5


def _never_sent(exc: PeerError) -> bool:
    """The call failed before leaving: the channel had no connection (gRPC's pick failure)."""
    return exc.kind == "unavailable" and "failed to connect" in exc.remote_detail.lower()


def call_reconnecting[T](channel: grpc.Channel, peer: str, timeout_s: float, call: Callable[[float], T]) -> T:
    """``call_peer``, except that a call that never left because the channel had no connection is sent once more
    after waiting, at most ``RECONNECT_WAIT_S`` and within the deadline, for the channel to connect. Without
    this, the first calls after a peer restarts fail while the channel sits out its reconnect backoff (a Step
    then ends its episode); with it, a restarted peer is used as soon as it is up, and a dead one costs at most
    that wait before the caller abstains. Any call can be sent again: the first one never reached the peer."""
    started = time.monotonic()
    try:
        return call_peer(peer, timeout_s, call)
    except PeerError as exc:
        if not _never_sent(exc):
            raise
        left = timeout_s - (time.monotonic() - started)
        ready = grpc.channel_ready_future(channel)
        try:
            ready.result(timeout=max(0.0, min(left, RECONNECT_WAIT_S)))
        except grpc.FutureTimeoutError:
            ready.cancel()  # unsubscribes from the channel's state
            raise exc from None  # still down: the original failure, as the caller's metrics expect
    return call_peer(peer, timeout_s - (time.monotonic() - started), call)
