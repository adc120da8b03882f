"""Replicas of one peer, one channel each, and which replica an episode is on (the gateway's policy affinity).

A round_robin channel (att_wire.channel.balanced_target) spreads calls but cannot say which replica took one, so
a peer whose replicas hold per-episode state (the policy: an episode's cached vision features and action queue) is
given as a list of targets, one channel each. An episode stays on the replica that served its first chunk while
that replica's channel is not failing; a new episode goes to the next live replica in turn. When an episode's
replica is down it MOVES to a live one rather than failing: the per-episode state is a cache that the Step's own
observation rebuilds (its first chunk there costs a full vision pass), while failing would end an episode whose
routing decision is still valid, for a fault of the serving side that the robot cannot fix.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence

import grpc

logger = logging.getLogger(__name__)

_DOWN = (grpc.ChannelConnectivity.TRANSIENT_FAILURE, grpc.ChannelConnectivity.SHUTDOWN)
# Episodes remembered at most (bound + moved); past it the oldest binding is dropped (that episode then picks anew).
MAX_BOUND_EPISODES = 100_000


def split_targets(text: str) -> tuple[str, ...]:
    """``a:1,b:2`` as its targets; a ``dns:///`` name or a single host:port as itself."""
    targets = tuple(t.strip() for t in text.split(","))
    if not all(targets):
        raise ValueError(f"target {text!r}: an empty entry in the list")
    return targets


class ReplicaPool:
    def __init__(self, peer: str, targets: Sequence[str], make_channel: Callable[[str], grpc.Channel]):
        if not targets:
            raise ValueError(f"{peer}: no targets")
        self.peer = peer
        self.targets = tuple(targets)
        self.channels = tuple(make_channel(t) for t in self.targets)
        self._state = [grpc.ChannelConnectivity.IDLE] * len(self.channels)
        self._turn = itertools.count()
        self._bound: OrderedDict[str, int] = OrderedDict()
        self._lock = threading.Lock()
        self._callbacks = []
        if len(self.channels) > 1:  # one replica needs no liveness: there is nowhere else to go
            for index, channel in enumerate(self.channels):
                callback = self._watcher(index)
                channel.subscribe(callback, try_to_connect=True)
                self._callbacks.append((channel, callback))

    def _watcher(self, index: int) -> Callable[[grpc.ChannelConnectivity], None]:
        def on_state(state: grpc.ChannelConnectivity) -> None:
            self._state[index] = state

        return on_state

    def __len__(self) -> int:
        return len(self.channels)

    def alive(self, index: int) -> bool:
        return self._state[index] not in _DOWN

    def pick(self, exclude: int | None = None) -> int:
        """The next replica in turn that is alive (and not ``exclude``); any other one when none is alive."""
        n = len(self.channels)
        start = next(self._turn)
        order = [(start + k) % n for k in range(n)]
        for index in order:
            if index != exclude and self.alive(index):
                return index
        others = [i for i in order if i != exclude]
        return others[0] if others else order[0]

    def for_episode(self, episode_id: str) -> int:
        """The episode's replica: the one it is bound to while alive, else a live one it is bound to from now."""
        with self._lock:
            bound = self._bound.get(episode_id)
            if bound is not None and (len(self.channels) == 1 or self.alive(bound)):
                return bound
            index = self.pick(exclude=bound)
            if bound is not None:
                logger.warning(
                    "episode %s: %s replica %s is down, moving to %s",
                    episode_id,
                    self.peer,
                    self.targets[bound],
                    self.targets[index],
                )
            self._bind(episode_id, index)
            return index

    def move(self, episode_id: str, failed: int) -> int | None:
        """After a call to ``failed`` found it unavailable: the live replica the episode moves to, or None."""
        index = self.pick(exclude=failed)
        if index == failed or not self.alive(index):
            return None
        with self._lock:
            self._bind(episode_id, index)
        logger.warning(
            "episode %s: %s replica %s unavailable, moved to %s",
            episode_id,
            self.peer,
            self.targets[failed],
            self.targets[index],
        )
        return index

    def _bind(self, episode_id: str, index: int) -> None:
        self._bound[episode_id] = index
        self._bound.move_to_end(episode_id)
        while len(self._bound) > MAX_BOUND_EPISODES:
            self._bound.popitem(last=False)

    def release(self, episode_id: str) -> int:
        """Forgets the episode: its replica (to send its Reset to), or the next one in turn if it had none."""
        with self._lock:
            bound = self._bound.pop(episode_id, None)
        return self.pick() if bound is None else bound

    def close(self) -> None:
        for channel, callback in self._callbacks:
            channel.unsubscribe(callback)
        for channel in self.channels:
            channel.close()
