"""The gateway's wiring: discover the peers, compose the gateway on them, serve it.

Discover: connect to the embedding and policy replicas (and the router and scoring services), wait for them to be
SERVING, and learn from their backbones what observations to accept. Compose: the router (a client of the router
service, or its core in this process), the run-time monitor, shadow mode, the core and its servicer. Serve: one
gRPC server, marked SERVING last.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import grpc
from prometheus_client import CollectorRegistry

from att_wire.channel import create_channel
from att_wire.frames import encoder_input_to_proto
from att_wire.observation import ObservationSpec
from att_wire.pb import (
    embedding_pb2_grpc,
    gateway_pb2_grpc,
    policy_pb2_grpc,
    router_pb2_grpc,
    scoring_pb2,
    tensor_pb2,
)
from att_wire.services import GATEWAY_SERVICE, IDEMPOTENT, ROUTER_SERVICE, SERVICE_BY_ROLE
from detector.monitor import StepMonitor
from services.common.paths import bundle_root
from services.common.replicas import ReplicaPool, split_targets
from services.common.security import peer_channel_security
from services.common.server import ServerHandle, build_server, serve_forever
from services.gateway.config import GatewayServiceConfig
from services.gateway.core import Gateway
from services.gateway.frames import BundleFrames
from services.gateway.monitoring import load_monitor
from services.gateway.peers import (
    GrpcEmbeddingPeer,
    GrpcPolicyPeer,
    GrpcRouterPeer,
    InProcessRouterPeer,
    observation_spec,
    policy_shares_embedding,
    wait_until_serving,
)
from services.gateway.servicer import GatewayMetrics, GatewayServicer
from services.gateway.settings import GatewaySettings
from services.gateway.store import EpisodeStore
from services.router.core import RouterSettings
from services.router.embedded import EmbeddedRouter, ShadowRouter, embedded_router
from services.scoring.core import BundleExpectation

logger = logging.getLogger(__name__)

# How long a peer has to answer GetBackboneInfo / GetBundleInfo at startup (it is SERVING by then), seconds.
INFO_TIMEOUT_S = 30
# GetBundleInfo once per new bundle id, inside the first StartEpisode routed on it, seconds.
BUNDLE_FRAMES_TIMEOUT_S = 2.0


@dataclass
class GatewayServer:
    server: grpc.Server
    port: int
    handle: ServerHandle
    servicer: GatewayServicer
    channels: tuple[grpc.Channel, ...] = ()
    pools: tuple[ReplicaPool, ...] = ()

    @property
    def gateway(self) -> Gateway:
        return self.servicer.gateway

    def stop(self, grace_s: float | None = 0.0) -> None:
        self.handle.stop(grace_s)
        for channel in self.channels:
            channel.close()
        for pool in self.pools:
            pool.close()


def build_gateway_server(
    config: GatewayServiceConfig, *, clock: Callable[[], float] = time.monotonic
) -> GatewayServer:
    """Waits for the peers to be SERVING, learns the observation format from them, starts, marks SERVING; on a
    failed start, closes what it opened."""
    peers = connect_peers(config)
    try:
        wait_for_peers(peers, config.startup_timeout_s)
        embedding_info, policy_info = fetch_backbone_info(peers)
        registry = CollectorRegistry()
        router, local_router = compose_router(config, peers, embedding_info, registry)
        servicer = compose_gateway(config, peers, router, embedding_info, policy_info, registry, clock)
        server, port, handle = start_server(config, servicer, local_router, registry)
    except BaseException:
        peers.close()
        raise
    handle.mark_serving()
    spec = servicer.gateway.spec
    logger.info(
        "gateway accepts cameras %s, image %s, state %s", spec.cameras, spec.image_shape, spec.state_dim
    )
    return GatewayServer(server, port, handle, servicer, peers.channels, peers.pools)


def serve(config: GatewayServiceConfig) -> None:
    built = build_gateway_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)


# ---- discover ----------------------------------------------------------------------------------------------
@dataclass
class GatewayPeers:
    """The gateway's connections: a replica pool each for embedding and policy (one pool when the same servers
    serve both, serve_policy, so that an episode's first chunk runs where its Embed cached the vision features),
    and the router's and scoring's channels (None when not used)."""

    embedding: ReplicaPool
    policy: ReplicaPool
    router: grpc.Channel | None = None
    scoring: grpc.Channel | None = None

    @property
    def shared(self) -> bool:
        return self.policy is self.embedding

    @property
    def pools(self) -> tuple[ReplicaPool, ...]:
        return (self.embedding,) if self.shared else (self.embedding, self.policy)

    @property
    def channels(self) -> tuple[grpc.Channel, ...]:
        """The channels outside the pools (which close their own)."""
        return tuple(channel for channel in (self.router, self.scoring) if channel is not None)

    def close(self) -> None:
        for channel in self.channels:
            channel.close()
        for pool in self.pools:
            pool.close()


def connect_peers(config: GatewayServiceConfig) -> GatewayPeers:
    """Channels to every peer (connecting lazily); embedding and policy may be replicas (a target list)."""
    security = peer_channel_security(config.server.tls_dir)

    def make_channel(target: str, tls_server_name: str | None = None) -> grpc.Channel:
        return create_channel(
            target,
            idempotent=IDEMPOTENT,
            max_message_bytes=config.server.max_message_bytes,
            tls_server_name=tls_server_name,
            **security,
        )

    embedding = ReplicaPool("embedding", config.embedding_target, make_channel)
    peers = GatewayPeers(embedding, embedding)
    try:
        if split_targets(config.policy_target) != split_targets(config.embedding_target):
            peers.policy = ReplicaPool("policy", config.policy_target, make_channel)
        if not config.route_in_process:
            peers.router = make_channel(config.router_target)
        if config.scoring_target:
            peers.scoring = make_channel(config.scoring_target)
    except BaseException:
        peers.close()
        raise
    return peers


def wait_for_peers(peers: GatewayPeers, timeout_s: float) -> None:
    """Every replica and service SERVING (grpc.health.v1), or TimeoutError."""
    for role, pool in (("embedding", peers.embedding), ("policy", peers.policy)):
        for replica in pool.replicas:
            wait_until_serving(replica.channel, SERVICE_BY_ROLE[role], timeout_s)
    for role, channel in (("router", peers.router), ("scoring", peers.scoring)):
        if channel is not None:
            wait_until_serving(channel, SERVICE_BY_ROLE[role], timeout_s)


def fetch_backbone_info(peers: GatewayPeers) -> tuple[tensor_pb2.BackboneInfo, tensor_pb2.BackboneInfo]:
    """What the embedding and the policy services' backbones are (the first replica of each speaks for all)."""
    request = tensor_pb2.GetBackboneInfoRequest()
    embedding = embedding_pb2_grpc.EmbeddingStub(peers.embedding.replicas[0].channel)
    policy = policy_pb2_grpc.PolicyStub(peers.policy.replicas[0].channel)
    return (
        embedding.GetBackboneInfo(request, timeout=INFO_TIMEOUT_S),
        policy.GetBackboneInfo(request, timeout=INFO_TIMEOUT_S),
    )


