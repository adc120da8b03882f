"""One call for action chunks: a batch of ``ChunkRequest`` in, one ``ChunkResult`` each out.

Everything that predicts chunks is a ``ChunkPredictor``: the backbones (backbone/smolvla.py, backbone/pi0.py), the
policy service's backends (services/policy/) and the test doubles. One chunk is a batch of one. What a predictor
can do (batch, give z_vis, condition on committed actions) it states in ``capabilities``; callers read that
instead of looking for methods.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation


@dataclass(frozen=True)
class RTCConditioning:
    """One row's real-time chunking input: the actions already committed to the robot but not yet executed when
    the observation was taken (float32 (H, action_dim), in the policy's output space, as chunks are handed out),
    and how many of them the robot will execute while this chunk is computed (``inference_delay``)."""

    prefix: np.ndarray
    inference_delay: int


class RTCUnsupported(RuntimeError):
    """The predictor cannot condition a chunk on committed actions (no real-time chunking in its policy)."""


@dataclass(frozen=True, eq=False)
class ChunkRequest:
    """One chunk wanted: for ``episode_id``'s ``observation``, ``chunk_length`` actions (0: the predictor's own
    length), conditioned on ``rtc`` if given, with the observation's z_vis if ``want_z_vis``."""

    episode_id: str
    observation: DecodedObservation
    chunk_length: int = 0
    rtc: RTCConditioning | None = None
    want_z_vis: bool = False


@dataclass(frozen=True, eq=False)
class ChunkResult:
    """One request's chunk: ``actions`` float32 (T, action_dim); whether its vision features came from an Embed
    pass (no vision forward of its own); the observation's z_vis (1, D_v) when wanted and available, else None."""

    actions: np.ndarray
    reused_vision_features: bool = False
    z_vis: np.ndarray | None = None


@dataclass(frozen=True)
class ChunkCapabilities:
    """What a predictor can do, as it states it."""

    batches: bool  # several requests in one forward pass: worth a dynamic batcher in front
    z_vis: bool  # gives the observation's z_vis when a request wants it
    rtc_refusal: str = ""  # why it cannot do real-time chunking (the caller's error message); "": it can

    @property
    def rtc(self) -> bool:
        return not self.rtc_refusal


@runtime_checkable
class ChunkPredictor(Protocol):
    @property
    def capabilities(self) -> ChunkCapabilities: ...

    def predict_chunks(self, requests: Sequence[ChunkRequest]) -> list[ChunkResult]:
        """One result per request, in order. Raises ValueError naming the field for a bad request and
        RTCUnsupported for conditioning it cannot do."""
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
