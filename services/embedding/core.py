"""Embedding service logic (no grpc): request limits around a shared Backbone.

z_vis, z_text and z_fused (Section III-A), text-only embeddings and Think (Fig. 2). The backbone may be shared
with a policy service in the same process (one vision pass, see backbone/base.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

from backbone.think import ThinkResult
from detector import fuse
from services.common.batching import BatchingConfig, DynamicBatcher

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation
    from backbone import Backbone


class LimitExceeded(ValueError):
    """A request is larger than the service accepts (answered RESOURCE_EXHAUSTED). Message: "field: problem"."""


@dataclass(frozen=True)
class EmbeddingLimits:
    """What one request may carry (flags of the embedding service)."""

    max_batch: int = field(default=32, metadata={"help": "most observations / texts in one request"})
    max_text_chars: int = field(default=4096, metadata={"help": "longest text accepted by EmbedText"})
    max_instruction_chars: int = field(default=1024, metadata={"help": "longest observation instruction"})
    max_new_tokens: int = field(
        default=512, metadata={"help": "largest Think token cap a request may ask for"}
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            if getattr(self, f.name) < 1:
                raise ValueError(f"{f.name}: must be >= 1, got {getattr(self, f.name)}")


@dataclass
class EmbedResult:
    z_vis: np.ndarray
    z_text: np.ndarray
    z_fused: np.ndarray


# One Embed request as the batcher holds it: its observations and their episode ids (none, or one each).
_EmbedItem = tuple[list["DecodedObservation"], list[str]]


class EmbeddingCore:
    """``default_new_tokens``: the Think cap of a request that asks for none. With ``batching`` on, concurrent
    Embed requests run as one backbone pass (services/common/batching.py); ``on_batch(rows)`` sees each batch."""

    def __init__(
        self,
        backbone: Backbone,
        limits: EmbeddingLimits,
        default_new_tokens: int,
        batching: BatchingConfig | None = None,
        on_batch: Callable[[int], None] | None = None,
    ):
        self.backbone = backbone
        self.limits = limits
        self.default_new_tokens = default_new_tokens
        self.batcher: DynamicBatcher[_EmbedItem, EmbedResult] | None = None
        if batching is not None and batching.enabled:
            self.batcher = DynamicBatcher(
                self._embed_batch, batching, name="embed", size=lambda item: len(item[0]), on_batch=on_batch
            )

    def check_batch(self, field: str, n: int) -> None:
        if n == 0:
            raise ValueError(f"{field}: at least one is required")
        if n > self.limits.max_batch:
            raise LimitExceeded(f"{field}: {n} items, more than the limit of {self.limits.max_batch}")

    def embed(
        self,
        observations: Sequence[DecodedObservation],
        episode_ids: Sequence[str] = (),
        timeout_s: float | None = None,
    ) -> EmbedResult:
        """``timeout_s``: the caller's time left; past it, a request still queued for a batch is dropped
        (QueueDeadlineExceeded)."""
        self.check_batch("observations", len(observations))
        if episode_ids and len(episode_ids) != len(observations):
            raise ValueError(
                f"episode_ids: give none or one per observation ({len(observations)}), got {len(episode_ids)}"
            )
        item = (list(observations), list(episode_ids))
        if self.batcher is not None:
            return self.batcher.submit(item, timeout_s)
        return self._embed_batch([item])[0]

    def _embed_batch(self, items: list[_EmbedItem]) -> list[EmbedResult]:
        """One backbone pass over every request's observations; each request gets its own rows back."""
        observations = [o for obs, _ in items for o in obs]
        episode_ids = [e for obs, eids in items for e in (eids or [""] * len(obs))]
        z_vis, z_text = self.backbone.embed(observations, episode_ids if any(episode_ids) else None)
        z_fused = fuse(z_vis, z_text)
        results, start = [], 0
        for obs, _ in items:
            rows = slice(start, start + len(obs))
            results.append(EmbedResult(z_vis[rows], z_text[rows], z_fused[rows]))
            start += len(obs)
        return results

    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        self.check_batch("texts", len(texts))
        for i, text in enumerate(texts):
            if not text.strip():
                raise ValueError(f"texts[{i}]: must not be empty")
            if len(text) > self.limits.max_text_chars:
                raise ValueError(
                    f"texts[{i}]: {len(text)} characters, more than {self.limits.max_text_chars}"
                )
        return self.backbone.embed_text(list(texts))

    def think(self, observation: DecodedObservation, max_new_tokens: int = 0) -> ThinkResult:
        if max_new_tokens < 0:
            raise ValueError(f"max_new_tokens: must be >= 0, got {max_new_tokens}")
        if max_new_tokens > self.limits.max_new_tokens:
            raise ValueError(f"max_new_tokens: at most {self.limits.max_new_tokens}, got {max_new_tokens}")
        return self.backbone.think(observation, max_new_tokens or self.default_new_tokens)
