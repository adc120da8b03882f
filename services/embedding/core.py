"""Embedding service logic (no grpc): request limits around a shared Backbone.

z_vis, z_text and z_fused (Section III-A), text-only embeddings and Think (Fig. 2). The backbone may be shared
with a policy service in the same process (one vision pass, see backbone/base.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from backbone.think import ThinkResult
from detector import fuse

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation
    from backbone import Backbone


class LimitExceeded(ValueError):
    """A request is larger than the service accepts (answered RESOURCE_EXHAUSTED). Message: "field: problem"."""


@dataclass(frozen=True)
class EmbeddingLimits:
    max_batch: int = 32
    max_text_chars: int = 4096
    max_new_tokens: int = 512
    default_new_tokens: int = 128


@dataclass
class EmbedResult:
    z_vis: np.ndarray
    z_text: np.ndarray
    z_fused: np.ndarray


class EmbeddingCore:
    def __init__(self, backbone: Backbone, limits: EmbeddingLimits):
        self.backbone = backbone
        self.limits = limits

    def check_batch(self, field: str, n: int) -> None:
        if n == 0:
            raise ValueError(f"{field}: at least one is required")
        if n > self.limits.max_batch:
            raise LimitExceeded(f"{field}: {n} items, more than the limit of {self.limits.max_batch}")

    def embed(
        self, observations: Sequence[DecodedObservation], episode_ids: Sequence[str] = ()
    ) -> EmbedResult:
        self.check_batch("observations", len(observations))
        if episode_ids and len(episode_ids) != len(observations):
            raise ValueError(
                f"episode_ids: give none or one per observation ({len(observations)}), got {len(episode_ids)}"
            )
        z_vis, z_text = self.backbone.embed(observations, list(episode_ids) or None)
        return EmbedResult(z_vis, z_text, fuse(z_vis, z_text))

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
        return self.backbone.think(observation, max_new_tokens or self.limits.default_new_tokens)
