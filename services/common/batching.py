"""Dynamic batching (Triton's dynamic batcher is the model): concurrent calls become one model call per batch.

A :class:`DynamicBatcher` owns one worker thread. A caller hands it one *item* (an already validated request) and
blocks; the worker takes the oldest waiting item, waits until it has waited ``max_queue_delay_ms`` for more to
arrive (no longer once ``max_batch`` rows are waiting), and runs ``run_batch`` once on all of them. Each caller gets its
own result back, or its own exception:

- ``run_batch`` returns one result per item, in order; a result that is an exception is raised to that caller only.
- if ``run_batch`` raises for a batch of several items, each item is run again alone, so one item the model
  refuses (or that breaks the batch) fails only its own caller.
- a caller whose deadline passes while its item still waits gets :class:`QueueDeadlineExceeded` and its item
  never reaches the model (a forward nobody waits for is not run).

Items count as ``size(item)`` rows (an Embed request carries several observations); an item larger than
``max_batch`` runs alone. No grpc here: the servicers map QueueDeadlineExceeded to DEADLINE_EXCEEDED.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from prometheus_client import CollectorRegistry, Histogram

logger = logging.getLogger(__name__)


class QueueDeadlineExceeded(TimeoutError):  # noqa: N818  (named after the gRPC status it becomes)
    """The caller's deadline passed while its request waited for a batch (answered DEADLINE_EXCEEDED)."""


@dataclass(frozen=True)
class BatchingConfig:
    """Dynamic batching of concurrent requests (``--batching-max-batch``, ``--batching-max-queue-delay-ms``)."""

    max_batch: int = field(
        default=16,
        metadata={"help": "most rows (observations) in one batched forward pass; 1 turns batching off"},
    )
    # 0, as Triton's default: a batch is what queued while the previous one ran. A wait costs a lone caller more
    # than the delay on a busy CPU (a 2 ms wait added ~7 ms to Embed + PredictChunk of one robot here).
    max_queue_delay_ms: float = field(
        default=0.0,
        metadata={
            "help": "longest a request waits for batch-mates before its batch runs, in milliseconds; 0: none "
            "(a batch is what queued while the previous one ran)"
        },
    )

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"batching.max_batch: must be >= 1, got {self.max_batch}")
        if not 0.0 <= self.max_queue_delay_ms <= 1000.0:
            raise ValueError(
                f"batching.max_queue_delay_ms: must be in [0, 1000], got {self.max_queue_delay_ms}"
            )

    @property
    def enabled(self) -> bool:
        return self.max_batch > 1


# gRPC threads of a batching server (embedding, policy): each caller waiting for its batch holds one, and the
# shared topology's Embed and PredictChunk draw on the same pool (bench/bench_batching.py: 32 threads and 16 rows
# gave 1.3-1.4x the StartEpisode throughput of 8 and 8 at 16-64 robots on the CPU).
BATCHING_SERVER_WORKERS = 32

# Rows per batched forward pass (1 .. max_batch): how full the batches are.
BATCH_ROWS_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


def batch_rows_histogram(name: str, what: str, registry: CollectorRegistry) -> Histogram:
    """The histogram a servicer gives its batcher as ``on_batch`` (e.g. ``att_embed_batch_rows``)."""
    from prometheus_client import Histogram

    return Histogram(
        name, f"Rows per batched {what} forward pass.", buckets=BATCH_ROWS_BUCKETS, registry=registry
    )


class _Pending[T, R]:
    __slots__ = ("arrived", "deadline", "done", "error", "item", "result", "taken")

    def __init__(self, item: T, deadline: float | None):
        self.item = item
        self.arrived = time.monotonic()
        self.deadline = deadline  # time.monotonic() seconds, or None
        self.done = threading.Event()
        self.result: R | None = None
        self.error: BaseException | None = None
        self.taken = False  # in a running batch: too late to withdraw


