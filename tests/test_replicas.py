"""Replicas behind the gateway: round_robin over address lists, the policy's episode affinity, an episode whose
policy replica died moving to a live one, NOT_FOUND naming the gateway replica, the plaintext health port."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from att_wire.channel import balanced_target, create_channel
from att_wire.client import GatewayClient
from att_wire.observation import observation_dict_to_proto
from att_wire.pb import policy_pb2, policy_pb2_grpc
from detector import CalibrationBundle
from services.common.config import cache_dir
from services.common.replicas import ReplicaPool, resolve_addresses, split_targets
from services.common.server import ServerConfig
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import build_gateway_server
from services.gateway.settings import GatewaySettings
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_synthetic_embedding,
    start_synthetic_policy,
)


@pytest.fixture(scope="module")
def world():
    backbone = SyntheticBackbone()
    path = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    cases = embeddings_by_decision(CalibrationBundle.load(path), backbone)
    backbone.embeddings["act task"] = cases[0]
    return backbone, path


def test_balanced_target_turns_address_lists_into_one_resolver_target():
    assert balanced_target("127.0.0.1:1,127.0.0.2:2") == "ipv4:127.0.0.1:1,127.0.0.2:2"
    assert balanced_target("[::1]:1, [::1]:2") == "ipv6:[::1]:1,[::1]:2"
    assert balanced_target("dns:///policy:50055") == "dns:///policy:50055"
    assert balanced_target("policy:50055") == "policy:50055"
    with pytest.raises(ValueError, match="dns:///"):
        balanced_target("policy-0:50055,policy-1:50055")
    with pytest.raises(ValueError, match="no port"):
        balanced_target("127.0.0.1,127.0.0.2:2")
    with pytest.raises(ValueError, match="mixes"):
        balanced_target("127.0.0.1:1,[::1]:2")
    assert split_targets("a:1, b:2") == ("a:1", "b:2")
    with pytest.raises(ValueError, match="empty entry"):
        split_targets("a:1,,b:2")


def test_an_address_list_channel_spreads_calls_round_robin(world):
    backbone, _ = world
    replicas = [start_synthetic_policy(backbone) for _ in range(2)]
    channel = create_channel(",".join(r.target for r in replicas))
    try:
        stub = policy_pb2_grpc.PolicyStub(channel)
        obs = observation_dict_to_proto(backbone.observation("act task"))

        def call(i: int) -> None:
            stub.PredictChunk(policy_pb2.PredictChunkRequest(episode_id=f"e{i}", observation=obs), timeout=5)

        # round_robin uses a replica once its connection is up: within a few calls both are
        for i in range(50):
            call(i)
            if all(r.servicer.chunk_episodes for r in replicas):
                break
        counts = [len(r.servicer.chunk_episodes) for r in replicas]
        assert min(counts) > 0
        for i in range(10):  # both connected: calls alternate
            call(100 + i)
        assert [len(r.servicer.chunk_episodes) - c for r, c in zip(replicas, counts, strict=True)] == [5, 5]
    finally:
        channel.close()
        for r in replicas:
            r.stop()


def test_the_health_port_answers_health_only_and_follows_the_api_port(world):
    backbone, _ = world
    peer = start_synthetic_policy(backbone, ServerConfig(health_port=0))
    channel = grpc.insecure_channel(f"127.0.0.1:{peer.handle.health_port}")
    try:
        health = health_pb2_grpc.HealthStub(channel)
        request = health_pb2.HealthCheckRequest()
        assert health.Check(request, timeout=5).status == health_pb2.HealthCheckResponse.SERVING
        peer.handle.mark_not_serving()
        assert health.Check(request, timeout=5).status == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.RpcError) as err:
            policy_pb2_grpc.PolicyStub(channel).Reset(policy_pb2.ResetRequest(episode_id="e"), timeout=5)
        assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
    finally:
        channel.close()
        peer.stop()


def test_server_config_checks_the_new_fields():
    with pytest.raises(ValueError, match="max_connection_age_s"):
        ServerConfig(max_connection_age_s=0)
    with pytest.raises(ValueError, match="health_port"):
        ServerConfig(health_port=70000)
    ServerConfig(max_connection_age_s=None)  # connections that never age are allowed


def _gateway(backbone, bundle, policy_target: str, **settings):
    embedding = start_synthetic_embedding(backbone)
    gateway = build_gateway_server(
        GatewayServiceConfig(
            embedding_target=embedding.target,
            policy_target=policy_target,
            route_in_process=True,
            bundle=str(bundle),
            settings=GatewaySettings(policy_timeout_s=5.0, **settings),
            startup_timeout_s=30.0,
        )
    )
    return embedding, gateway, GatewayClient(f"127.0.0.1:{gateway.port}", timeout_s=10.0)


def test_an_episode_stays_on_its_policy_replica_and_moves_when_it_dies(world):
    backbone, bundle = world
    replicas = [start_synthetic_policy(backbone) for _ in range(2)]
    embedding, gateway, client = _gateway(backbone, bundle, ",".join(r.target for r in replicas))
    obs = backbone.observation("act task")
    try:
        episodes = [client.start_episode(obs).episode_id for _ in range(4)]
        for episode_id in episodes:
            for _ in range(2):
                assert client.step(episode_id, obs).shape == (backbone.chunk_length, backbone.action_dim)
        served = [r.servicer.chunk_episodes for r in replicas]
        home = {e: i for i, chunks in enumerate(served) for e in chunks}
        # spread over both, and every chunk of an episode (first + 2 Steps) on one replica
        assert sorted(len(chunks) for chunks in served) == [6, 6]
        assert all(served[home[e]].count(e) == 3 for e in episodes)

        dead, live = home[episodes[0]], 1 - home[episodes[0]]
        replicas[dead].stop()
        before = len(served[live])
        moved = [e for e in episodes if home[e] == dead]
        for episode_id in moved:  # moved, not failed: the next Step is served by the live replica
            assert np.isfinite(client.step(episode_id, obs)).all()
        assert served[live][before:] == moved
        fresh = client.start_episode(obs).episode_id  # a new episode goes to the live replica
        client.step(fresh, obs)
        assert served[live][-2:] == [fresh, fresh]
        for episode_id in [*episodes, fresh]:
            client.end_episode(episode_id, success=True)
        assert set(replicas[live].servicer.resets) >= {*moved, fresh}
    finally:
        client.close()
        gateway.stop()
        embedding.stop()
        for r in replicas:
            r.stop()


def _channel(target: str, tls_server_name: str | None = None) -> grpc.Channel:
    return create_channel(target, tls_server_name=tls_server_name)


def test_pool_moves_only_to_a_live_replica(world):
    backbone, _ = world
    replicas = [start_synthetic_policy(backbone) for _ in range(2)]
    pool = ReplicaPool("policy", ",".join(r.target for r in replicas), _channel)
    single = ReplicaPool("policy", replicas[0].target, _channel)
    try:
        first = pool.for_episode("e")
        assert pool.for_episode("e") is first
        assert pool.release("e") is first
        assert single.move("e", single.replicas[0]) is None  # nowhere to go: the caller's error stands
    finally:
        pool.close()
        single.close()
        for r in replicas:
            r.stop()


def test_a_dns_name_is_resolved_to_one_replica_per_address_and_followed(world):
    """A headless Service's name: a replica per resolved address; a new address takes new episodes, a vanished
    one's episodes move (the resolver is the test's, so the changes need no DNS server and no waiting)."""
    backbone, _ = world
    servers = [start_synthetic_policy(backbone) for _ in range(2)]
    answer = [servers[0].target]
    pool = ReplicaPool("policy", "dns:///policy.att.svc:50055", _channel, resolve=lambda: list(answer))
    try:
        assert [r.target for r in pool.replicas] == [servers[0].target]
        old = pool.for_episode("old")
        answer.append(servers[1].target)  # scaled up
        assert pool.refresh()
        new = {pool.for_episode(f"new-{i}").target for i in range(4)}
        assert new == {s.target for s in servers}  # the new pod takes its share of new episodes
        assert pool.for_episode("old") is old  # bound episodes stay
        answer.remove(servers[0].target)  # scaled down: the old pod is no longer resolved
        pool.refresh()
        assert pool.for_episode("old").target == servers[1].target  # moved
        answer.clear()  # a failed or empty answer keeps what is known
        assert pool.refresh() and [r.target for r in pool.replicas] == [servers[1].target]
    finally:
        pool.close()
        for s in servers:
            s.stop()
    with pytest.raises(ValueError, match="resolved to no address"):
        ReplicaPool("policy", "dns:///policy:50055", _channel, resolve=list)
    with pytest.raises(ValueError, match="dns:///host:port"):
        ReplicaPool("policy", "dns:///policy", _channel)


def test_the_system_resolver_gives_addresses_as_targets():
    assert "127.0.0.1:50055" in resolve_addresses("localhost", 50055)


def test_a_resolved_address_is_checked_against_the_service_name_over_tls(world, tmp_path):
    """A pod's address is not in the certificate (the Service's name is): the channel checks that name instead."""
    from tools.certs import make_certificates

    backbone, _ = world
    make_certificates(tmp_path, hosts=["policy"])
    peer = start_synthetic_policy(backbone, ServerConfig(tls_dir=str(tmp_path)))
    tls = {
        "tls_ca": tmp_path / "ca.pem",
        "tls_cert": tmp_path / "client.pem",
        "tls_key": tmp_path / "client.key",
    }
    request = policy_pb2.ResetRequest(episode_id="e")
    try:
        with create_channel(peer.target, tls_server_name="policy", **tls) as channel:
            policy_pb2_grpc.PolicyStub(channel).Reset(request, timeout=5)
        with create_channel(peer.target, **tls) as channel, pytest.raises(grpc.RpcError) as err:
            policy_pb2_grpc.PolicyStub(channel).Reset(request, timeout=5)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE  # 127.0.0.1 is not in the certificate
    finally:
        peer.stop()


def test_a_step_on_a_gateway_replica_that_lacks_the_episode_says_where_to_retry(world):
    backbone, bundle = world
    policy = start_synthetic_policy(backbone)
    embedding, gateway, client = _gateway(backbone, bundle, policy.target, replica_name="gateway-7f9c-a")
    try:
        with pytest.raises(grpc.RpcError) as err:
            client.step("started-elsewhere", backbone.observation("act task"))
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        assert "gateway-7f9c-a" in err.value.details()
        assert "retry against the same address" in err.value.details()
    finally:
        client.close()
        gateway.stop()
        embedding.stop()
        policy.stop()


def test_a_server_past_its_max_connection_age_sends_its_clients_away(world):
    """GOAWAY after max_connection_age: the client's channel leaves READY (then reconnects and re-resolves)."""
    import threading

    backbone, _ = world
    peer = start_synthetic_policy(
        backbone, ServerConfig(max_connection_age_s=0.5, max_connection_age_grace_s=0)
    )
    channel = create_channel(peer.target)
    left_ready = threading.Event()
    seen: list[grpc.ChannelConnectivity] = []

    def on_state(state: grpc.ChannelConnectivity) -> None:
        seen.append(state)
        if grpc.ChannelConnectivity.READY in seen and state is not grpc.ChannelConnectivity.READY:
            left_ready.set()

    try:
        policy_pb2_grpc.PolicyStub(channel).Reset(policy_pb2.ResetRequest(episode_id="e"), timeout=5)
        channel.subscribe(on_state)
        assert left_ready.wait(timeout=20), seen  # an event with a deadline, not a sleep
        policy_pb2_grpc.PolicyStub(channel).Reset(policy_pb2.ResetRequest(episode_id="e"), timeout=5)
    finally:
        channel.unsubscribe(on_state)
        channel.close()
        peer.stop()
