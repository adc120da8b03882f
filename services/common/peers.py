"""What cores see of a remote peer's failure, without importing gRPC (servicer adapters translate RpcErrors)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")

# A peer's failure, classified for the fail-safe: the peer could not be reached, ran past its deadline, refused
# our input, or failed in some other way.
PEER_FAILURE_KINDS = ("unavailable", "deadline", "invalid", "failed")


@dataclass(frozen=True)
class PeerFailure:
    """Which peer failed and how, when that (not the evidence) decided: e.g. scoring unavailable."""

    peer: str
    kind: str

    @property
    def label(self) -> str:
        """ "<peer> <kind>": the fail-safe metrics' label and the wire's ``failure`` text."""
        return f"{self.peer} {self.kind}"


# The router's own fail-safe: the bundle does not fit the embeddings it was sent.
BUNDLE_MISMATCH = PeerFailure("bundle", "mismatch")


def failure_labels(peers: tuple[str, ...]) -> tuple[str, ...]:
    """Every fail-safe label a process calling ``peers`` can count ("<peer> <kind>", and "bundle mismatch"): its
    fail-safe counters start at zero with these, so ``rate()`` works before the first failure."""
    return (
        *(PeerFailure(peer, kind).label for peer in peers for kind in PEER_FAILURE_KINDS),
        BUNDLE_MISMATCH.label,
    )


class PeerError(RuntimeError):
    """A call to ``peer`` failed; ``kind`` is one of PEER_FAILURE_KINDS, ``code`` the remote status name.

    ``remote_detail`` is what the peer itself answered (``detail`` may put the status name first), for an error
    the caller passes on as its own, such as an observation the peer refused."""

    def __init__(self, peer: str, kind: str, detail: str, code: str = "", remote_detail: str | None = None):
        if kind not in PEER_FAILURE_KINDS:
            raise ValueError(f"kind: must be one of {PEER_FAILURE_KINDS}, got {kind!r}")
        super().__init__(f"{peer} {kind}: {detail}")
        self.peer = peer
        self.kind = kind
        self.detail = detail
        self.code = code
        self.remote_detail = detail if remote_detail is None else remote_detail

    @property
    def failure(self) -> PeerFailure:
        return PeerFailure(self.peer, self.kind)


def no_time_left(peer: str) -> PeerError:
    """The failure of a call that is not made because the caller's deadline has passed."""
    return PeerError(peer, "deadline", "no time left for the call", code="DEADLINE_EXCEEDED")


class Deadline:
    """The time left for a request, so every outbound call gets min(its own timeout, what is left)."""

    def __init__(self, remaining_s: float | None, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._end = None if remaining_s is None else clock() + remaining_s

    def timeout(self, configured_s: float, margin_s: float = 0.0) -> float:
        """Seconds for the next call; <= 0 means no time is left."""
        if self._end is None:
            return configured_s
        return min(configured_s, self._end - self._clock() - margin_s)
