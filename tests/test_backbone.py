"""Backbone on a tiny random SmolVLA: Section III-A embeddings, the shared vision pass, chunks, Think."""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

import numpy as np
import pytest
import torch
from backbone_fixtures import (  # noqa: F401
    check_batched_chunks_equal_one_by_one,
    chunk,
    make_observation,
    tiny_backbone,
    tiny_checkpoint,
)

from backbone import BackboneConfig, load_backbone, observation_digest
from backbone.pooling import masked_mean, vision_embedding
from detector import fuse
from services.policy.backend import BackendInfo, LerobotPolicyBackend, PolicyBackend


def _vit(backbone, image: np.ndarray) -> torch.Tensor:
    """ViT last hidden state computed by hand: [0,1] -> [-1,1] (64x64 needs no resize), straight to the encoder."""
    px = torch.from_numpy(image).permute(2, 0, 1).float()[None] / 255.0 * 2.0 - 1.0
    vision = backbone.policy.model.vlm_with_expert.vlm.model.vision_model
    with torch.no_grad():
        return vision(pixel_values=px).last_hidden_state[0]


def _text_hidden(backbone, text: str) -> torch.Tensor:
    tok = backbone.tokenizer([text + "\n"], return_tensors="pt")
    text_model = backbone.policy.model.vlm_with_expert.vlm.model.text_model
    with torch.no_grad():
        return text_model(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"]).last_hidden_state[
            0
        ]


def test_info_describes_the_checkpoint(tiny_backbone):
    info = tiny_backbone.info
    assert info.backbone_id == "smolvla:fixture/tiny_smolvla-v1"
    assert (info.vision_dim, info.text_dim) == (32, 64)
    assert info.cameras == ("image", "wrist_image")
    assert (info.state_dim, info.action_dim, info.chunk_size) == (8, 7, 8)
    assert (info.image_height, info.image_width) == (64, 64)
    # SmolVLA keeps the first num_vlm_layers (4) of the VLM's 6 text layers.
    assert len(tiny_backbone.policy.model.vlm_with_expert.vlm.model.text_model.layers) == 4


def test_z_vis_is_patch_mean_then_camera_mean_of_the_vit_last_hidden_state(tiny_backbone):
    obs = make_observation(1)
    z_vis, _ = tiny_backbone.embed([obs])
    per_camera = [_vit(tiny_backbone, obs.images[c]).mean(dim=0) for c in ("image", "wrist_image")]
    manual = torch.stack(per_camera).mean(dim=0).numpy()
    assert z_vis.shape == (1, 32) and z_vis.dtype == np.float32
    np.testing.assert_allclose(z_vis[0], manual, rtol=1e-4, atol=1e-5)


def test_z_text_is_masked_mean_of_the_text_decoder_on_language_tokens(tiny_backbone):
    text = "put the wine bottle on top of the cabinet"
    manual = _text_hidden(tiny_backbone, text).mean(dim=0).numpy()
    z_text = tiny_backbone.embed_text([text])
    assert z_text.shape == (1, 64)
    np.testing.assert_allclose(z_text[0], manual, rtol=1e-4, atol=1e-5)
    # The instruction of an observation gives the same embedding as the text alone.
    _, z_obs = tiny_backbone.embed([make_observation(2, instruction=text)])
    np.testing.assert_allclose(z_obs[0], z_text[0], rtol=1e-4, atol=1e-5)


def test_masked_mean_ignores_padding():
    hidden = torch.randn(2, 5, 3)
    mask = torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1]])
    out = masked_mean(hidden, mask)
    torch.testing.assert_close(out[0], hidden[0, :2].mean(0))
    torch.testing.assert_close(out[1], hidden[1].mean(0))
    garbage = hidden.clone()
    garbage[0, 2:] = 1e6
    torch.testing.assert_close(masked_mean(garbage, mask), out)
    with pytest.raises(ValueError, match="attention_mask"):
        masked_mean(hidden, torch.zeros(2, 5))


