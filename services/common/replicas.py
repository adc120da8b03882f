"""Replicas of one peer, one channel each, and which replica an episode is on (the gateway's policy affinity).

A round_robin channel (att_wire.channel.balanced_target) spreads calls but cannot say which replica took one, so
a peer whose replicas hold per-episode state (the policy: an episode's cached vision features and action queue) is
held as replicas, one channel each: a static list of targets (``a:1,b:2``), or a ``dns:///name:port`` name
(a headless Service) resolved here, at start and every ``resolve_interval_s`` in a background thread, one
replica per address (TLS still verifies the certificate against ``name``).

An episode stays on the replica that served its first chunk while that replica is alive (no call to it found it
unavailable in the last ``DOWN_FOR_S`` seconds, its address still resolved); a new episode goes to the next live
replica in turn. Liveness is learnt from the calls themselves, not from a connectivity watch: no thread per
channel, and a replica that is back is tried again once its down time is over. When an episode's replica is
down it MOVES to a live one rather than failing: the per-episode state is a cache that the Step's own observation
rebuilds (its first chunk there costs a full vision pass), while failing would end an episode whose routing
decision is still valid, for a fault of the serving side that the robot cannot fix.
"""

from __future__ import annotations

import itertools
import logging
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import grpc

logger = logging.getLogger(__name__)

S = TypeVar("S")
# How long a replica that a call found unavailable gets no new work (then it is tried again).
DOWN_FOR_S = 10.0
# Episodes remembered at most; past it the oldest binding is dropped (that episode then picks anew).
MAX_BOUND_EPISODES = 100_000
DNS_SCHEME = "dns:///"

# make_channel(target, tls_server_name): the name the peer's certificate is checked against, when it is not the
# target's own host (a resolved pod address)
MakeChannel = Callable[[str, str | None], grpc.Channel]


def split_targets(text: str) -> tuple[str, ...]:
    """``a:1,b:2`` as its targets; a ``dns:///`` name or a single host:port as itself."""
    targets = tuple(t.strip() for t in text.split(","))
    if not all(targets):
        raise ValueError(f"target {text!r}: an empty entry in the list")
    return targets


def dns_name(text: str) -> tuple[str, int] | None:
    """(host, port) of a ``dns:///host:port`` target, None for any other; a missing port is refused."""
    if not text.startswith(DNS_SCHEME):
        return None
    host, sep, port = text[len(DNS_SCHEME) :].rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"target {text!r}: expected dns:///host:port")
    return host.strip("[]"), int(port)


