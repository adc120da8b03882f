"""Pipelined chunk execution: the robot never waits for the next chunk.

The client keeps an :class:`ActionQueue` of actions by timestep (timestep = actions executed since the episode
began; StartEpisode's observation is timestep 0, and a chunk asked at timestep ``t`` holds the actions for
``t, t+1, ...``). :class:`ChunkPipeline` sends the current observation in a background call as soon as the queue
falls to ``chunk_threshold`` of a chunk (lerobot's ``chunk_size_threshold``) and goes on executing; when the new
chunk arrives, the actions for timesteps already executed are dropped (never replayed) and the overlap with the
queue is merged by an aggregate function (lerobot's ``AGGREGATE_FUNCTIONS``). With ``sync`` it asks only when the
queue is empty and waits: the clients' behaviour before pipelining.

No gRPC here: the caller hands in ``request(observation, timestep) -> (actions, from_timestep)``; a failed
request raises its error from the next :meth:`ChunkPipeline.tick`, and the caller holds position as before.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# (old, new) -> merged action for the same timestep; the weights are lerobot's (async_inference/configs.py).
AGGREGATE_FUNCTIONS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "latest": lambda old, new: new,
    "average": lambda old, new: 0.5 * old + 0.5 * new,
    "weighted": lambda old, new: 0.3 * old + 0.7 * new,
}
DEFAULT_CHUNK_THRESHOLD = 0.5

# request(observation, timestep) -> (actions (T, A), the timestep of actions[0])
ChunkRequest = Callable[[Any, int], tuple[np.ndarray, int]]


def check_rtc(rtc: bool, sync: bool, aggregate: str) -> None:
    """ValueError with the reason when real-time chunking (--rtc) cannot go with the other options."""
    if not rtc:
        return
    if sync:
        raise ValueError(
            "rtc: needs pipelining (--pipelined): a synchronous client asks only when its chunk is used up, so "
            "no committed actions are left to condition the next chunk on"
        )
    if aggregate != "latest":
        raise ValueError(
            f"rtc: the new chunk already continues the committed actions; merging it with them ({aggregate!r}) "
            "would blend twice: use --aggregate latest"
        )


def check_pipelining(chunk_threshold: float, aggregate: str) -> None:
    """ValueError naming the option (the CLIs' --chunk-threshold and --aggregate)."""
    if not 0.0 <= chunk_threshold <= 1.0:
        raise ValueError(
            f"chunk_threshold: must be in [0, 1] (a fraction of the chunk), got {chunk_threshold}"
        )
    if aggregate not in AGGREGATE_FUNCTIONS:
        raise ValueError(f"aggregate: must be one of {sorted(AGGREGATE_FUNCTIONS)}, got {aggregate!r}")


class ActionQueue:
    """Actions by timestep, from the next one to execute on. Not thread-safe: the control loop owns it."""

    def __init__(self, aggregate: str = "latest") -> None:
        check_pipelining(DEFAULT_CHUNK_THRESHOLD, aggregate)
        self.aggregate = AGGREGATE_FUNCTIONS[aggregate]
        self.timestep = 0  # the next action's timestep = actions executed so far
        self._actions: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._actions)

    def timesteps(self) -> list[int]:
        return sorted(self._actions)

    def merge(self, actions: np.ndarray, from_timestep: int) -> int:
        """Takes a chunk whose ``actions[i]`` is for ``from_timestep + i``; returns how many of its actions were
        stale (for timesteps already executed) and dropped. As lerobot, the queue becomes the chunk's actions from
        the current timestep on, each merged with the queued action of the same timestep where there is one."""
        if from_timestep < 0:
            raise ValueError(f"from_timestep: must be >= 0, got {from_timestep}")
        arr = np.asarray(actions, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ValueError(f"actions: expected shape (T>0, action_dim), got {tuple(arr.shape)}")
        stale = max(0, min(self.timestep - from_timestep, len(arr)))
        merged: dict[int, np.ndarray] = {}
        for i in range(stale, len(arr)):
            t = from_timestep + i
            old = self._actions.get(t)
            merged[t] = arr[i] if old is None else np.asarray(self.aggregate(old, arr[i]), np.float64)
        self._actions = merged
        return stale

    def peek(self) -> np.ndarray | None:
        """The action for the current timestep, left in the queue (None when there is none)."""
        return self._actions.get(self.timestep)

    def pop(self) -> np.ndarray | None:
        """The action for the current timestep (the timestep moves on), or None when there is none: the robot
        holds and the timestep stays, so no later action is ever taken for an earlier one."""
        action = self._actions.pop(self.timestep, None)
        if action is not None:
            self.timestep += 1
        return action


@dataclass
class PipelineStats:
    """What the client-side metrics report, per episode."""

    queue_at_request: list[int] = field(default_factory=list)  # queue length each time a chunk was asked
    chunk_ages_s: list[float] = field(default_factory=list)  # observation taken -> its chunk arrived
    ticks: int = 0
    ticks_without_action: int = 0  # the queue was dry: the robot held
    stale_actions_dropped: int = 0
    seams: list[int] = field(default_factory=list)  # the timestep from which each later chunk took effect
    # At each seam, |new - queued| of the action for the seam's timestep: how far the new chunk jumps from the
    # one it replaces (what real-time chunking makes small). Only where the old chunk still had that action.
    seam_gaps: list[float] = field(default_factory=list)


class ChunkPipeline:
    """The control loop's side of pipelining: call :meth:`begin` with the first chunk, then :meth:`tick` once per
    control period; it returns the action to execute, or None (hold).

    ``observe()`` in :meth:`tick` is called only when a chunk is to be asked (the clients render / read cameras
    only then); pipelined, it may return None (no frame this tick: the sim renders only where
    :meth:`wants_chunk` said so) and the chunk is asked at a later tick. ``clock`` times the chunk ages (a fake one in tests); ``submit`` runs a request in the background
    (a one-thread executor by default).
    """

    def __init__(
        self,
        request: ChunkRequest,
        *,
        chunk_threshold: float = DEFAULT_CHUNK_THRESHOLD,
        aggregate: str = "latest",
        sync: bool = False,
        clock: Callable[[], float] = time.monotonic,
        submit: Callable[..., Future] | None = None,
    ) -> None:
        check_pipelining(chunk_threshold, aggregate)
        self.request = request
        self.chunk_threshold = chunk_threshold
        self.sync = sync
        self.clock = clock
        self.queue = ActionQueue(aggregate)
        self.stats = PipelineStats()
        self.chunk_size = 0
        self._executor: ThreadPoolExecutor | None = None
        self._submit = submit
        self._pending: Future | None = None
        self._asked_at = 0.0
        self._arrived_at: float | None = None
        self._lock = threading.Lock()
        # Real-time chunking: the most actions executed while a chunk was in flight (lerobot takes its
        # delay from the largest latency seen); the next request tells the gateway this many are committed.
        self.inference_delay_steps = 0

    @property
    def timestep(self) -> int:
        return self.queue.timestep

    @property
    def in_flight(self) -> bool:
        return self._pending is not None

    def begin(self, first_chunk: np.ndarray) -> None:
        """StartEpisode's chunk, for timesteps 0, 1, ..."""
        self.queue.merge(first_chunk, 0)
        self.chunk_size = len(self.queue)

    def wants_chunk(self, executed: int = 0) -> bool:
        """Whether the tick after ``executed`` more actions will ask for a chunk (and so needs an observation)."""
        left = len(self.queue) - executed
        if self.sync:
            return left <= 0
        return self._pending is None and left <= self.chunk_threshold * max(self.chunk_size, 1)

    def tick(self, observe: Callable[[], Any]) -> np.ndarray | None:
        """Takes a chunk that has arrived, asks for the next one if the queue is low, and returns this tick's
        action (None: hold). A failed request raises here."""
        self.stats.ticks += 1
        self._take_arrived()
        observation = observe() if self.wants_chunk() else None
        if observation is None and self.sync and self.wants_chunk():
            raise ValueError("observation: none to ask the next chunk with")
        if observation is not None:
            timestep = self.queue.timestep
            self.stats.queue_at_request.append(len(self.queue))
            self._asked_at = self.clock()
            if self.sync:
                self._merge(*self.request(observation, timestep), arrived_at=self.clock())
            else:
                self._pending = self._start(observation, timestep)
        action = self.queue.pop()
        if action is None:
            self.stats.ticks_without_action += 1
        return action

    def wait(self, timeout_s: float | None = None) -> bool:
        """Blocks until the chunk in flight has arrived (True) or ``timeout_s`` passed; for a loop with nothing to
        do meanwhile (a simulator needs no real-time hold)."""
        pending = self._pending
        if pending is None:
            return True
        try:
            pending.result(timeout=timeout_s)
        except TimeoutError:
            return False
        except Exception:  # noqa: BLE001, S110 - its error is raised by the next tick
            pass
        return True

    def close(self, timeout_s: float | None = None) -> None:
        """Lets a request in flight end (its chunk and error are dropped) and stops the background thread."""
        self.wait(timeout_s)
        self._pending = None
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    # ---- pieces ----------------------------------------------------------------------------------------------
    def _start(self, observation: Any, timestep: int) -> Future:
        if self._submit is None:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk-request")
            self._submit = self._executor.submit
        future = self._submit(self.request, observation, timestep)
        future.add_done_callback(self._arrived)
        return future

    def _arrived(self, future: Future) -> None:
        with self._lock:
            self._arrived_at = self.clock()

    def _take_arrived(self) -> None:
        pending = self._pending
        if pending is None or not pending.done():
            return
        self._pending = None
        with self._lock:
            arrived_at = self._arrived_at if self._arrived_at is not None else self.clock()
            self._arrived_at = None
        actions, from_timestep = pending.result()  # a failed request raises here
        self._merge(actions, from_timestep, arrived_at)

    def _merge(self, actions: np.ndarray, from_timestep: int, arrived_at: float) -> None:
        self.stats.chunk_ages_s.append(max(arrived_at - self._asked_at, 0.0))
        self.inference_delay_steps = max(self.inference_delay_steps, self.queue.timestep - from_timestep)
        first = self.queue.timestep - from_timestep  # the new chunk's first action still to execute
        queued = self.queue.peek()
        if queued is not None and 0 <= first < len(actions):
            self.stats.seam_gaps.append(
                float(np.linalg.norm(np.asarray(actions[first], np.float64) - queued))
            )
        self.stats.stale_actions_dropped += self.queue.merge(actions, from_timestep)
        self.stats.seams.append(self.queue.timestep)
        self.chunk_size = max(self.chunk_size, len(np.asarray(actions)))


def seam_jerk(executed: np.ndarray, seams: list[int]) -> float:
    """Mean norm of the third difference of the executed actions around each seam (the first action of a new
    chunk): how abruptly the trajectory changes where one chunk hands over to the next. NaN without seams."""
    arr = np.asarray(executed, dtype=np.float64)
    values = []
    for t in seams:
        if 2 <= t < len(arr) - 1:  # x[t+1] - 3x[t] + 3x[t-1] - x[t-2]
            jerk = arr[t + 1] - 3 * arr[t] + 3 * arr[t - 1] - arr[t - 2]
            values.append(float(np.linalg.norm(jerk)))
    return float(np.mean(values)) if values else float("nan")
