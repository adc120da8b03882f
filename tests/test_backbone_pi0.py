# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
"""pi0's PaliGemma backbone (SigLIP + Gemma) on a tiny random pi0 built offline through lerobot."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
import torch
from backbone_fixtures import (
    check_batched_chunks_equal_one_by_one,
    checkpoint_cache_dir,
    chunk,
    make_observation,
)

from att_wire.observation import observation_to_proto
from att_wire.pb import policy_pb2, policy_pb2_grpc
from att_wire.tensors import to_proto
from backbone import BackboneConfig, ChunkPredictor, RTCConditioning, RTCUnsupported, load_backbone
from backbone.pi0 import Pi0Backbone
from services.common.server import ServerConfig
from services.policy.backend import LerobotPolicyBackend
from services.policy.server import PolicyServiceConfig, build_policy_server
from testing.checkpoints import tiny_pi0_checkpoint


@pytest.fixture(scope="module")
def pi0_checkpoint():
    return tiny_pi0_checkpoint(checkpoint_cache_dir())


@pytest.fixture(scope="module")
def pi0(pi0_checkpoint):
    return load_backbone(BackboneConfig(checkpoint=str(pi0_checkpoint), noise_seed=0))


def test_info(pi0):
    assert isinstance(pi0, Pi0Backbone) and isinstance(pi0, ChunkPredictor)
    assert pi0.capabilities.batches and pi0.capabilities.z_vis and not pi0.capabilities.rtc
    assert pi0.info.backbone_id == "pi0:fixture/tiny_pi0-v1"
    assert (pi0.info.vision_dim, pi0.info.text_dim, pi0.info.action_dim, pi0.info.state_dim) == (32, 64, 7, 8)


def test_z_vis_from_siglip_and_z_text_from_gemma(pi0):
    obs = make_observation(30)
    z_vis, z_text = pi0.embed([obs])
    tower = pi0.policy.model.paligemma_with_expert.paligemma.model.vision_tower
    lm = pi0.policy.model.paligemma_with_expert.paligemma.model.language_model
    with torch.no_grad():
        per_cam = []
        for cam in ("image", "wrist_image"):
            px = torch.from_numpy(obs.images[cam]).permute(2, 0, 1).float()[None] / 255.0 * 2.0 - 1.0
            per_cam.append(tower(px).last_hidden_state[0].mean(0))
        tok = pi0.tokenizer([obs.instruction + "\n"], return_tensors="pt")
        text = (
            lm(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"]).last_hidden_state[0].mean(0)
        )
    np.testing.assert_allclose(z_vis[0], torch.stack(per_cam).mean(0).numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(z_text[0], text.numpy(), rtol=1e-4, atol=1e-5)
    # Text alone: independent of the image; padding in a batch does not change it.
    z_other = pi0.embed([make_observation(31, instruction=obs.instruction)])[1]
    np.testing.assert_allclose(z_other[0], z_text[0], rtol=1e-5, atol=1e-6)
    both = pi0.embed_text([obs.instruction, "open the drawer"])
    np.testing.assert_allclose(both[1], pi0.embed_text(["open the drawer"])[0], rtol=1e-4, atol=1e-5)


def test_shared_vision_pass_gives_the_same_actions(pi0):
    obs = make_observation(32)
    own = chunk(pi0, "own", obs)
    assert not own.reused_vision_features
    pi0.embed([obs], ["shared"])
    count = pi0.vision_forward_count
    shared = chunk(pi0, "shared", obs)
    assert shared.reused_vision_features and pi0.vision_forward_count == count
    np.testing.assert_allclose(shared.actions, own.actions, rtol=1e-5, atol=1e-6)
    assert chunk(LerobotPolicyBackend(pi0, chunk_length=4), "x", obs).actions.shape == (4, 7)


def test_batched_chunks_equal_one_by_one(pi0):
    check_batched_chunks_equal_one_by_one(pi0)


def test_think_never_raises_on_random_weights(pi0):
    result = pi0.think(make_observation(33), max_new_tokens=6)
    assert not result.parsed and result.parse_error and result.z_text is None


def test_bf16_through_lerobot_pi0_dtype(pi0_checkpoint):
    bb = load_backbone(BackboneConfig(checkpoint=str(pi0_checkpoint), vlm_dtype="bfloat16", noise_seed=0))
    paligemma = bb.policy.model.paligemma_with_expert.paligemma
    assert paligemma.model.language_model.layers[0].mlp.gate_proj.weight.dtype == torch.bfloat16
    obs = make_observation(34)
    z_vis, z_text = bb.embed([obs], ["e"])
    result = chunk(bb, "e", obs)
    actions, reused = result.actions, result.reused_vision_features
    assert reused and np.isfinite(actions).all() and np.isfinite(z_text).all() and np.isfinite(z_vis).all()


def test_pi0_refuses_real_time_chunking_with_the_reason(pi0, pi0_checkpoint):
    """lerobot's pi0 has RTC too, but this project wires it for SmolVLA only: pi0 refuses, on the wire as
    FAILED_PRECONDITION, and a plain chunk still comes."""
    obs = make_observation(40)
    prefix = np.zeros((4, pi0.action_dim), np.float32)
    with pytest.raises(RTCUnsupported, match="backbone 'pi0' has no real-time chunking here"):
        chunk(pi0, "", obs, rtc=RTCConditioning(prefix, 1))
    config = PolicyServiceConfig(
        backbone=BackboneConfig(checkpoint=str(pi0_checkpoint)), server=ServerConfig(port=0)
    )
    built = build_policy_server(config, backend=LerobotPolicyBackend(pi0))
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    try:
        stub = policy_pb2_grpc.PolicyStub(channel)
        request = policy_pb2.PredictChunkRequest(
            episode_id="e", observation=observation_to_proto(obs.images, obs.state, obs.instruction)
        )
        to_proto(prefix, out=request.rtc_prefix)
        with pytest.raises(grpc.RpcError) as err:
            stub.PredictChunk(request, timeout=60)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "backbone 'pi0' has no real-time chunking here" in err.value.details()
        request.ClearField("rtc_prefix")
        assert stub.PredictChunk(request, timeout=60).actions.shape
    finally:
        channel.close()
        built.stop()
