"""The VLA's frozen backbone on lerobot: routing embeddings (Section III-A), Think (Fig. 2), action chunks.

The package's public API; importers use these names, not the modules that hold them.
"""

from backbone.base import (
    Backbone,
    BackboneConfig,
    BackboneInfo,
    RTCConditioning,
    RTCUnsupported,
    check_device,
    observation_digest,
)
from backbone.loader import load_backbone

__all__ = [
    "Backbone",
    "BackboneConfig",
    "BackboneInfo",
    "RTCConditioning",
    "RTCUnsupported",
    "check_device",
    "load_backbone",
    "observation_digest",
]
