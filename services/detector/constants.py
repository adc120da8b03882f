"""Names shared by every part of the detector (and by the scoring / router services)."""

from __future__ import annotations

import enum

# u of paper Eq. 4, in this order.
DETECTOR_NAMES: tuple[str, ...] = ("gmm_vision", "gmm_text", "gmm_fused", "knn_vision")
# Table I configurations.
CONFIGS: tuple[str, ...] = (
    "mlp_raw",
    "mlp_pca",
    "gmm_all",
    "gmm_all_knn",
    "gmm_text",
    "knn_vision",
    "gmm_vision",
    "gmm_fused",
)
# The subset of u each score-based configuration feeds to the router MLP.
CONFIG_SCORES: dict[str, tuple[str, ...]] = {
    "gmm_all": ("gmm_vision", "gmm_text", "gmm_fused"),
    "gmm_all_knn": ("gmm_vision", "gmm_text", "gmm_fused", "knn_vision"),
    "gmm_text": ("gmm_text",),
    "knn_vision": ("knn_vision",),
    "gmm_vision": ("gmm_vision",),
    "gmm_fused": ("gmm_fused",),
}
# Baselines feed features, not scores, to the (larger) baseline MLP.
BASELINE_FEATURES: dict[str, str] = {"mlp_raw": "z_fused", "mlp_pca": "pca_fused"}
# Configurations whose scores ignore the text, so re-prompting cannot change them: the post-Think check uses
# the fused GMM instead (paper Sec. III-C).
VISION_ONLY_CONFIGS: frozenset[str] = frozenset({"gmm_vision", "knn_vision"})


class Decision(enum.IntEnum):
    """Router classes (paper Eq. 6)."""

    ACT = 0
    THINK = 1
    ABSTAIN = 2
