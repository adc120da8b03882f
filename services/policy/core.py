"""Policy service logic (no grpc): request checks around a PolicyBackend, and the backend factory."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from backbone import RTCConditioning, RTCUnsupported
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


# One PredictChunk as the batcher holds it: episode id, observation, actions wanted, RTC conditioning or None.
_ChunkItem = tuple[str, "DecodedObservation", int, "RTCConditioning | None"]
# What it gives each caller: actions (T, action_dim), vision features reused, z_vis (1, D_v) or None.
_ChunkResult = tuple[np.ndarray, bool, "np.ndarray | None"]


class PolicyCore:
    """With ``batching`` on and a backend that predicts several chunks in one pass (``predict_chunks_with_vision``),
    concurrent PredictChunk calls run as one forward pass (services/common/batching.py)."""

    def __init__(
        self,
        backend: PolicyBackend,
        batching: BatchingConfig | None = None,
        on_batch: Callable[[int], None] | None = None,
    ):
        self.backend = backend
        self.batcher: DynamicBatcher[_ChunkItem, _ChunkResult] | None = None
        batched = getattr(backend, "predict_chunks_with_vision", None)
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
        actions, reused, _ = self.predict_chunk_with_vision(episode_id, observation, chunk_length, timeout_s)
        return actions, reused

    def predict_chunk_with_vision(
        self,
        episode_id: str,
        observation: DecodedObservation,
        chunk_length: int = 0,
        timeout_s: float | None = None,
        rtc: RTCConditioning | None = None,
    ) -> _ChunkResult:
        """``predict_chunk`` and the observation's z_vis (1, D_v) from the chunk's own vision features (None
        when the backend has no VLM): what the gateway's run-time monitor scores. ``rtc``: condition the chunk
        on the committed actions (RTCUnsupported when the backend cannot)."""
        check_episode_id(episode_id)
        n = resolve_chunk_length(chunk_length, self.backend.info.chunk_length)
        if rtc is not None:
            refusal = self.rtc_refusal()
            if refusal:
                raise RTCUnsupported(refusal)
        if self.batcher is not None:
            return self.batcher.submit((episode_id, observation, n, rtc), timeout_s)
        z_vis = None
        with_vision = getattr(self.backend, "predict_chunk_with_vision", None)
        traced = getattr(self.backend, "predict_chunk_traced", None)
        if rtc is not None and with_vision is not None:
            actions, reused, z_vis = with_vision(episode_id, observation, n, rtc=rtc)
        elif with_vision is not None:
            actions, reused, z_vis = with_vision(episode_id, observation, n)
        elif traced is not None:
            actions, reused = traced(episode_id, observation, n)
        else:
            actions, reused = self.backend.predict_chunk(episode_id, observation, n), False
        return self._checked(actions), reused, z_vis

    def rtc_refusal(self) -> str:
        """Why this policy cannot do real-time chunking ("" when it can)."""
        refusal = getattr(self.backend, "rtc_refusal", None)
        if refusal is None:
            return f"policy backend {self.backend.info.backbone_id!r} has no real-time chunking"
        return str(refusal())

    def _predict_batch(self, items: list[_ChunkItem]) -> list[_ChunkResult | BaseException]:
        rtc = [r for _, _, _, r in items]
        chunks = self.backend.predict_chunks_with_vision(  # type: ignore[attr-defined]
            [eid for eid, _, _, _ in items],
            [obs for _, obs, _, _ in items],
            **({"rtc": rtc} if any(r is not None for r in rtc) else {}),
        )
        results: list[_ChunkResult | BaseException] = []
        for (_, _, n, _), (actions, reused, z_vis) in zip(items, chunks, strict=True):
            try:
                results.append((self._checked(np.asarray(actions)[:n]), reused, z_vis))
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
