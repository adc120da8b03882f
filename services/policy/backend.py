"""Where action chunks come from: the PolicyBackend protocol, and the lerobot (SmolVLA / pi0) backend.

The policy service only talks to a ``PolicyBackend``. ``LerobotPolicyBackend`` runs lerobot's
``predict_action_chunk`` on a loaded backbone; when that backbone is shared with an embedding service in the same
process, the vision features the embedding pass computed for the same observation are reused (one vision pass).
``RetrievalPolicyBackend`` (services/policy/retrieval.py) implements the same protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation
    from backbone import Backbone, RTCConditioning


@dataclass(frozen=True)
class BackendInfo:
    """What a policy backend expects and produces (mirrors att.v1.BackboneInfo)."""

    backbone_id: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_length: int
    image_height: int = 0  # 0: any size
    image_width: int = 0
    vision_dim: int = 0  # 0: the backend has no VLM (e.g. retrieval)
    text_dim: int = 0


@runtime_checkable
class PolicyBackend(Protocol):
    info: BackendInfo

    def reset(self, episode_id: str) -> None:
        """Starts ``episode_id`` afresh: forgets its per-episode state (queues, cached features)."""
        ...

    def predict_chunk(
        self, episode_id: str, observation: DecodedObservation, chunk_length: int | None = None
    ) -> np.ndarray:
        """float32 (T, action_dim) with T = chunk_length or info.chunk_length (never more than the latter)."""
        ...


def resolve_chunk_length(requested: int | None, configured: int) -> int:
    """The number of actions to return; ``None`` or 0 means the configured chunk length."""
    if requested is None or requested == 0:
        return configured
    if requested < 0:
        raise ValueError(f"chunk_length: must be >= 0, got {requested}")
    if requested > configured:
        raise ValueError(f"chunk_length: at most {configured} actions per chunk, got {requested}")
    return int(requested)


class LerobotPolicyBackend:
    """Action chunks from a lerobot VLA through ``predict_action_chunk`` (see backbone/base.py).

    ``last_reused_vision`` tells whether the last chunk took its vision features from an Embed pass.
    """

    def __init__(self, backbone: Backbone, chunk_length: int | None = None):
        self.backbone = backbone
        full = backbone.chunk_size
        self.chunk_length = resolve_chunk_length(chunk_length, full)
        bi = backbone.info
        self.info = BackendInfo(
            backbone_id=bi.backbone_id,
            cameras=bi.cameras,
            state_dim=bi.state_dim,
            action_dim=bi.action_dim,
            chunk_length=self.chunk_length,
            image_height=bi.image_height,
            image_width=bi.image_width,
            vision_dim=bi.vision_dim,
            text_dim=bi.text_dim,
        )
        self.last_reused_vision = False

    def reset(self, episode_id: str) -> None:
        self.backbone.reset_episode(episode_id)

    def predict_chunk(
        self, episode_id: str, observation: DecodedObservation, chunk_length: int | None = None
    ) -> np.ndarray:
        return self.predict_chunk_traced(episode_id, observation, chunk_length)[0]

    def predict_chunk_traced(
        self, episode_id: str, observation: DecodedObservation, chunk_length: int | None = None
    ) -> tuple[np.ndarray, bool]:
        """The chunk, and whether its vision features were reused from an Embed pass (no vision forward)."""
        actions, reused, _ = self.predict_chunk_with_vision(episode_id, observation, chunk_length)
        return actions, reused

    def rtc_refusal(self) -> str:
        """Why the backbone cannot do real-time chunking ("" when it can)."""
        return self.backbone.rtc_refusal()

    def predict_chunk_with_vision(
        self,
        episode_id: str,
        observation: DecodedObservation,
        chunk_length: int | None = None,
        rtc: RTCConditioning | None = None,
    ) -> tuple[np.ndarray, bool, np.ndarray | None]:
        """``predict_chunk_traced`` and the observation's z_vis (1, D_v) from the same vision features; ``rtc``
        conditions the chunk on committed actions (real-time chunking)."""
        n = resolve_chunk_length(chunk_length, self.chunk_length)
        actions, reused, z_vis = self.backbone.predict_chunks_with_vision([episode_id], [observation], [rtc])[
            0
        ]
        self.last_reused_vision = reused
        return np.ascontiguousarray(actions[:n], dtype=np.float32), reused, z_vis

    def predict_chunks_with_vision(
        self,
        episode_ids: Sequence[str],
        observations: Sequence[DecodedObservation],
        rtc: Sequence[RTCConditioning | None] | None = None,
    ) -> list[tuple[np.ndarray, bool, np.ndarray | None]]:
        """Full chunks (the caller cuts each to its length) of several episodes in one forward pass, each with its
        observation's z_vis (and its row's RTC conditioning, if any)."""
        chunks = self.backbone.predict_chunks_with_vision(episode_ids, observations, rtc)
        self.last_reused_vision = chunks[-1][1]
        return [(np.ascontiguousarray(a, dtype=np.float32), reused, z_vis) for a, reused, z_vis in chunks]
