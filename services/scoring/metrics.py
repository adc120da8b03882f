"""The score metrics, one definition for every process that scores: the scoring service, the router scoring in
process, the gateway routing in process."""

from __future__ import annotations

import functools

from prometheus_client import CollectorRegistry, Counter, Histogram

from detector.constants import DETECTOR_NAMES
from services.scoring.core import ScoreResult

# Detector scores are distances (Mahalanobis, Euclidean in PCA space): spread buckets over three decades.
SCORE_BUCKETS = (0.25, 0.5, 1, 2, 3, 4, 5, 6, 8, 10, 12, 15, 20, 30, 50, 100, 200, 500, 1000)


class ScoreMetrics:
    """Score distributions of scored embeddings, exported by whichever service scored them: the scoring
    service, or the router when it scores in process (``RouterServiceConfig.score_in_process``)."""

    def __init__(self, registry: CollectorRegistry):
        self.detector_score = Histogram(
            "att_detector_score",
            "Detector scores of scored embeddings (paper Eq. 4 entries).",
            ["detector"],
            buckets=SCORE_BUCKETS,
            registry=registry,
        )
        self.scored = Counter("att_scored_embeddings_total", "Embeddings scored.", registry=registry)
        # labels() takes a lock and builds a key per call; every request asks for the same few children.
        self.detector_score_of = functools.cache(self.detector_score.labels)
        for name in DETECTOR_NAMES:  # at zero from startup, so rate() works before the first score
            self.detector_score_of(name)

    def observe(self, result: ScoreResult) -> None:
        for column, name in enumerate(result.detector_names):
            hist = self.detector_score_of(name)
            for value in result.detector_scores[:, column]:
                hist.observe(float(value))
        self.scored.inc(len(result.detector_scores))
