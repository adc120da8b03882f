"""Policy service logic (no grpc): request checks around a PolicyBackend, and the backend factory."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from services.common.batching import BatchingConfig, DynamicBatcher
from services.policy.backend import PolicyBackend, resolve_chunk_length

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation

MAX_EPISODE_ID_CHARS = 256


def check_episode_id(episode_id: str, field: str = "episode_id") -> str:
    if not episode_id.strip():
        raise ValueError(f"{field}: must not be empty")
    if len(episode_id) > MAX_EPISODE_ID_CHARS:
        raise ValueError(f"{field}: {len(episode_id)} characters, more than {MAX_EPISODE_ID_CHARS}")
    return episode_id


# One PredictChunk as the batcher holds it: episode id, observation, actions wanted.
_ChunkItem = tuple[str, "DecodedObservation", int]


class PolicyCore:
    """With ``batching`` on and a backend that predicts several chunks in one pass (``predict_chunks_traced``),
    concurrent PredictChunk calls run as one forward pass (services/common/batching.py)."""

    def __init__(
        self,
        backend: PolicyBackend,
        batching: BatchingConfig | None = None,
        on_batch: Callable[[int], None] | None = None,
    ):
        self.backend = backend
        self.batcher: DynamicBatcher[_ChunkItem, tuple[np.ndarray, bool]] | None = None
        batched = getattr(backend, "predict_chunks_traced", None)
        if batching is not None and batching.enabled and batched is not None:
            self.batcher = DynamicBatcher(self._predict_batch, batching, name="policy", on_batch=on_batch)

    def reset(self, episode_id: str) -> None:
        self.backend.reset(check_episode_id(episode_id))

    def predict_chunk(
        self,
        episode_id: str,
        observation: DecodedObservation,
        chunk_length: int = 0,
        timeout_s: float | None = None,
    ) -> tuple[np.ndarray, bool]:
        """(actions float32 (T, action_dim), whether vision features were reused from an Embed pass).

        ``timeout_s``: the caller's time left; past it, a call still queued for a batch is dropped."""
        check_episode_id(episode_id)
        n = resolve_chunk_length(chunk_length, self.backend.info.chunk_length)
        if self.batcher is not None:
            return self.batcher.submit((episode_id, observation, n), timeout_s)
        traced = getattr(self.backend, "predict_chunk_traced", None)
        if traced is not None:
            actions, reused = traced(episode_id, observation, n)
        else:
            actions, reused = self.backend.predict_chunk(episode_id, observation, n), False
        return self._checked(actions), reused

    def _predict_batch(self, items: list[_ChunkItem]) -> list[tuple[np.ndarray, bool] | BaseException]:
        chunks = self.backend.predict_chunks_traced(  # type: ignore[attr-defined]
            [eid for eid, _, _ in items], [obs for _, obs, _ in items]
        )
        results: list[tuple[np.ndarray, bool] | BaseException] = []
        for (_, _, n), (actions, reused) in zip(items, chunks, strict=True):
            try:
                results.append((self._checked(np.asarray(actions)[:n]), reused))
            except RuntimeError as exc:
                results.append(exc)
        return results

    def _checked(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float32)
        if (
            actions.ndim != 2
            or actions.shape[1] != self.backend.info.action_dim
            or not np.isfinite(actions).all()
        ):
            raise RuntimeError(f"backend returned actions of shape {actions.shape} (or non-finite values)")
        return actions
