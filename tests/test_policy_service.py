"""The Policy gRPC service, alone and co-hosted with Embedding on one model (one vision pass)."""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

import grpc
import numpy as np
import pytest
from backbone_fixtures import make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401

from att_wire.observation import observation_to_proto
from att_wire.pb import embedding_pb2, embedding_pb2_grpc, policy_pb2, policy_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto, to_proto
from backbone import BackboneConfig
from services.common.server import ServerConfig
from services.embedding.core import EmbeddingLimits
from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
from services.policy.backend import LerobotPolicyBackend
from services.policy.server import PolicyServiceConfig, build_policy_server


def _proto(obs):
    return observation_to_proto(obs.images, obs.state, obs.instruction)


@pytest.fixture(scope="module")
def combined(tiny_backbone, tiny_checkpoint):
    """One process, one model, one port: Embedding and Policy."""
    config = EmbeddingServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)),
        serve_policy=True,
        server=ServerConfig(port=0),
    )
    built = build_embedding_server(config, backbone=tiny_backbone)
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    yield built, embedding_pb2_grpc.EmbeddingStub(channel), policy_pb2_grpc.PolicyStub(channel)
    channel.close()
    built.stop()


@pytest.fixture(scope="module")
def policy_only(tiny_backbone, tiny_checkpoint):
    config = PolicyServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)), chunk_length=6, server=ServerConfig(port=0)
    )
    built = build_policy_server(config, backend=LerobotPolicyBackend(tiny_backbone, chunk_length=6))
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    yield built, policy_pb2_grpc.PolicyStub(channel)
    channel.close()
    built.stop()


def test_co_hosted_services_share_the_vision_pass(combined, tiny_backbone):
    _, embed, policy = combined
    obs = make_observation(20)
    unshared = policy.PredictChunk(
        policy_pb2.PredictChunkRequest(episode_id="solo", observation=_proto(obs)), timeout=60
    )
    assert not unshared.reused_vision_features
    policy.Reset(policy_pb2.ResetRequest(episode_id="ep-1"), timeout=10)
    embed.Embed(embedding_pb2.EmbedRequest(observations=[_proto(obs)], episode_ids=["ep-1"]), timeout=60)
    count = tiny_backbone.vision_forward_count
    shared = policy.PredictChunk(
        policy_pb2.PredictChunkRequest(episode_id="ep-1", observation=_proto(obs)), timeout=60
    )
    assert shared.reused_vision_features
    assert tiny_backbone.vision_forward_count == count  # no second vision forward
    a = from_proto(shared.actions, "actions", dtype="float32", shape=(8, 7))
    b = from_proto(unshared.actions, "actions", dtype="float32", shape=(8, 7))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_reset_drops_the_shared_features(combined):
    _, embed, policy = combined
    obs = make_observation(21)
    embed.Embed(embedding_pb2.EmbedRequest(observations=[_proto(obs)], episode_ids=["ep-2"]), timeout=60)
    policy.Reset(policy_pb2.ResetRequest(episode_id="ep-2"), timeout=10)
    response = policy.PredictChunk(
        policy_pb2.PredictChunkRequest(episode_id="ep-2", observation=_proto(obs)), timeout=60
    )
    assert not response.reused_vision_features


def test_separate_servers_in_one_process_share_one_backbone(tiny_backbone, tiny_checkpoint, policy_only):
    emb = build_embedding_server(
        EmbeddingServiceConfig(
            backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)), server=ServerConfig(port=0)
        ),
        backbone=tiny_backbone,
    )
    try:
        channel = grpc.insecure_channel(f"127.0.0.1:{emb.port}")
        obs = make_observation(22)
        embedding_pb2_grpc.EmbeddingStub(channel).Embed(
            embedding_pb2.EmbedRequest(observations=[_proto(obs)], episode_ids=["ep-3"]), timeout=60
        )
        _, policy = policy_only
        response = policy.PredictChunk(
            policy_pb2.PredictChunkRequest(episode_id="ep-3", observation=_proto(obs)), timeout=60
        )
        assert response.reused_vision_features
        assert from_proto(response.actions, "actions").shape == (6, 7)
        channel.close()
    finally:
        emb.stop()


def test_chunk_length_and_info(policy_only, tiny_backbone):
    _, policy = policy_only
    obs = _proto(make_observation(23))
    r = policy.PredictChunk(
        policy_pb2.PredictChunkRequest(episode_id="e", observation=obs, chunk_length=3), timeout=60
    )
    actions = from_proto(r.actions, "actions", dtype="float32", shape=(3, 7))
    assert np.isfinite(actions).all()
    info = policy.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=10)
    assert info.backbone_id == tiny_backbone.info.backbone_id and info.action_dim == 7 and info.state_dim == 8


def test_bad_requests_name_the_field_and_the_server_keeps_serving(policy_only):
    _, policy = policy_only
    good = make_observation(24)
    no_state = _proto(good)
    no_state.ClearField("state")
    nan_state = _proto(good)
    s = good.state.copy()
    s[0] = np.inf
    to_proto(s, out=nan_state.state)
    wrong_cams = _proto(good)
    del wrong_cams.images["image"]
    short = _proto(good)
    short.images["wrist_image"].raw.data = b"\x00" * 10
    long_text = _proto(good)
    long_text.instruction = "z" * 2000
    ok = _proto(good)
    req = policy_pb2.PredictChunkRequest
    cases = [
        (policy.Reset, policy_pb2.ResetRequest(episode_id=""), "episode_id"),
        (policy.PredictChunk, req(episode_id="", observation=ok), "episode_id"),
        (policy.PredictChunk, req(episode_id="e"), "observation"),
        (policy.PredictChunk, req(episode_id="e", observation=no_state), "observation.state"),
        (policy.PredictChunk, req(episode_id="e", observation=nan_state), "observation.state"),
        (policy.PredictChunk, req(episode_id="e", observation=wrong_cams), "observation.images"),
        (
            policy.PredictChunk,
            req(episode_id="e", observation=short),
            "observation.images['wrist_image'].raw",
        ),
        (policy.PredictChunk, req(episode_id="e", observation=long_text), "observation.instruction"),
        (policy.PredictChunk, req(episode_id="e", observation=ok, chunk_length=7), "chunk_length"),
        (policy.PredictChunk, req(episode_id="e", observation=ok, chunk_length=-2), "chunk_length"),
    ]
    for method, request, field in cases:
        with pytest.raises(grpc.RpcError) as err:
            method(request, timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (field, err.value.details())
        assert err.value.details().startswith(f"{field}:"), err.value.details()
    r = policy.PredictChunk(req(episode_id="e", observation=ok), timeout=60)
    assert from_proto(r.actions, "actions").shape == (6, 7)


def test_config_validation():
    with pytest.raises(ValueError, match="backend"):
        PolicyServiceConfig(backend="magic")
    with pytest.raises(ValueError, match="chunk_length"):
        PolicyServiceConfig(chunk_length=-1)
    with pytest.raises(ValueError, match="max_batch"):
        EmbeddingServiceConfig(limits=EmbeddingLimits(max_batch=0))
