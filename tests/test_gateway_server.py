"""The gateway's wiring (services/gateway/server.py): which connections it opens, that a failed start closes
every one of them, and what it advertises. Real synthetic peers in process on port 0."""

from __future__ import annotations

import grpc
import pytest

from att_wire.observation import ObservationSpec
from att_wire.pb import tensor_pb2
from services.common.config import cache_dir
from services.gateway import server as gateway_server
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import (
    GatewayPeers,
    advertised_backbone_info,
    build_gateway_server,
    connect_peers,
    first_chunk_settings,
)
from services.gateway.settings import GatewaySettings
from services.scoring.server import ScoringServiceConfig, build_scoring_server
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    start_synthetic_embedding,
    start_synthetic_policy,
)


def _closed(channel: grpc.Channel) -> bool:
    try:
        channel.unary_unary("/att.v1.Nothing/Nothing")(b"", timeout=0.01)
    except ValueError as exc:
        return "closed channel" in str(exc)
    except grpc.RpcError:
        return False
    return False


def _all_channels(peers: GatewayPeers) -> list[grpc.Channel]:
    return [*peers.channels, *(replica.channel for pool in peers.pools for replica in pool.replicas)]


def test_one_pool_when_the_policy_is_the_embedding_service_and_no_router_channel_in_process():
    shared = connect_peers(
        GatewayServiceConfig(
            embedding_target="127.0.0.1:1", policy_target="127.0.0.1:1", router_target="127.0.0.1:2"
        )
    )
    try:
        assert shared.shared and shared.pools == (shared.embedding,)
        assert shared.router is not None and shared.scoring is None and shared.channels == (shared.router,)
    finally:
        shared.close()
    apart = connect_peers(
        GatewayServiceConfig(
            embedding_target="127.0.0.1:1",
            policy_target="127.0.0.1:3,127.0.0.1:4",
            scoring_target="127.0.0.1:5",
            route_in_process=True,
        )
    )
    channels = _all_channels(apart)
    assert not apart.shared and len(apart.policy.replicas) == 2 and apart.router is None
    assert apart.channels == (apart.scoring,)
    apart.close()
    assert len(channels) == 4 and all(_closed(c) for c in channels)


def test_a_failed_start_closes_every_channel_it_opened(monkeypatch):
    backbone = SyntheticBackbone()
    bundle = str(cached_synthetic_bundle(cache_dir(), backbone, seed=0))
    embedding, policy = start_synthetic_embedding(backbone), start_synthetic_policy(backbone)
    scoring = build_scoring_server(ScoringServiceConfig(bundle=bundle))
    opened: list[grpc.Channel] = []

    def connect_and_keep(config: GatewayServiceConfig) -> GatewayPeers:
        peers = connect_peers(config)
        opened.extend(_all_channels(peers))
        return peers

    monkeypatch.setattr(gateway_server, "connect_peers", connect_and_keep)
    config = GatewayServiceConfig(
        embedding_target=embedding.target,
        policy_target=policy.target,
        scoring_target=f"127.0.0.1:{scoring.port}",
        route_in_process=True,
        bundle=bundle,
        monitor_bundle=bundle,  # a bundle without a monitor: refused after every peer answered
        startup_timeout_s=30.0,
    )
    try:
        with pytest.raises(ValueError, match="^monitor_bundle: bundle .* has no monitor"):
            build_gateway_server(config)
    finally:
        for peer in (embedding, policy, scoring):
            peer.stop()
    assert len(opened) == 3 and all(_closed(c) for c in opened)


def test_the_speculative_first_chunk_is_off_when_the_policy_shares_the_embedding_model():
    on = GatewaySettings(speculative_first_chunk=True)
    shared = GatewayServiceConfig(
        embedding_target="127.0.0.1:1", policy_target="127.0.0.1:1", router_target="127.0.0.1:2", settings=on
    )
    peers = connect_peers(shared)
    try:
        assert not first_chunk_settings(shared, peers).speculative_first_chunk
        assert first_chunk_settings(shared, peers).on_alarm == on.on_alarm
    finally:
        peers.close()


def test_the_gateway_advertises_the_embedding_backbone_with_what_it_accepts():
    embedding = tensor_pb2.BackboneInfo(backbone_id="smolvla", vision_dim=960, text_dim=960)
    policy = tensor_pb2.BackboneInfo(action_dim=7, state_dim=8, cameras=["top", "wrist"])
    spec = ObservationSpec(cameras=("top", "wrist"), image_shape=(64, 64), state_dim=8)
    info = advertised_backbone_info(embedding, policy, spec)
    assert (info.backbone_id, info.vision_dim, info.action_dim, info.state_dim) == ("smolvla", 960, 7, 8)
    assert list(info.cameras) == ["top", "wrist"] and not embedding.cameras  # a copy
