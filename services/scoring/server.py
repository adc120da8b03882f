"""Scoring servicer: Score, ReloadBundle (atomic, refuses mismatched bundles), GetBundleInfo."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import grpc
from prometheus_client import CollectorRegistry, Counter

from att_wire.pb import scoring_pb2, scoring_pb2_grpc
from att_wire.services import SCORING_SERVICE
from att_wire.tensors import from_proto, to_proto
from services.common.bundles import NoBundle
from services.common.errors import handle_errors
from services.common.paths import bundle_root
from services.common.server import ServerConfig, ServerHandle, build_server, serve_forever
from services.scoring.core import (
    BundleExpectation,
    BundleHolder,
    BundleMismatch,
    BundleMissing,
    Scorer,
)
from services.scoring.metrics import ScoreMetrics

logger = logging.getLogger(__name__)

SERVICE_NAME = SCORING_SERVICE

BUNDLE_ERRORS = {
    BundleMissing: grpc.StatusCode.NOT_FOUND,
    BundleMismatch: grpc.StatusCode.FAILED_PRECONDITION,
    NoBundle: grpc.StatusCode.FAILED_PRECONDITION,
}


@dataclass
class ScoringServiceConfig:
    """The scoring service: which bundle, what it must match, where to listen."""

    bundle: str = field(
        default="",
        metadata={"help": "calibration bundle path to start on; empty: collection mode until a ReloadBundle"},
    )
    bundle_root: str = field(
        default="",
        metadata={
            "help": "the folder whose bundles ReloadBundle loads, by name relative to it; "
            "empty: $ATT_CACHE_DIR/bundles"
        },
    )
    expectation: BundleExpectation = field(default_factory=BundleExpectation, metadata={"flatten": True})
    max_batch: int = field(default=1024, metadata={"help": "largest batch one Score call may carry"})
    server: ServerConfig = field(default_factory=ServerConfig, metadata={"help": "gRPC server"})

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch: must be >= 1, got {self.max_batch}")
        for name in ("vision_dim", "text_dim"):
            value = getattr(self.expectation, name)
            if value is not None and value <= 0:
                raise ValueError(f"{name}: must be positive, got {value}")


class ScoringServicer(scoring_pb2_grpc.ScoringServicer):
    def __init__(self, scorer: Scorer, registry: CollectorRegistry):
        self.scorer = scorer
        self.metrics = ScoreMetrics(registry)
        self.reloads = Counter(
            "att_bundle_reloads_total", "Bundle reload requests by result.", ["result"], registry=registry
        )
        for result in ("loaded", "refused"):
            self.reloads.labels(result)

    @handle_errors(extra=BUNDLE_ERRORS)
    def Score(
        self, request: scoring_pb2.ScoreRequest, context: grpc.ServicerContext
    ) -> scoring_pb2.ScoreResponse:
        z_vis = from_proto(request.z_vis, "z_vis", dtype="float32", ndim=2, finite=True)
        z_text = from_proto(request.z_text, "z_text", dtype="float32", ndim=2, finite=True)
        result = self.scorer.score(z_vis, z_text)
        self.metrics.observe(result)
        return scoring_pb2.ScoreResponse(
            detector_scores=to_proto(result.detector_scores),
            detector_names=result.detector_names,
            score_vector=to_proto(result.score_vector),
            score_vector_names=result.score_vector_names,
            bundle_id=result.bundle_id,
        )

    @handle_errors(extra=BUNDLE_ERRORS)
    def ReloadBundle(
        self, request: scoring_pb2.ReloadBundleRequest, context: grpc.ServicerContext
    ) -> scoring_pb2.BundleInfo:
        try:
            loaded = self.scorer.holder.reload(request.name, validate_only=request.validate_only)
        except (ValueError, BundleMissing, BundleMismatch):
            self.reloads.labels("refused").inc()
            raise
        self.reloads.labels("loaded").inc()
        return scoring_pb2.BundleInfo(**loaded.info)

    @handle_errors()
    def GetBundleInfo(
        self, request: scoring_pb2.GetBundleInfoRequest, context: grpc.ServicerContext
    ) -> scoring_pb2.BundleInfo:
        return scoring_pb2.BundleInfo(**self.scorer.holder.info)


@dataclass
class ScoringServer:
    server: grpc.Server
    port: int
    handle: ServerHandle
    servicer: ScoringServicer

    def stop(self, grace_s: float | None = 0.0) -> None:
        self.handle.stop(grace_s)


def build_scoring_server(config: ScoringServiceConfig) -> ScoringServer:
    """Loads the bundle (raising if it cannot serve), then starts the server and marks it SERVING."""
    holder = BundleHolder(config.bundle, config.expectation, bundle_root(config.bundle_root))
    registry = CollectorRegistry()
    servicer = ScoringServicer(Scorer(holder, max_batch=config.max_batch), registry)
    server, port, handle = build_server(
        config.server,
        lambda s: scoring_pb2_grpc.add_ScoringServicer_to_server(servicer, s),
        [SERVICE_NAME],
        registry=registry,
    )
    handle.mark_serving()
    return ScoringServer(server, port, handle, servicer)


def serve(config: ScoringServiceConfig) -> None:
    built = build_scoring_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)