def test_batched_text_padding_does_not_change_embeddings(tiny_backbone):
    short, long = "open the drawer", "pick up the alphabet soup and place it in the basket next to the plate"
    both = tiny_backbone.embed_text([short, long])
    ids = tiny_backbone.tokenizer([short + "\n", long + "\n"], padding="longest")["attention_mask"]
    assert sum(ids[0]) < sum(ids[1])  # the short one really was padded
    np.testing.assert_allclose(both[0], tiny_backbone.embed_text([short])[0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(both[1], tiny_backbone.embed_text([long])[0], rtol=1e-4, atol=1e-5)


def test_vision_embedding_excludes_absent_cameras():
    a, b = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    present = torch.tensor([True, True])
    only_first = torch.tensor([True, False])
    z = vision_embedding([a, b], [present, only_first])
    torch.testing.assert_close(z[0], (a[0].mean(0) + b[0].mean(0)) / 2)
    torch.testing.assert_close(z[1], a[1].mean(0))


def test_text_embedding_does_not_depend_on_the_image(tiny_backbone):
    o1, o2 = make_observation(3), make_observation(4)
    z_vis, z_text = tiny_backbone.embed([o1, o2])
    assert not np.allclose(z_vis[0], z_vis[1])
    np.testing.assert_allclose(z_text[0], z_text[1], rtol=1e-5, atol=1e-6)


def test_batched_embed_equals_one_by_one_and_fused_is_normalised_concat(tiny_backbone):
    obs = [make_observation(5), make_observation(6, instruction="open the middle drawer of the cabinet")]
    z_vis, z_text = tiny_backbone.embed(obs)
    for i, o in enumerate(obs):
        v, t = tiny_backbone.embed([o])
        np.testing.assert_allclose(z_vis[i], v[0], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(z_text[i], t[0], rtol=1e-4, atol=1e-5)
    fused = fuse(z_vis, z_text)
    assert fused.shape == (2, 96)
    np.testing.assert_allclose(np.linalg.norm(fused[:, :32], axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(fused[:, 32:], axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(fused[:, :32] * np.linalg.norm(z_vis, axis=1, keepdims=True), z_vis, rtol=1e-4)


def test_shared_vision_pass_reuses_features_and_gives_the_same_actions(tiny_backbone):
    obs = make_observation(7)
    start = tiny_backbone.vision_forward_count
    own = chunk(tiny_backbone, "ep-own", obs)
    assert not own.reused_vision_features
    assert tiny_backbone.vision_forward_count == start + 2  # one per camera
    tiny_backbone.embed([obs], ["ep-shared"])
    after_embed = tiny_backbone.vision_forward_count
    assert after_embed == start + 4
    shared = chunk(tiny_backbone, "ep-shared", obs)
    assert shared.reused_vision_features
    assert tiny_backbone.vision_forward_count == after_embed  # no second vision forward
    assert shared.actions.shape == (8, 7) and shared.actions.dtype == np.float32
    np.testing.assert_allclose(shared.actions, own.actions, rtol=1e-5, atol=1e-6)
    # Features are used once: the next chunk of that episode runs the vision encoder itself.
    assert not chunk(tiny_backbone, "ep-shared", obs).reused_vision_features
    assert tiny_backbone.vision_forward_count == after_embed + 2


def test_batched_chunks_equal_one_by_one(tiny_backbone):
    check_batched_chunks_equal_one_by_one(tiny_backbone)


def test_features_are_not_reused_across_episodes_or_observations_or_after_reset(tiny_backbone):
    obs, other = make_observation(8), make_observation(9)
    assert observation_digest(obs) != observation_digest(other)
    tiny_backbone.embed([obs], ["ep-a"])
    assert not chunk(tiny_backbone, "ep-b", obs).reused_vision_features
    assert not chunk(tiny_backbone, "ep-a", other).reused_vision_features
    tiny_backbone.reset_episode("ep-a")
    assert not chunk(tiny_backbone, "ep-a", obs).reused_vision_features


def test_chunks_depend_on_the_observation(tiny_backbone):
    a = chunk(tiny_backbone, "e", make_observation(10)).actions
    b = chunk(tiny_backbone, "e", make_observation(11)).actions
    assert np.isfinite(a).all() and not np.allclose(a, b)


def test_lerobot_backend_chunk_length(tiny_backbone):
    backend = LerobotPolicyBackend(tiny_backbone, chunk_length=5)
    assert isinstance(backend, PolicyBackend)
    assert isinstance(backend.info, BackendInfo) and backend.info.chunk_length == 5
    obs = make_observation(12)
    assert chunk(backend, "e", obs).actions.shape == (5, 7)
    assert chunk(backend, "e", obs, chunk_length=2).actions.shape == (2, 7)
    with pytest.raises(ValueError, match="chunk_length"):
        chunk(backend, "e", obs, chunk_length=6)
    with pytest.raises(ValueError, match="chunk_length"):
        LerobotPolicyBackend(tiny_backbone, chunk_length=9)
    backend.reset("e")


def test_missing_state_is_refused_by_the_policy_but_not_by_embed(tiny_backbone):
    obs = make_observation(13)
    obs.state = None
    assert tiny_backbone.embed([obs])[0].shape == (1, 32)
    with pytest.raises(ValueError, match="observation.state"):
        chunk(tiny_backbone, "e", obs)


def test_think_on_random_weights_reports_a_parse_failure_with_raw_text(tiny_backbone):
    result = tiny_backbone.think(make_observation(14), max_new_tokens=8)
    assert not result.parsed and result.parse_error
    assert isinstance(result.raw_text, str) and result.z_text is None and result.enriched_instruction == ""


def test_think_parsed_generation_gives_enriched_instruction_and_its_embedding(tiny_backbone, monkeypatch):
    seen = {}

    def fake_generate(observation, prompt, max_new_tokens):
        seen.update(prompt=prompt, cap=max_new_tokens)
        return "Objects: [black, bowl], [white, plate]\nTarget: black bowl\nSteps:\n1. grasp the bowl\n2. place it on the plate"

    monkeypatch.setattr(tiny_backbone, "_generate_think", fake_generate)
    result = tiny_backbone.think(
        make_observation(15, instruction="put the bowl on the plate"), max_new_tokens=40
    )
    assert seen["cap"] == 40 and 'The task is: "put the bowl on the plate"' in seen["prompt"]
    assert result.parsed
    assert result.enriched_instruction == (
        "put the bowl on the plate. Objects: [black, bowl], [white, plate]. Target: black bowl. "
        "Plan: grasp the bowl; place it on the plate."
    )
    np.testing.assert_allclose(
        result.z_text, tiny_backbone.embed_text([result.enriched_instruction]), rtol=1e-5
    )


def test_bf16_vlm_loads_and_serves(tiny_checkpoint):
    bb = load_backbone(BackboneConfig(checkpoint=str(tiny_checkpoint), vlm_dtype="bfloat16", noise_seed=0))
    vlm = bb.policy.model.vlm_with_expert
    assert vlm.vlm.model.vision_model.dtype == torch.bfloat16
    assert next(vlm.lm_expert.parameters()).dtype == torch.float32  # the action expert stays float32
    obs = make_observation(16)
    z_vis, z_text = bb.embed([obs], ["e"])
    assert z_vis.dtype == np.float32 and np.isfinite(z_vis).all() and np.isfinite(z_text).all()
    result = chunk(bb, "e", obs)
    actions = result.actions
    assert result.reused_vision_features and actions.shape == (8, 7) and np.isfinite(actions).all()


def test_config_validation():
    with pytest.raises(ValueError, match="vlm_dtype"):
        BackboneConfig(checkpoint="x", vlm_dtype="float16")
    with pytest.raises(ValueError, match="checkpoint"):
        load_backbone(BackboneConfig())


def test_the_chunks_z_vis_for_the_monitor_comes_from_the_shared_vision_pass(tiny_backbone):
    obs = make_observation(11)
    tiny_backbone.embed([obs], ["ep-monitor"])
    z_embed = tiny_backbone.embed([obs])[0]
    before = tiny_backbone.vision_forward_count
    shared = chunk(tiny_backbone, "ep-monitor", obs, want_z_vis=True)
    assert shared.reused_vision_features
    assert tiny_backbone.vision_forward_count == before  # no second vision pass for the monitor
    np.testing.assert_allclose(shared.z_vis, z_embed, rtol=1e-5, atol=1e-6)
    own = chunk(tiny_backbone, "ep-other", obs, want_z_vis=True)
    assert not own.reused_vision_features and tiny_backbone.vision_forward_count == before + 2
    np.testing.assert_allclose(own.z_vis, z_embed, rtol=1e-4, atol=1e-5)