def resolve_addresses(host: str, port: int) -> tuple[str, ...]:
    """Every address ``host`` resolves to, as sorted targets (``[v6]:port`` bracketed)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return tuple(
        sorted(
            {
                f"[{info[4][0]}]:{port}" if info[0] == socket.AF_INET6 else f"{info[4][0]}:{port}"
                for info in infos
            }
        )
    )


class Replica:
    def __init__(self, target: str, channel: grpc.Channel):
        self.target = target
        self.channel = channel
        self.gone = False  # no longer resolved: no new work, episodes on it move
        self.down_until = 0.0  # time.monotonic() before which it gets no new work
        self._stubs: dict[Any, Any] = {}

    @property
    def alive(self) -> bool:
        return not self.gone and time.monotonic() >= self.down_until

    def mark_down(self) -> None:
        """A call found it unavailable: its episodes move, new ones go elsewhere, for ``DOWN_FOR_S``."""
        self.down_until = time.monotonic() + DOWN_FOR_S

    def stub(self, factory: Callable[[grpc.Channel], S]) -> S:
        if factory not in self._stubs:
            self._stubs[factory] = factory(self.channel)
        return self._stubs[factory]  # type: ignore[no-any-return]


class ReplicaPool:
    def __init__(
        self,
        peer: str,
        target: str,
        make_channel: MakeChannel,
        *,
        resolve_interval_s: float = 10.0,
        resolve: Callable[[], Sequence[str]] | None = None,
    ):
        """``target``: a list (``a:1,b:2``, a replica each), a ``dns:///host:port`` name (resolved with
        ``resolve``, by default the system resolver) or one host:port."""
        self.peer = peer
        self.make_channel = make_channel
        name = dns_name(target)
        self.server_name = name[0] if name else None
        self._resolve = (
            resolve if resolve is not None else (lambda: resolve_addresses(*name)) if name else None
        )
        self._lock = threading.Lock()
        self._replicas: dict[str, Replica] = {}
        self._gone: list[Replica] = []
        self._turn = itertools.count()
        self._bound: OrderedDict[str, Replica] = OrderedDict()
        self._stop = threading.Event()
        if self._resolve is None:
            self._set(split_targets(target))
        elif not self.refresh():
            raise ValueError(f"{peer} target {target!r}: resolved to no address")
        if self._resolve is not None and resolve is None:
            threading.Thread(
                target=self._refresh_every, args=(resolve_interval_s,), name=f"{peer}-resolver", daemon=True
            ).start()

    # ---- membership --------------------------------------------------------------------------------------------
    def _set(self, targets: Sequence[str]) -> None:
        with self._lock:
            for replica in self._gone:  # gone since the last change: their calls have had that long to end
                replica.channel.close()
            self._gone = []
            for target in targets:
                if target not in self._replicas:
                    self._replicas[target] = Replica(target, self.make_channel(target, self.server_name))
            for target in [t for t in self._replicas if t not in targets]:
                replica = self._replicas.pop(target)
                replica.gone = True
                self._gone.append(replica)

    def refresh(self) -> bool:
        """Resolves the name again; a failed or empty answer keeps the replicas known. True if any are known."""
        if self._resolve is None:
            return bool(self._replicas)
        try:
            targets = tuple(self._resolve())
        except OSError as exc:
            logger.warning(
                "%s: resolving failed (%s); keeping %d replica(s)", self.peer, exc, len(self._replicas)
            )
            return bool(self._replicas)
        if targets and set(targets) != set(self._replicas):
            logger.info("%s replicas: %s", self.peer, ", ".join(targets))
            self._set(targets)
        return bool(self._replicas)

    def _refresh_every(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            self.refresh()

    @property
    def replicas(self) -> tuple[Replica, ...]:
        with self._lock:
            return tuple(self._replicas.values())

    def __len__(self) -> int:
        return len(self._replicas)

    # ---- choosing --------------------------------------------------------------------------------------------
    def pick(self, exclude: Replica | None = None) -> Replica:
        """The next replica in turn that is alive (and not ``exclude``); any other one when none is alive."""
        replicas = self.replicas
        start = next(self._turn)
        order = [replicas[(start + k) % len(replicas)] for k in range(len(replicas))]
        for replica in order:
            if replica is not exclude and replica.alive:
                return replica
        others = [r for r in order if r is not exclude]
        return others[0] if others else order[0]

    def for_episode(self, episode_id: str) -> Replica:
        """The episode's replica: the one it is bound to while alive, else a live one it is bound to from now."""
        with self._lock:
            bound = self._bound.get(episode_id)
        if bound is not None and bound.alive:
            return bound
        replica = self.pick(exclude=bound)
        if bound is not None:
            logger.warning(
                "episode %s: %s replica %s is down, moving to %s",
                episode_id,
                self.peer,
                bound.target,
                replica.target,
            )
        self._bind(episode_id, replica)
        return replica

    def move(self, episode_id: str, failed: Replica) -> Replica | None:
        """After a call to ``failed`` found it unavailable: the live replica the episode moves to, or None.
        ``failed`` is marked down either way."""
        failed.mark_down()
        replica = self.pick(exclude=failed)
        if replica is failed or not replica.alive:
            return None
        self._bind(episode_id, replica)
        logger.warning(
            "episode %s: %s replica %s unavailable, moved to %s",
            episode_id,
            self.peer,
            failed.target,
            replica.target,
        )
        return replica

    def _bind(self, episode_id: str, replica: Replica) -> None:
        with self._lock:
            self._bound[episode_id] = replica
            self._bound.move_to_end(episode_id)
            while len(self._bound) > MAX_BOUND_EPISODES:
                self._bound.popitem(last=False)

    def release(self, episode_id: str) -> Replica:
        """Forgets the episode: its replica (to send its Reset to), or the next one in turn if it had none."""
        with self._lock:
            bound = self._bound.pop(episode_id, None)
        return self.pick() if bound is None or bound.gone else bound

    # ---- end -------------------------------------------------------------------------------------------------
    def close(self) -> None:
        self._stop.set()
        with self._lock:
            for replica in [*self._replicas.values(), *self._gone]:
                replica.channel.close()
            self._replicas.clear()
            self._gone = []