# ---- compose -----------------------------------------------------------------------------------------------
def compose_router(
    config: GatewayServiceConfig,
    peers: GatewayPeers,
    embedding_info: tensor_pb2.BackboneInfo,
    registry: CollectorRegistry,
) -> tuple[InProcessRouterPeer | GrpcRouterPeer, EmbeddedRouter | None]:
    """The router service's client, or with route_in_process the router's core in this process on its own copy
    of the bundle (and then also that router, to serve att.v1.Router here)."""
    if config.route_in_process:
        local = embedded_router(
            config.bundle,
            bundle_root(config.bundle_root),
            _bundle_expectation(embedding_info),
            peers.embedding.replicas[0].channel,
            registry,
            RouterSettings(
                think_timeout_s=config.think_timeout_s,
                think_max_new_tokens=config.think_max_new_tokens,
                on_scoring_failure=config.settings.on_downstream_failure,
            ),
        )
        return InProcessRouterPeer(local), local
    if peers.router is None:  # connect_peers opens it whenever the router is not in process
        raise RuntimeError("router_target: no channel to the router service")
    check_router_bundle(peers.router, embedding_info)
    return GrpcRouterPeer(peers.router), None


def check_router_bundle(router: grpc.Channel, embedding_info: tensor_pb2.BackboneInfo) -> None:
    """Warns when the router's bundle was calibrated on another backbone than the embedding service runs."""
    bundle_info = router_pb2_grpc.RouterStub(router).GetBundleInfo(
        scoring_pb2.GetBundleInfoRequest(), timeout=INFO_TIMEOUT_S
    )
    if (
        bundle_info.backbone_id
        and embedding_info.backbone_id
        and bundle_info.backbone_id != embedding_info.backbone_id
    ):
        logger.warning(
            "the router's bundle %s was calibrated on %r but the embedding service runs %r",
            bundle_info.bundle_id,
            bundle_info.backbone_id,
            embedding_info.backbone_id,
        )


