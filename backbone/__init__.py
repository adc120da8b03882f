"""The VLA's frozen backbone on lerobot: routing embeddings (Section III-A), Think (Fig. 2), action chunks.

The package's public API; importers use these names, not the modules that hold them.
"""

from backbone.base import (
    Backbone,
    BackboneConfig,
    BackboneInfo,
    check_device,
    observation_digest,
)
from backbone.chunks import (
    ChunkCapabilities,
    ChunkPredictor,
    ChunkRequest,
    ChunkResult,
    RTCConditioning,
    RTCUnsupported,
    resolve_chunk_length,
)
from backbone.frames import decode_frame_on, frame_tensor
from backbone.loader import load_backbone

__all__ = [
    "Backbone",
    "BackboneConfig",
    "BackboneInfo",
    "ChunkCapabilities",
    "ChunkPredictor",
    "ChunkRequest",
    "ChunkResult",
    "RTCConditioning",
    "RTCUnsupported",
    "check_device",
    "decode_frame_on",
    "frame_tensor",
    "load_backbone",
    "observation_digest",
    "resolve_chunk_length",
]
