"""Policy servicer: Reset, PredictChunk, GetBackboneInfo over a PolicyBackend (lerobot VLA or retrieval)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import grpc
import numpy as np
from prometheus_client import CollectorRegistry, Counter

from att_wire.pb import policy_pb2, policy_pb2_grpc, tensor_pb2
from att_wire.services import service_full_name
from att_wire.tensors import from_proto, to_proto
from backbone import BackboneConfig, ChunkRequest, RTCConditioning, RTCUnsupported
from services.common.batching import BATCHING_SERVER_WORKERS, BatchingConfig, batch_rows_histogram
from services.common.errors import handle_errors
from services.common.messages import backbone_info_to_proto, observation_spec
from services.common.observations import ObservationMetrics
from services.common.server import ServerConfig, ServerHandle, build_server, serve_forever
from services.policy.backend import PolicyBackend
from services.policy.core import PolicyCore

logger = logging.getLogger(__name__)

SERVICE_NAME = service_full_name(policy_pb2, "Policy")
BACKENDS = ("lerobot", "retrieval")


@dataclass
class PolicyServiceConfig:
    """The policy service: which backend and checkpoint, chunk length, where to listen."""

    backend: str = field(
        default="lerobot", metadata={"help": f"where chunks come from: {' or '.join(BACKENDS)}"}
    )
    backbone: BackboneConfig = field(default_factory=BackboneConfig, metadata={"help": "lerobot model"})
    chunk_length: int = field(default=0, metadata={"help": "actions per chunk; 0: the policy's chunk size"})
    retrieval_library: str = field(
        default="",
        metadata={"help": "demonstration library of the retrieval backend (services/policy/retrieval.py)"},
    )
    retrieval_vision: bool = field(
        default=False,
        metadata={
            "help": "the retrieval backend also sends each chunk's z_vis (one vision pass of the backbone per "
            "chunk; a VLA policy has it from its own pass) for the gateway's run-time monitor"
        },
    )
    max_instruction_chars: int = field(default=1024, metadata={"help": "longest observation instruction"})
    batching: BatchingConfig = field(
        default_factory=BatchingConfig,
        metadata={"help": "dynamic batching of concurrent PredictChunk calls (the lerobot backend)"},
    )
    # A waiting caller holds a server thread: enough threads that concurrent calls can fill a batch.
    server: ServerConfig = field(
        default_factory=lambda: ServerConfig(max_workers=BATCHING_SERVER_WORKERS),
        metadata={"help": "gRPC server"},
    )

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: must be one of {BACKENDS}, got {self.backend!r}")
        if self.chunk_length < 0:
            raise ValueError(f"chunk_length: must be >= 0, got {self.chunk_length}")
        if self.max_instruction_chars < 1:
            raise ValueError(f"max_instruction_chars: must be >= 1, got {self.max_instruction_chars}")


class PolicyServicer(policy_pb2_grpc.PolicyServicer):
    def __init__(
        self,
        core: PolicyCore,
        max_instruction_chars: int,
        registry: CollectorRegistry,
        observation_metrics: ObservationMetrics | None = None,
    ):
        """``observation_metrics``: those already in ``registry`` (an embedding service's, beside it); None: its own."""
        self.core = core
        info = core.backend.info
        self.spec = observation_spec(info, max_instruction_chars, require_state=True)
        self.frames = (observation_metrics or ObservationMetrics(registry)).of("policy")
        self.chunks = Counter(
            "att_policy_chunks_total",
            "Action chunks served, by whether the vision pass was shared.",
            ["vision"],
            registry=registry,
        )
        for vision in ("shared", "own"):  # at zero from startup, so rate() works before the first chunk
            self.chunks.labels(vision)

    @handle_errors()
    def Reset(
        self, request: policy_pb2.ResetRequest, context: grpc.ServicerContext
    ) -> policy_pb2.ResetResponse:
        self.core.reset(request.episode_id)
        return policy_pb2.ResetResponse()

    @handle_errors({RTCUnsupported: grpc.StatusCode.FAILED_PRECONDITION})
    def PredictChunk(
        self, request: policy_pb2.PredictChunkRequest, context: grpc.ServicerContext
    ) -> policy_pb2.PredictChunkResponse:
        if not request.episode_id.strip():
            raise ValueError("episode_id: must not be empty")
        if not request.HasField("observation"):
            raise ValueError("observation: is required")
        observation = self.frames.decoded(request.observation, self.spec, field="observation")
        rtc = self._rtc(request)
        # z_vis whenever the backend can give it: the gateway's run-time monitor scores it.
        want_z_vis = self.core.backend.capabilities.z_vis
        chunk = ChunkRequest(request.episode_id, observation, int(request.chunk_length), rtc, want_z_vis)
        result = self.core.predict_chunk(chunk, context.time_remaining())
        reused = result.reused_vision_features
        self.chunks.labels("shared" if reused else "own").inc()
        response = policy_pb2.PredictChunkResponse(
            actions=to_proto(result.actions), reused_vision_features=reused
        )
        if result.z_vis is not None:
            response.z_vis.CopyFrom(to_proto(np.asarray(result.z_vis, dtype=np.float32).reshape(1, -1)))
        return response

    def _rtc(self, request: policy_pb2.PredictChunkRequest) -> RTCConditioning | None:
        """The request's real-time chunking conditioning, checked (INVALID_ARGUMENT naming the field)."""
        delay = int(request.rtc_inference_delay)
        if not request.HasField("rtc_prefix"):
            if delay:
                raise ValueError("rtc_inference_delay: only with rtc_prefix")
            return None
        info = self.core.backend.info
        prefix = from_proto(request.rtc_prefix, "rtc_prefix", dtype="float32", ndim=2, finite=True)
        if prefix.shape[1] != info.action_dim or not 1 <= prefix.shape[0] <= info.chunk_length:
            raise ValueError(
                f"rtc_prefix: must be (H, {info.action_dim}) with 1 <= H <= {info.chunk_length}, "
                f"got {tuple(prefix.shape)}"
            )
        if not 0 <= delay <= prefix.shape[0]:
            raise ValueError(
                f"rtc_inference_delay: must be in [0, {prefix.shape[0]}] (rtc_prefix's H), got {delay}"
            )
        return RTCConditioning(np.asarray(prefix, dtype=np.float32), delay)

    @handle_errors()
    def GetBackboneInfo(
        self, request: tensor_pb2.GetBackboneInfoRequest, context: grpc.ServicerContext
    ) -> tensor_pb2.BackboneInfo:
        return backbone_info_to_proto(self.core.backend.info)


def policy_core(
    backend: PolicyBackend, batching: BatchingConfig | None, registry: CollectorRegistry
) -> PolicyCore:
    """The core over ``backend``, batching as ``batching`` says, with its batch-size histogram in ``registry``."""
    rows = batch_rows_histogram("att_policy_batch_rows", "PredictChunk", registry)
    return PolicyCore(backend, batching, rows.observe)


def make_backend(config: PolicyServiceConfig) -> PolicyBackend:
    if config.backend == "lerobot":
        from backbone import load_backbone
        from services.policy.backend import LerobotPolicyBackend

        return LerobotPolicyBackend(load_backbone(config.backbone), config.chunk_length or None)
    # The retrieval backend builds itself from this configuration.
    from services.policy.retrieval import create_backend

    return create_backend(config)


@dataclass
class PolicyServer:
    server: grpc.Server
    port: int
    handle: ServerHandle
    servicer: PolicyServicer

    def stop(self, grace_s: float | None = 0.0) -> None:
        self.handle.stop(grace_s)
        if self.servicer.core.batcher is not None:
            self.servicer.core.batcher.close()


def build_policy_server(config: PolicyServiceConfig, backend: PolicyBackend | None = None) -> PolicyServer:
    """Builds the backend (unless one is given, e.g. sharing an embedding service's backbone), starts, SERVING."""
    backend = backend if backend is not None else make_backend(config)
    registry = CollectorRegistry()
    servicer = PolicyServicer(
        policy_core(backend, config.batching, registry), config.max_instruction_chars, registry
    )
    server, port, handle = build_server(
        config.server,
        lambda s: policy_pb2_grpc.add_PolicyServicer_to_server(servicer, s),
        [SERVICE_NAME],
        registry=registry,
    )
    handle.mark_serving()
    return PolicyServer(server, port, handle, servicer)


def serve(config: PolicyServiceConfig) -> None:
    built = build_policy_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)
