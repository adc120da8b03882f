"""The gateway's wiring: peers over gRPC (or the router in process), the core, the servicer, the server."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import grpc
from prometheus_client import CollectorRegistry

from att_wire.channel import create_channel
from att_wire.pb import (
    embedding_pb2_grpc,
    gateway_pb2_grpc,
    policy_pb2_grpc,
    router_pb2_grpc,
    scoring_pb2,
    tensor_pb2,
)
from att_wire.services import GATEWAY_SERVICE, IDEMPOTENT, ROUTER_SERVICE, SERVICE_BY_ROLE
from services.common.paths import bundle_root
from services.common.replicas import ReplicaPool, split_targets
from services.common.security import peer_channel_security
from services.common.server import ServerHandle, build_server, serve_forever
from services.gateway.config import GatewayServiceConfig
from services.gateway.core import Gateway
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
from services.gateway.store import EpisodeStore
from services.router.core import RouterSettings
from services.router.embedded import ShadowRouter, embedded_router
from services.scoring.core import BundleExpectation

logger = logging.getLogger(__name__)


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
    """Waits for the peers to be SERVING, learns the observation format from them, starts, marks SERVING."""
    max_bytes = config.server.max_message_bytes
    router_target = "" if config.route_in_process else config.router_target
    security = peer_channel_security(config.server.tls_dir)

    def make_channel(target: str, tls_server_name: str | None = None) -> grpc.Channel:
        return create_channel(
            target,
            idempotent=IDEMPOTENT,
            max_message_bytes=max_bytes,
            tls_server_name=tls_server_name,
            **security,
        )

    # Embedding and policy may be replicas (a target list): a pool of channels each, one pool when they are the
    # same servers (serve_policy), so an episode's first chunk runs where its Embed cached the vision features.
    embedding_pool = ReplicaPool("embedding", config.embedding_target, make_channel)
    shared = split_targets(config.policy_target) == split_targets(config.embedding_target)
    try:
        policy_pool = embedding_pool if shared else ReplicaPool("policy", config.policy_target, make_channel)
    except BaseException:
        embedding_pool.close()
        raise
    pools = (embedding_pool,) if shared else (embedding_pool, policy_pool)
    channels = {
        name: make_channel(target)
        for name, target in (("router", router_target), ("scoring", config.scoring_target))
        if target
    }
    try:
        for name, pool in (("embedding", embedding_pool), ("policy", policy_pool)):
            for replica in pool.replicas:
                wait_until_serving(replica.channel, SERVICE_BY_ROLE[name], config.startup_timeout_s)
        for name, channel in channels.items():
            wait_until_serving(channel, SERVICE_BY_ROLE[name], config.startup_timeout_s)
        channels["embedding"] = embedding_pool.replicas[0].channel
        channels["policy"] = policy_pool.replicas[0].channel
        request = tensor_pb2.GetBackboneInfoRequest()
        embedding_info = embedding_pb2_grpc.EmbeddingStub(channels["embedding"]).GetBackboneInfo(
            request, timeout=30
        )
        policy_info = policy_pb2_grpc.PolicyStub(channels["policy"]).GetBackboneInfo(request, timeout=30)
        registry = CollectorRegistry()
        local_router = None
        if config.route_in_process:
            local_router = embedded_router(
                config.bundle,
                bundle_root(config.bundle_root),
                _bundle_expectation(embedding_info),
                channels["embedding"],
                registry,
                RouterSettings(
                    think_timeout_s=config.think_timeout_s,
                    think_max_new_tokens=config.think_max_new_tokens,
                    on_scoring_failure=config.settings.on_downstream_failure,
                ),
            )
        else:
            bundle_info = router_pb2_grpc.RouterStub(channels["router"]).GetBundleInfo(
                scoring_pb2.GetBundleInfoRequest(), timeout=30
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
        spec = observation_spec(embedding_info, policy_info, config.max_instruction_chars)
        settings = config.settings
        if settings.speculative_first_chunk and policy_shares_embedding(
            config.policy_target, config.embedding_target, channels["policy"]
        ):
            settings = replace(settings, speculative_first_chunk=False)
            logger.info("the policy shares the embedding service's model: first chunks follow Embed")
        info = tensor_pb2.BackboneInfo()
        info.CopyFrom(embedding_info)
        if not info.cameras:
            info.cameras.extend(spec.cameras)
        info.state_dim = spec.state_dim or 0
        info.action_dim = policy_info.action_dim
        metrics = GatewayMetrics(registry)
        monitor = None
        if config.monitor_bundle:
            monitor = load_monitor(
                config.monitor_bundle, info.vision_dim, info.text_dim, embedding_info.backbone_id
            )
            logger.info("run-time monitor on (alpha %s, on_alarm %s)", monitor.alpha, settings.on_alarm)
        router: InProcessRouterPeer | GrpcRouterPeer = (
            GrpcRouterPeer(channels["router"]) if local_router is None else InProcessRouterPeer(local_router)
        )
        gateway = Gateway(
            GrpcEmbeddingPeer(embedding_pool, bind_episodes=shared),
            router,
            GrpcPolicyPeer(policy_pool),
            spec,
            settings,
            action_dim=policy_info.action_dim or None,
            store=EpisodeStore(config.episode_store) if config.episode_store else None,
            clock=clock,
            on_episode_closed=metrics.episode_closed,
            # inactive until ShadowBundle names a candidate under the bundle root
            shadow=ShadowRouter(
                bundle_root(config.bundle_root), _bundle_expectation(embedding_info), registry
            ),
            monitor=monitor,
        )
        servicer = GatewayServicer(gateway, metrics, info)

        def add_servicers(s: grpc.Server) -> None:
            gateway_pb2_grpc.add_GatewayServicer_to_server(servicer, s)
            if local_router is not None:  # its bundle is reloaded here, as the router service's would be
                local_router.register(s)

        server, port, handle = build_server(
            config.server,
            add_servicers,
            [GATEWAY_SERVICE] + ([ROUTER_SERVICE] if local_router else []),
            registry=registry,
        )
    except BaseException:
        for name, channel in channels.items():
            if name not in ("embedding", "policy"):
                channel.close()
        for pool in pools:
            pool.close()
        raise
    handle.mark_serving()
    logger.info(
        "gateway accepts cameras %s, image %s, state %s", spec.cameras, spec.image_shape, spec.state_dim
    )
    others = tuple(c for name, c in channels.items() if name not in ("embedding", "policy"))
    return GatewayServer(server, port, handle, servicer, others, pools)


def _bundle_expectation(embedding_info: tensor_pb2.BackboneInfo) -> BundleExpectation:
    """What the in-process router's bundle must match: the embedding service's backbone and dimensions."""
    return BundleExpectation(
        embedding_info.backbone_id or None, embedding_info.vision_dim or None, embedding_info.text_dim or None
    )


def serve(config: GatewayServiceConfig) -> None:
    built = build_gateway_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)
