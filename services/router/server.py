"""Router servicer: Classify, Route (with the Think orchestration), ReloadBundle, GetBundleInfo."""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import grpc
from prometheus_client import CollectorRegistry, Counter, Histogram

from att_wire.channel import create_channel
from att_wire.pb import (
    router_pb2,
    router_pb2_grpc,
    scoring_pb2,
)
from att_wire.services import IDEMPOTENT, ROUTER_SERVICE
from att_wire.tensors import from_proto, to_proto
from detector.constants import Decision
from services.common.bundles import NoBundle
from services.common.errors import handle_errors
from services.common.messages import decision_to_proto, route_verdict_to_proto
from services.common.paths import bundle_root
from services.common.peers import Deadline, PeerError, failure_labels
from services.common.security import peer_channel_security
from services.common.server import (
    LATENCY_BUCKETS_S,
    ServerConfig,
    ServerHandle,
    build_server,
    serve_forever,
)
from services.common.verdict import RouteVerdict
from services.router.core import (
    AlreadyRouted,
    InProcessScoring,
    NoThinkPending,
    Router,
    RouterSettings,
    classify,
)
from services.router.peers import GrpcScoringPeer, GrpcThinkingPeer
from services.scoring.core import (
    BundleExpectation,
    BundleHolder,
    BundleMismatch,
    BundleMissing,
)
from services.scoring.metrics import ScoreMetrics

logger = logging.getLogger(__name__)

SERVICE_NAME = ROUTER_SERVICE

NO_BUNDLE = {NoBundle: grpc.StatusCode.FAILED_PRECONDITION}
PEER_STATUS = {"unavailable": grpc.StatusCode.UNAVAILABLE, "deadline": grpc.StatusCode.DEADLINE_EXCEEDED}


@dataclass
class RouterServiceConfig:
    """The router service: its bundle, its peers, their deadlines, where to listen."""

    bundle: str = field(
        default="",
        metadata={
            "help": "calibration bundle path to start on (the scoring service's); empty: collection mode, Route "
            "refused until a ReloadBundle"
        },
    )
    bundle_root: str = field(
        default="",
        metadata={
            "help": "the folder whose bundles ReloadBundle loads, by name relative to it; "
            "empty: $ATT_CACHE_DIR/bundles"
        },
    )
    scoring_target: str = field(default="127.0.0.1:50053", metadata={"help": "scoring service host:port"})
    score_in_process: bool = field(
        default=False,
        metadata={
            "help": "score first embeddings with the router's own copy of the bundle instead of calling the "
            "scoring service: one hop fewer per StartEpisode; the router then exports the score metrics"
        },
    )
    embedding_target: str = field(
        default="127.0.0.1:50052", metadata={"help": "embedding service (Think) host:port"}
    )
    settings: RouterSettings = field(
        default_factory=RouterSettings,
        metadata={"flatten": True, "help": "the router core's deadlines and fail-safe"},
    )
    backbone_id: str | None = field(default=None, metadata={"help": "refuse bundles of another backbone"})
    vision_dim: int | None = field(default=None, metadata={"help": "expected Dv; unset = the first bundle's"})
    text_dim: int | None = field(default=None, metadata={"help": "expected Dt; unset = the first bundle's"})
    # Each request waits on its peers (a Think may take seconds), so more threads than ServerConfig's default.
    server: ServerConfig = field(
        default_factory=lambda: ServerConfig(max_workers=32), metadata={"help": "gRPC server"}
    )

    def __post_init__(self) -> None:
        required = ("embedding_target",) + (() if self.score_in_process else ("scoring_target",))
        for name in required:
            if not getattr(self, name):
                raise ValueError(f"{name}: must not be empty")


ROUTE_STAGES = ("score", "route", "think", "total")


