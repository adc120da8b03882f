"""Embedding servicer (Embed, EmbedText, Think, GetBackboneInfo); optionally the Policy service on the same model.

With ``serve_policy`` the one server also exposes att.v1.Policy backed by the same Backbone instance, so the
vision features of an Embed call carrying episode ids are reused by that episode's next PredictChunk.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import grpc
from prometheus_client import CollectorRegistry, Counter

from att_wire.pb import embedding_pb2, embedding_pb2_grpc, policy_pb2, policy_pb2_grpc, tensor_pb2
from att_wire.services import service_full_name
from att_wire.tensors import to_proto
from backbone import Backbone, BackboneConfig, load_backbone
from services.common.batching import BATCHING_SERVER_WORKERS, BatchingConfig, batch_rows_histogram
from services.common.errors import handle_errors
from services.common.messages import backbone_info_to_proto, observation_spec
from services.common.observations import ObservationMetrics
from services.common.server import ServerConfig, ServerHandle, build_server, serve_forever
from services.embedding.core import EmbeddingCore, EmbeddingLimits, LimitExceeded

logger = logging.getLogger(__name__)

SERVICE_NAME = service_full_name(embedding_pb2, "Embedding")
POLICY_SERVICE_NAME = service_full_name(policy_pb2, "Policy")
ERRORS: dict[type[Exception], grpc.StatusCode] = {LimitExceeded: grpc.StatusCode.RESOURCE_EXHAUSTED}


@dataclass
class EmbeddingServiceConfig:
    """The embedding service: which checkpoint, on what device, request limits, where to listen."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig, metadata={"help": "model"})
    limits: EmbeddingLimits = field(default_factory=EmbeddingLimits, metadata={"flatten": True})
    serve_policy: bool = field(
        default=False, metadata={"help": "also serve att.v1.Policy from the same model (one vision pass)"}
    )
    chunk_length: int = field(
        default=0,
        metadata={
            "help": "actions per chunk when serving Policy, as the policy service's --chunk-length; 0: all",
            "aliases": ("policy-chunk-length",),
        },
    )
    batching: BatchingConfig = field(
        default_factory=BatchingConfig,
        metadata={
            "help": "dynamic batching of concurrent Embed (and, with serve_policy, PredictChunk) calls"
        },
    )
    # A waiting caller holds a server thread: enough threads that concurrent calls can fill a batch.
    server: ServerConfig = field(
        default_factory=lambda: ServerConfig(max_workers=BATCHING_SERVER_WORKERS),
        metadata={"help": "gRPC server"},
    )

    def __post_init__(self) -> None:
        if self.chunk_length < 0:
            raise ValueError(f"chunk_length: must be >= 0, got {self.chunk_length}")


