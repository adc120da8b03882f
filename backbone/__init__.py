"""The VLA's frozen backbone on lerobot: routing embeddings (Section III-A), Think (Fig. 2), action chunks.

The package's public API; importers use these names, not the modules that hold them.
"""

from backbone.model import Backbone, BackboneConfig, BackboneInfo, load_backbone, observation_digest

__all__ = ["Backbone", "BackboneConfig", "BackboneInfo", "load_backbone", "observation_digest"]