class DynamicBatcher[T, R]:
    """Batches concurrent :meth:`submit` calls into ``run_batch`` calls (see the module docstring).

    ``on_batch(rows)`` is told the size of every batch that runs (a metric).
    """

    def __init__(
        self,
        run_batch: Callable[[list[T]], Sequence[R | BaseException]],
        config: BatchingConfig,
        *,
        name: str,
        size: Callable[[T], int] = lambda _item: 1,
        on_batch: Callable[[int], None] | None = None,
    ):
        self._run_batch = run_batch
        self._max_batch = config.max_batch
        self._delay_s = config.max_queue_delay_ms / 1000.0
        self._size = size
        self._on_batch = on_batch
        self._queue: deque[_Pending[T, R]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.batches_taken = 0  # batches taken off the queue so far (tests wait on it under ``_cond``)
        self._worker = threading.Thread(target=self._loop, name=f"batcher-{name}", daemon=True)
        self._worker.start()

    def submit(self, item: T, timeout_s: float | None = None) -> R:
        """Runs ``item`` in the next batch and returns its result (or raises its error); ``timeout_s``: the
        caller's time left (its RPC deadline), after which a still-waiting item is withdrawn."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        pending: _Pending[T, R] = _Pending(item, deadline)
        with self._cond:
            if self._closed:
                raise RuntimeError("the batcher is closed")
            self._queue.append(pending)
            self._cond.notify_all()
        if not pending.done.wait(timeout_s):
            with self._cond:
                if not pending.taken:
                    self._queue.remove(pending)
                    raise QueueDeadlineExceeded(
                        f"deadline: passed after {timeout_s:.3f} s waiting for a batch slot"
                    )
            pending.done.wait()  # already in a running batch: its result comes shortly
        if pending.error is not None:
            raise pending.error
        return pending.result  # type: ignore[return-value]

    def close(self) -> None:
        """Stops the worker after the batch it runs; callers still waiting get an error."""
        with self._cond:
            self._closed = True
            left = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
        for pending in left:
            pending.error = RuntimeError("the batcher is closed")
            pending.done.set()

    # --- worker ---------------------------------------------------------------------------------------------
    def _rows(self, batch: Sequence[_Pending[T, R]]) -> int:
        return sum(self._size(p.item) for p in batch)

    def _next_batch(self) -> list[_Pending[T, R]] | None:
        with self._cond:
            while not self._queue and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            # Wait for batch-mates, counted from the oldest item's arrival: items that queued while the previous
            # batch ran have waited long enough already.
            until = self._queue[0].arrived + self._delay_s
            while (
                self._rows(self._queue) < self._max_batch
                and (left := until - time.monotonic()) > 0
                and not self._closed
            ):
                self._cond.wait(left)
            batch: list[_Pending[T, R]] = []
            rows = 0
            now = time.monotonic()
            while self._queue:
                head = self._queue[0]
                if head.deadline is not None and head.deadline <= now:
                    self._queue.popleft()  # its caller is gone or about to be: never run it
                    head.error = QueueDeadlineExceeded("deadline: passed while waiting for a batch slot")
                    head.done.set()
                    continue
                n = self._size(head.item)
                if batch and rows + n > self._max_batch:
                    break
                self._queue.popleft()
                head.taken = True
                batch.append(head)
                rows += n
            if batch:
                self.batches_taken += 1
                self._cond.notify_all()
            return batch

    def _loop(self) -> None:
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            if batch:
                self._run(batch)

    def _run(self, batch: list[_Pending[T, R]]) -> None:
        if self._on_batch is not None:
            self._on_batch(self._rows(batch))
        try:
            results = list(self._run_batch([p.item for p in batch]))
            if len(results) != len(batch):
                raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} items")
        except Exception as exc:
            if len(batch) == 1:
                results = [exc]
            else:
                logger.warning("a batch of %d failed (%s); running its items one by one", len(batch), exc)
                for pending in batch:
                    self._run([pending])
                return
        for pending, result in zip(batch, results, strict=True):
            if isinstance(result, BaseException):
                pending.error = result
            else:
                pending.result = result
            pending.done.set()