def compose_gateway(
    config: GatewayServiceConfig,
    peers: GatewayPeers,
    router: InProcessRouterPeer | GrpcRouterPeer,
    embedding_info: tensor_pb2.BackboneInfo,
    policy_info: tensor_pb2.BackboneInfo,
    registry: CollectorRegistry,
    clock: Callable[[], float],
) -> GatewayServicer:
    """The core on its peers, and its servicer with the gateway's metrics."""
    spec = observation_spec(embedding_info, policy_info, config.max_instruction_chars)
    settings = first_chunk_settings(config, peers)
    info = advertised_backbone_info(embedding_info, policy_info, spec)
    metrics = GatewayMetrics(registry)
    monitor = load_run_time_monitor(config, info)
    gateway = Gateway(
        GrpcEmbeddingPeer(peers.embedding, bind_episodes=peers.shared),
        router,
        GrpcPolicyPeer(peers.policy),
        spec,
        settings,
        action_dim=policy_info.action_dim or None,
        store=EpisodeStore(config.episode_store) if config.episode_store else None,
        clock=clock,
        on_episode_closed=metrics.episode_closed,
        shadow=shadow_router(config, embedding_info, registry),
        monitor=monitor,
    )
    return GatewayServicer(gateway, metrics, info, bundle_frames_of(router))


def bundle_frames_of(router: InProcessRouterPeer | GrpcRouterPeer) -> BundleFrames:
    """What each bundle the router serves was calibrated on: its own holder's answer when routing in process,
    else the router service's GetBundleInfo."""
    if isinstance(router, InProcessRouterPeer):
        holder = router.router.holder
        return BundleFrames(
            lambda: (str(holder.info.get("bundle_id", "")), str(holder.info.get("frame_encoding", "")))
        )
    stub = router_pb2_grpc.RouterStub(router.channel)

    def current() -> tuple[str, str]:
        info = stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=BUNDLE_FRAMES_TIMEOUT_S)
        return info.bundle_id, info.frame_encoding

    return BundleFrames(current)


def first_chunk_settings(config: GatewayServiceConfig, peers: GatewayPeers) -> GatewaySettings:
    """The core's settings, the speculative first chunk off when the policy shares the embedding service's model
    (its first chunk reuses Embed's vision pass, so it must come after Embed)."""
    settings = config.settings
    if settings.speculative_first_chunk and policy_shares_embedding(
        config.policy_target, config.embedding_target, peers.policy.replicas[0].channel
    ):
        logger.info("the policy shares the embedding service's model: first chunks follow Embed")
        return replace(settings, speculative_first_chunk=False)
    return settings


def advertised_backbone_info(
    embedding_info: tensor_pb2.BackboneInfo, policy_info: tensor_pb2.BackboneInfo, spec: ObservationSpec
) -> tensor_pb2.BackboneInfo:
    """The gateway's GetBackboneInfo: the embedding service's, with the observations it accepts (the encoder
    inputs a client may resize to included) and the policy's action size."""
    info = tensor_pb2.BackboneInfo()
    info.CopyFrom(embedding_info)
    if not info.cameras:
        info.cameras.extend(spec.cameras)
    del info.camera_inputs[:]
    for entry in spec.encoder_inputs:
        encoder_input_to_proto(entry, info.camera_inputs.add())
    info.state_dim = spec.state_dim or 0
    info.action_dim = policy_info.action_dim
    return info


def load_run_time_monitor(config: GatewayServiceConfig, info: tensor_pb2.BackboneInfo) -> StepMonitor | None:
    """The monitor of --monitor-bundle, which must fit the backbone; None without one."""
    if not config.monitor_bundle:
        return None
    monitor = load_monitor(config.monitor_bundle, info.vision_dim, info.text_dim, info.backbone_id)
    logger.info("run-time monitor on (alpha %s, on_alarm %s)", monitor.alpha, config.settings.on_alarm)
    return monitor


def shadow_router(
    config: GatewayServiceConfig, embedding_info: tensor_pb2.BackboneInfo, registry: CollectorRegistry
) -> ShadowRouter:
    """Shadow mode's router, inactive until ShadowBundle names a candidate under the bundle root."""
    return ShadowRouter(bundle_root(config.bundle_root), _bundle_expectation(embedding_info), registry)


def _bundle_expectation(embedding_info: tensor_pb2.BackboneInfo) -> BundleExpectation:
    """What the in-process router's bundle must match: the embedding service's backbone and dimensions."""
    return BundleExpectation(
        embedding_info.backbone_id or None, embedding_info.vision_dim or None, embedding_info.text_dim or None
    )


# ---- serve -------------------------------------------------------------------------------------------------
def start_server(
    config: GatewayServiceConfig,
    servicer: GatewayServicer,
    local_router: EmbeddedRouter | None,
    registry: CollectorRegistry,
) -> tuple[grpc.Server, int, ServerHandle]:
    """att.v1.Gateway, and att.v1.Router for the router in process (its bundle is reloaded here, as the router
    service's would be)."""

    def add_servicers(server: grpc.Server) -> None:
        gateway_pb2_grpc.add_GatewayServicer_to_server(servicer, server)
        if local_router is not None:
            local_router.register(server)

    services = [GATEWAY_SERVICE] + ([ROUTER_SERVICE] if local_router is not None else [])
    return build_server(config.server, add_servicers, services, registry=registry)
