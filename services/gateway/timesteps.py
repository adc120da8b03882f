"""An episode's Steps in time (no gRPC): timesteps never go back, the same timestep again is a retry, and the
chunks handed out say which actions real-time chunking must keep (the committed leftover)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from services.gateway.errors import TimestepOutOfOrder
from services.gateway.ports import RTCPrefix

# A chunk handed out to the robot: its actions, and the timestep of the first.
HandedOutChunk = tuple[np.ndarray, int]


def committed_leftover(handed_out: HandedOutChunk | None, timestep: int) -> np.ndarray | None:
    """The actions of the chunk handed out (actions, from timestep) not yet executed at ``timestep``; None when
    none are left (the robot ran the chunk out) or the chunk starts after ``timestep``."""
    if handed_out is None:
        return None
    actions, from_timestep = handed_out
    executed = timestep - from_timestep
    if executed < 0 or executed >= len(actions):
        return None
    return actions[executed:]


@dataclass
class StepTimeline:
    """One episode's Steps: the one in flight, the last timestep, the chunk handed out last and the one before
    it (the basis of a retried Step, whose first try already replaced the last)."""

    # Held by the one Step in flight: a second is refused, not queued.
    in_flight: threading.Lock = field(default_factory=threading.Lock, repr=False)
    last_timestep: int | None = None
    last_chunk: HandedOutChunk | None = None
    chunk_before: HandedOutChunk | None = None

    def take(self, timestep: int | None) -> bool:
        """Moves to ``timestep``; True when it is the previous Step's again (a retry, answered). An observation
        older than the previous Step's is stale (its chunk would be for actions the robot has executed already)."""
        if timestep is None:
            return False
        retry = timestep == self.last_timestep
        if self.last_timestep is not None and timestep < self.last_timestep:
            raise TimestepOutOfOrder(
                f"timestep: {timestep} is before the episode's previous Step at timestep {self.last_timestep}; "
                "timesteps never go back"
            )
        self.last_timestep = timestep
        return retry

    def rtc_prefix(
        self, timestep: int | None, retry: bool, steps_before: int, inference_delay_steps: int
    ) -> RTCPrefix | None:
        """The committed actions of the chunk the robot is executing at ``timestep`` (None when it has none left:
        the chunk is then unconditioned). A retry of a Step counts from the chunk before its first try's (when
        a Step answered before: ``steps_before``)."""
        if timestep is None:
            return None
        basis = self.chunk_before if retry and steps_before > 0 else self.last_chunk
        leftover = committed_leftover(basis, timestep)
        if leftover is None:
            return None
        return RTCPrefix(
            np.ascontiguousarray(leftover, dtype=np.float32), min(inference_delay_steps, len(leftover))
        )

    def hand_out(self, actions: np.ndarray, timestep: int, retry: bool = False) -> None:
        """A chunk for ``timestep`` on went to the robot; a retry's replaces its first try's."""
        if not retry:
            self.chunk_before = self.last_chunk
        self.last_chunk = (actions, timestep)
