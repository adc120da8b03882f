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
# How each modality's rows are normalised before PCA (paper Sec. III-A / III-D). Both keep z_fused as the
# concatenation of the L2-normalised parts. "l2": the vision and text rows are L2-normalised too, and PCA only
# centres (the paper's normalisation). "standardise": the vision and text rows stay raw, and every feature of
# every modality is standardised (zero mean, unit variance) before PCA.
NORMALISATIONS: tuple[str, ...] = ("l2", "standardise")
DEFAULT_NORMALISATION = "standardise"

# Baselines feed features, not scores, to the (larger) baseline MLP.
BASELINE_FEATURES: dict[str, str] = {"mlp_raw": "z_fused", "mlp_pca": "pca_fused"}
# Table II's failure detectors (detector/baselines.py): binary, one score each, a conformal threshold, no MLP.
DETECTOR_BASELINES: tuple[str, ...] = ("logpzo", "safe_mlp")

# How a bundle turns its scores into Act / Think / Abstain: the router MLP's argmax (paper Eq. 6) or the
# split-conformal thresholds (detector/conformal.py). A bundle without a ``decision`` entry uses DEFAULT_RULE.
RULES: tuple[str, ...] = ("mlp", "conformal")
DEFAULT_RULE = "mlp"
# What `att calibrate --decision` takes: a rule, or "auto" (the one the validation split prefers,
# detector.decision.choose_decision_rule).
AUTO_RULE = "auto"
DECISION_CHOICES: tuple[str, ...] = (*RULES, AUTO_RULE)


class Decision(enum.IntEnum):
    """Router classes (paper Eq. 6), in the order of the router MLP's softmax columns."""

    ACT = 0
    THINK = 1
    ABSTAIN = 2

    @property
    def label(self) -> str:
        """ "act", "think" or "abstain": the word in metric labels, logs and the episode store."""
        return self.name.lower()


CUSTOM_PREFIX = "u:"
_VISION_SCORES = frozenset({"gmm_vision", "knn_vision"})


def config_scores(config: str) -> tuple[str, ...] | None:
    """The score subset a configuration feeds the router, or None for the feature and detector baselines.

    Besides the Table I names, any non-empty subset of u can be chosen as ``"u:<name>+<name>..."``, e.g.
    ``"u:gmm_vision+knn_vision"``; it is put in DETECTOR_NAMES order. Unknown names raise ValueError.
    """
    if config in CONFIG_SCORES:
        return CONFIG_SCORES[config]
    if config in BASELINE_FEATURES or config in DETECTOR_BASELINES:
        return None
    if config.startswith(CUSTOM_PREFIX):
        names = [n.strip() for n in config[len(CUSTOM_PREFIX) :].split("+") if n.strip()]
        unknown = [n for n in names if n not in DETECTOR_NAMES]
        if not names or unknown or len(set(names)) != len(names):
            raise ValueError(
                f"config: {config!r} must name distinct scores from {', '.join(DETECTOR_NAMES)} joined by '+'"
            )
        return tuple(n for n in DETECTOR_NAMES if n in names)
    raise ValueError(
        f"config: unknown {config!r}; choose from {', '.join(CONFIGS + DETECTOR_BASELINES)} "
        "or 'u:<score>+<score>...'"
    )


def canonical_config(config: str) -> str:
    """Validated configuration name (custom subsets in DETECTOR_NAMES order)."""
    scores = config_scores(config)
    if config.startswith(CUSTOM_PREFIX) and scores is not None:
        return CUSTOM_PREFIX + "+".join(scores)
    return config


def is_vision_only(config: str) -> bool:
    """Scores that ignore the text: the post-Think check then uses the fused GMM (paper Sec. III-C)."""
    scores = config_scores(config)
    return scores is not None and set(scores) <= _VISION_SCORES