class RouterServicer(router_pb2_grpc.RouterServicer):
    def __init__(self, router: Router, registry: CollectorRegistry):
        self.router = router
        self.decisions = Counter(
            "att_router_decisions_total",
            "Router decisions: the MLP's initial one and the final one.",
            ["stage", "decision"],
            registry=registry,
        )
        self.think_resolutions = Counter(
            "att_router_think_resolutions_total",
            "How Think resolved (act or abstain).",
            ["resolution"],
            registry=registry,
        )
        self.failures = Counter(
            "att_router_failsafe_abstains_total",
            "Abstains caused by a failure, not by the detectors.",
            ["reason"],
            registry=registry,
        )
        self.stage = Histogram(
            "att_router_stage_duration_seconds",
            "Time per routing stage.",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        # labels() takes a lock and builds a key per call; every request asks for the same few children.
        self.decision_of = functools.cache(self.decisions.labels)
        self.stage_of = functools.cache(self.stage.labels)
        # Every series a label can take, at zero from startup: rate() and the dashboard work before any traffic.
        for decision in Decision:
            self.decision_of("initial", decision.label)
            self.decision_of("final", decision.label)
        for resolution in (Decision.ACT, Decision.ABSTAIN):
            self.think_resolutions.labels(resolution.label)
        for reason in failure_labels(("scoring", "think")):
            self.failures.labels(reason)
        for stage in ROUTE_STAGES:
            self.stage_of(stage)

    @handle_errors(extra=NO_BUNDLE)
    def Classify(
        self, request: router_pb2.ClassifyRequest, context: grpc.ServicerContext
    ) -> router_pb2.ClassifyResponse:
        u = from_proto(request.score_vector, "score_vector", dtype="float32", ndim=2, finite=True)
        probabilities, decisions = classify(self.router.holder.current.bundle, u)
        return router_pb2.ClassifyResponse(
            probabilities=to_proto(probabilities),
            decisions=[decision_to_proto(Decision(int(d))) for d in decisions],
        )

    def observe_route(self, result: RouteVerdict, first_phase: bool) -> None:
        """Counts and times a routing result (also for a gateway that routes with this servicer's router in its
        own process)."""
        if first_phase and result.initial_decision is not None:
            self.decision_of("initial", result.initial_decision.label).inc()
        if not result.observation_needed and result.decision is not None:
            self.decision_of("final", result.decision.label).inc()
        if result.think.ran:
            after = result.think.decision_after
            self.think_resolutions.labels((Decision.ABSTAIN if after is None else after).label).inc()
        if result.failure is not None:
            self.failures.labels(result.failure.label).inc()
        for stage in ROUTE_STAGES:
            seconds = getattr(result.timings, stage)
            if seconds:
                self.stage_of(stage).observe(seconds)

    @handle_errors(extra={AlreadyRouted: grpc.StatusCode.FAILED_PRECONDITION, **NO_BUNDLE})
    def Route(
        self, request: router_pb2.RouteRequest, context: grpc.ServicerContext
    ) -> router_pb2.RouteResponse:
        z_vis = from_proto(request.z_vis, "z_vis", dtype="float32", shape=(1, None), finite=True)
        z_text = from_proto(request.z_text, "z_text", dtype="float32", shape=(1, None), finite=True)
        observation = request.observation if request.HasField("observation") else None
        try:
            result = self.router.route(
                request.episode_id, observation, z_vis, z_text, Deadline(context.time_remaining())
            )
        except PeerError as exc:  # only in on_scoring_failure="error" mode
            context.abort(PEER_STATUS.get(exc.kind, grpc.StatusCode.UNAVAILABLE), str(exc))
        self.observe_route(result, first_phase=True)
        return route_verdict_to_proto(result)

    @handle_errors(extra={NoThinkPending: grpc.StatusCode.FAILED_PRECONDITION})
    def ContinueRoute(
        self, request: router_pb2.ContinueRouteRequest, context: grpc.ServicerContext
    ) -> router_pb2.RouteResponse:
        if not request.HasField("observation"):
            raise ValueError("observation: required (Think looks at it)")
        result = self.router.continue_think(
            request.episode_id, request.observation, Deadline(context.time_remaining())
        )
        self.observe_route(result, first_phase=False)
        return route_verdict_to_proto(result)

    @handle_errors(
        extra={BundleMissing: grpc.StatusCode.NOT_FOUND, BundleMismatch: grpc.StatusCode.FAILED_PRECONDITION}
    )
    def ReloadBundle(
        self, request: scoring_pb2.ReloadBundleRequest, context: grpc.ServicerContext
    ) -> scoring_pb2.BundleInfo:
        loaded = self.router.holder.reload(request.name, validate_only=request.validate_only)
        return scoring_pb2.BundleInfo(**loaded.info)

    @handle_errors()
    def GetBundleInfo(
        self, request: scoring_pb2.GetBundleInfoRequest, context: grpc.ServicerContext
    ) -> scoring_pb2.BundleInfo:
        return scoring_pb2.BundleInfo(**self.router.holder.info)


@dataclass
class RouterServer:
    server: grpc.Server
    port: int
    handle: ServerHandle
    servicer: RouterServicer
    channels: tuple[grpc.Channel, ...] = ()

    def stop(self, grace_s: float | None = 0.0) -> None:
        self.handle.stop(grace_s)
        for channel in self.channels:
            channel.close()


def build_router_server(config: RouterServiceConfig) -> RouterServer:
    """Loads the bundle, opens the peer channels (connecting lazily), starts, and marks SERVING."""
    holder = BundleHolder(
        config.bundle,
        BundleExpectation(config.backbone_id, config.vision_dim, config.text_dim),
        bundle_root(config.bundle_root),
    )
    max_bytes = config.server.max_message_bytes
    registry = CollectorRegistry()
    security = peer_channel_security(config.server.tls_dir)
    channels: list[grpc.Channel] = []
    scoring: InProcessScoring | GrpcScoringPeer
    if config.score_in_process:
        scoring = InProcessScoring(holder, ScoreMetrics(registry).observe)
    else:
        channels.append(
            create_channel(
                config.scoring_target, idempotent=IDEMPOTENT, max_message_bytes=max_bytes, **security
            )
        )
        scoring = GrpcScoringPeer(channels[-1])
    embedding_channel = create_channel(
        config.embedding_target, idempotent=IDEMPOTENT, max_message_bytes=max_bytes, **security
    )
    channels.append(embedding_channel)
    router = Router(
        holder,
        scoring,
        GrpcThinkingPeer(embedding_channel, config.settings.think_max_new_tokens),
        config.settings,
    )
    servicer = RouterServicer(router, registry)
    server, port, handle = build_server(
        config.server,
        lambda s: router_pb2_grpc.add_RouterServicer_to_server(servicer, s),
        [SERVICE_NAME],
        registry=registry,
    )
    handle.mark_serving()
    return RouterServer(server, port, handle, servicer, tuple(channels))


def serve(config: RouterServiceConfig) -> None:
    built = build_router_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)
