"""Where action chunks come from: the PolicyBackend protocol, and the lerobot (SmolVLA / pi0) backend.

The policy service only talks to a ``PolicyBackend``: a ``backbone.ChunkPredictor`` (one ``predict_chunks`` call
for a batch of requests, its capabilities stated) that also says what it expects and produces and keeps
per-episode state. ``LerobotPolicyBackend`` runs lerobot's ``predict_action_chunk`` on a loaded backbone; when that
backbone is shared with an embedding service in the same process, the vision features the embedding pass computed
for the same observation are reused (one vision pass). ``RetrievalPolicyBackend`` (services/policy/retrieval.py)
implements the same protocol.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from att_wire.frames import EncoderInput
from backbone import ChunkCapabilities, ChunkPredictor, ChunkRequest, ChunkResult, resolve_chunk_length

if TYPE_CHECKING:
    from backbone import Backbone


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
    camera_inputs: tuple[EncoderInput, ...] = ()  # what the VLM feeds its vision encoder; (): frames as sent


@runtime_checkable
class PolicyBackend(ChunkPredictor, Protocol):
    """A chunk predictor the policy service serves: a request's ``chunk_length`` 0 means ``info.chunk_length``,
    and more than that is refused (ValueError naming ``chunk_length``)."""

    info: BackendInfo

    def reset(self, episode_id: str) -> None:
        """Starts ``episode_id`` afresh: forgets its per-episode state (queues, cached features)."""
        ...


class LerobotPolicyBackend:
    """Action chunks from a lerobot VLA through ``predict_action_chunk`` (see backbone/base.py)."""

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
            camera_inputs=bi.camera_inputs,
        )

    @property
    def capabilities(self) -> ChunkCapabilities:
        return self.backbone.capabilities

    def reset(self, episode_id: str) -> None:
        self.backbone.reset_episode(episode_id)

    def predict_chunks(self, requests: Sequence[ChunkRequest]) -> list[ChunkResult]:
        """The backbone's chunks in one forward pass, each of its request's length (0: this backend's)."""
        return self.backbone.predict_chunks(
            [
                dataclasses.replace(r, chunk_length=resolve_chunk_length(r.chunk_length, self.chunk_length))
                for r in requests
            ]
        )
