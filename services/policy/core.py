"""Policy service logic (no grpc): request checks around a PolicyBackend, and dynamic batching of its chunks."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from backbone import ChunkRequest, ChunkResult, RTCUnsupported, resolve_chunk_length
from services.common.batching import BatchingConfig, DynamicBatcher
from services.policy.backend import PolicyBackend

MAX_EPISODE_ID_CHARS = 256


def check_episode_id(episode_id: str, field: str = "episode_id") -> str:
    if not episode_id.strip():
        raise ValueError(f"{field}: must not be empty")
    if len(episode_id) > MAX_EPISODE_ID_CHARS:
        raise ValueError(f"{field}: {len(episode_id)} characters, more than {MAX_EPISODE_ID_CHARS}")
    return episode_id


class PolicyCore:
    """With ``batching`` on and a backend that batches (``capabilities.batches``), concurrent PredictChunk calls
    run as one forward pass (services/common/batching.py)."""

    def __init__(
        self,
        backend: PolicyBackend,
        batching: BatchingConfig | None = None,
        on_batch: Callable[[int], None] | None = None,
    ):
        self.backend = backend
        self.batcher: DynamicBatcher[ChunkRequest, ChunkResult] | None = None
        if batching is not None and batching.enabled and backend.capabilities.batches:
            self.batcher = DynamicBatcher(self._predict_batch, batching, name="policy", on_batch=on_batch)

    def reset(self, episode_id: str) -> None:
        self.backend.reset(check_episode_id(episode_id))

    def predict_chunk(self, request: ChunkRequest, timeout_s: float | None = None) -> ChunkResult:
        """The request's chunk (float32 (T, action_dim), T its chunk length or the backend's), checked, with
        whether its vision features were reused from an Embed pass and, when wanted, the observation's z_vis
        (1, D_v) from the chunk's own vision features (None when the backend has no VLM): what the gateway's
        run-time monitor scores. RTCUnsupported, with the backend's reason, for ``rtc`` it cannot do.

        ``timeout_s``: the caller's time left; past it, a call still queued for a batch is dropped."""
        check_episode_id(request.episode_id)
        resolve_chunk_length(request.chunk_length, self.backend.info.chunk_length)
        capabilities = self.backend.capabilities
        if request.rtc is not None and not capabilities.rtc:
            raise RTCUnsupported(capabilities.rtc_refusal)
        if self.batcher is not None:
            return self.batcher.submit(request, timeout_s)
        result = self._predict_batch([request])[0]
        if isinstance(result, BaseException):
            raise result
        return result

    def _predict_batch(self, requests: list[ChunkRequest]) -> list[ChunkResult | BaseException]:
        chunks = self.backend.predict_chunks(requests)
        if len(chunks) != len(requests):
            raise RuntimeError(f"backend returned {len(chunks)} chunks for {len(requests)} requests")
        results: list[ChunkResult | BaseException] = []
        for result in chunks:
            try:
                actions = self._checked(result.actions)
            except RuntimeError as exc:
                results.append(exc)
                continue
            results.append(
                result if actions is result.actions else dataclasses.replace(result, actions=actions)
            )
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