class EmbeddingServicer(embedding_pb2_grpc.EmbeddingServicer):
    def __init__(self, core: EmbeddingCore, max_instruction_chars: int, registry: CollectorRegistry):
        self.core = core
        self.info = core.backbone.info
        self.spec = observation_spec(self.info, max_instruction_chars, require_state=False)
        self.observation_metrics = ObservationMetrics(registry)  # shared with a policy served beside it
        self.frames = self.observation_metrics.of("embedding")
        self.embedded = Counter(
            "att_embedded_observations_total", "Observations embedded.", registry=registry
        )
        self.thinks = Counter(
            "att_think_total", "Think generations by parse result.", ["result"], registry=registry
        )
        for result in ("parsed", "unparsed"):  # at zero from startup, so rate() works before the first Think
            self.thinks.labels(result)

    @handle_errors(extra=ERRORS)
    def Embed(
        self, request: embedding_pb2.EmbedRequest, context: grpc.ServicerContext
    ) -> embedding_pb2.EmbedResponse:
        self.core.check_batch("observations", len(request.observations))
        observations = [
            self.frames.decoded(msg, self.spec, field=f"observations[{i}]")
            for i, msg in enumerate(request.observations)
        ]
        result = self.core.embed(observations, list(request.episode_ids), context.time_remaining())
        self.embedded.inc(len(observations))
        return embedding_pb2.EmbedResponse(
            z_vis=to_proto(result.z_vis),
            z_text=to_proto(result.z_text),
            z_fused=to_proto(result.z_fused),
            backbone_id=self.info.backbone_id,
        )

    @handle_errors(extra=ERRORS)
    def EmbedText(
        self, request: embedding_pb2.EmbedTextRequest, context: grpc.ServicerContext
    ) -> embedding_pb2.EmbedTextResponse:
        z_text = self.core.embed_text(list(request.texts))
        return embedding_pb2.EmbedTextResponse(z_text=to_proto(z_text), backbone_id=self.info.backbone_id)

    @handle_errors(extra=ERRORS)
    def Think(
        self, request: embedding_pb2.ThinkRequest, context: grpc.ServicerContext
    ) -> embedding_pb2.ThinkResponse:
        if not request.HasField("observation"):
            raise ValueError("observation: is required")
        observation = self.frames.decoded(request.observation, self.spec, field="observation")
        result = self.core.think(observation, int(request.max_new_tokens))
        self.thinks.labels("parsed" if result.parsed else "unparsed").inc()
        response = embedding_pb2.ThinkResponse(
            parsed=result.parsed,
            raw_text=result.raw_text,
            objects=result.objects,
            target=result.target,
            steps=result.steps,
            enriched_instruction=result.enriched_instruction,
            backbone_id=self.info.backbone_id,
            parse_error=result.parse_error,
        )
        if result.z_text is not None:
            to_proto(result.z_text, out=response.z_text)
        return response

    @handle_errors()
    def GetBackboneInfo(
        self, request: tensor_pb2.GetBackboneInfoRequest, context: grpc.ServicerContext
    ) -> tensor_pb2.BackboneInfo:
        return backbone_info_to_proto(self.info)


@dataclass
class EmbeddingServer:
    server: grpc.Server
    port: int
    handle: ServerHandle
    servicer: EmbeddingServicer
    backbone: Backbone
    policy_servicer: policy_pb2_grpc.PolicyServicer | None = None

    def stop(self, grace_s: float | None = 0.0) -> None:
        self.handle.stop(grace_s)
        for core in (self.servicer.core, getattr(self.policy_servicer, "core", None)):
            if core is not None and core.batcher is not None:
                core.batcher.close()


def build_embedding_server(
    config: EmbeddingServiceConfig, backbone: Backbone | None = None
) -> EmbeddingServer:
    """Loads the backbone (unless one is given to share), starts the server and marks it SERVING."""
    from services.policy.embedded import embedded_policy

    backbone = backbone if backbone is not None else load_backbone(config.backbone)
    limits = config.limits
    default_new_tokens = min(config.backbone.think_max_new_tokens, limits.max_new_tokens)
    registry = CollectorRegistry()
    rows = batch_rows_histogram("att_embed_batch_rows", "Embed", registry)
    core = EmbeddingCore(backbone, limits, default_new_tokens, config.batching, rows.observe)
    servicer = EmbeddingServicer(core, limits.max_instruction_chars, registry)
    policy = None
    names = [SERVICE_NAME]
    if config.serve_policy:
        policy = embedded_policy(
            backbone,
            config.chunk_length or None,
            limits.max_instruction_chars,
            registry,
            config.batching,
            servicer.observation_metrics,
        )
        names.append(POLICY_SERVICE_NAME)

    def register(server: grpc.Server) -> None:
        embedding_pb2_grpc.add_EmbeddingServicer_to_server(servicer, server)
        if policy is not None:
            policy.register(server)

    server, port, handle = build_server(config.server, register, names, registry=registry)
    handle.mark_serving()
    return EmbeddingServer(
        server, port, handle, servicer, backbone, None if policy is None else policy.servicer
    )


def serve(config: EmbeddingServiceConfig) -> None:
    built = build_embedding_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)
