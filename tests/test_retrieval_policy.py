"""RetrievalPolicyBackend: nearest demonstration by first-observation key, open-loop replay in chunks."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from att_wire.observation import DecodedObservation
from backbone import ChunkRequest
from services.policy.backend import PolicyBackend
from services.policy.retrieval import RetrievalPolicyBackend


@dataclass
class Demo:
    first_images: dict[str, np.ndarray]
    first_state: np.ndarray
    instruction: str
    actions: np.ndarray
    episode_index: int = 0
    meta: dict[str, Any] = field(default_factory=dict)


def pixel_embed(observations: list[DecodedObservation]) -> np.ndarray:
    """A stand-in for z_fused: coarse pixels of both cameras and a bag of instruction characters."""
    out = []
    for o in observations:
        vis = np.concatenate(
            [o.images[c][::4, ::4].astype(np.float32).ravel() / 255.0 for c in ("image", "wrist_image")]
        )
        text = np.zeros(64, np.float32)
        for ch in o.instruction:
            text[ord(ch) % 64] += 1.0
        out.append(
            np.concatenate([vis / max(np.linalg.norm(vis), 1e-6), text / max(np.linalg.norm(text), 1e-6)])
        )
    return np.stack(out)


def make_library(n: int = 3, size: int = 32, seed: int = 0) -> list[Demo]:
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(n):
        images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("image", "wrist_image")}
        actions = rng.uniform(-1, 1, (23 + 5 * i, 7)).astype(np.float32)
        demos.append(Demo(images, np.zeros(8, np.float32), f"pick up object {i} and place it", actions, i))
    return demos


def obs_of(demo: Demo) -> DecodedObservation:
    return DecodedObservation(
        {k: v.copy() for k, v in demo.first_images.items()}, demo.first_state, demo.instruction
    )


def next_actions(
    backend: RetrievalPolicyBackend, episode_id: str, observation: DecodedObservation, chunk_length: int = 0
) -> np.ndarray:
    """One chunk: ``predict_chunks`` with a batch of one."""
    [result] = backend.predict_chunks([ChunkRequest(episode_id, observation, chunk_length)])
    return result.actions


def test_seen_scene_returns_the_demonstrations_actions_in_chunks() -> None:
    lib = make_library()
    backend = RetrievalPolicyBackend(lib, pixel_embed, chunk_length=10)
    assert isinstance(backend, PolicyBackend)
    assert backend.info.action_dim == 7 and backend.info.chunk_length == 10
    target = lib[1]  # 28 actions
    backend.reset("ep")
    chunks = [next_actions(backend, "ep", obs_of(target)) for _ in range(4)]
    assert all(c.shape == (10, 7) and c.dtype == np.float32 for c in chunks)
    played = np.concatenate(chunks)
    np.testing.assert_array_equal(played[:28], target.actions)
    # Past the demonstration: hold still, gripper command unchanged (0).
    np.testing.assert_array_equal(played[28:], np.zeros((12, 7), np.float32))
    m = backend.match("ep")
    assert m is not None and m.demo_index == 1 and m.similarity == pytest.approx(1.0, abs=1e-5)


def test_open_loop_ignores_later_observations_and_reset_restarts() -> None:
    lib = make_library()
    calls = []

    def counting(observations):
        calls.append(len(observations))
        return pixel_embed(observations)

    backend = RetrievalPolicyBackend(lib, counting, chunk_length=5)
    n_library_calls = len(calls)
    first = next_actions(backend, "a", obs_of(lib[2]))
    # Later observations look like another demonstration: still the first match, next actions.
    second = next_actions(backend, "a", obs_of(lib[0]), chunk_length=3)
    np.testing.assert_array_equal(first, lib[2].actions[:5])
    np.testing.assert_array_equal(second, lib[2].actions[5:8])
    assert len(calls) == n_library_calls + 1  # one lookup per episode
    backend.reset("a")
    np.testing.assert_array_equal(next_actions(backend, "a", obs_of(lib[0])), lib[0].actions[:5])
    # Episodes are independent.
    np.testing.assert_array_equal(next_actions(backend, "b", obs_of(lib[2])), lib[2].actions[:5])
    with pytest.raises(ValueError, match="chunk_length"):
        next_actions(backend, "b", obs_of(lib[2]), chunk_length=6)


def test_vision_fn_sends_each_chunks_z_vis_through_the_policy_core() -> None:
    """--retrieval-vision: every chunk comes with its observation's z_vis (the gateway's monitor scores it); the
    same actions as without; without a vision_fn none is sent."""
    from services.policy.core import PolicyCore

    lib = make_library()
    seen = []

    def vision(observations):
        seen.append(len(observations))
        return pixel_embed(observations)[:, :48]

    plain = PolicyCore(RetrievalPolicyBackend(lib, pixel_embed, chunk_length=5))
    watched = PolicyCore(RetrievalPolicyBackend(lib, pixel_embed, chunk_length=5, vision_fn=vision))
    for step, later in enumerate((lib[2], lib[0], lib[1])):
        got = watched.predict_chunk(ChunkRequest("ep", obs_of(later), want_z_vis=True))
        expected = plain.predict_chunk(ChunkRequest("ep", obs_of(later))).actions
        np.testing.assert_array_equal(got.actions, expected)
        assert not got.reused_vision_features and got.z_vis.shape == (1, 48)
        np.testing.assert_allclose(got.z_vis, pixel_embed([obs_of(later)])[:, :48])
        assert len(seen) == step + 1  # one vision pass per chunk
    assert plain.predict_chunk(ChunkRequest("other", obs_of(lib[0]), want_z_vis=True)).z_vis is None
    broken = PolicyCore(
        RetrievalPolicyBackend(lib, pixel_embed, vision_fn=lambda obs: np.full((1, 4), np.nan, np.float32))
    )
    with pytest.raises(ValueError, match="vision_fn"):
        broken.predict_chunk(ChunkRequest("ep", obs_of(lib[0]), want_z_vis=True))


def test_shifted_scene_still_follows_the_nearest_memory() -> None:
    lib = make_library()
    backend = RetrievalPolicyBackend(lib, pixel_embed, chunk_length=8)
    shifted = obs_of(lib[0])
    shifted.images["image"] = np.roll(shifted.images["image"], 9, axis=1)  # objects moved
    chunk = next_actions(backend, "s", shifted)
    m = backend.match("s")
    assert m is not None and m.demo_index == 0 and m.similarity < 0.999
    np.testing.assert_array_equal(chunk, lib[0].actions[:8])


def test_query_at_another_resolution_maps_onto_the_library_size() -> None:
    lib = make_library(size=32)
    backend = RetrievalPolicyBackend(lib, pixel_embed, chunk_length=4)
    big = obs_of(lib[2])
    big.images = {k: np.repeat(np.repeat(v, 2, axis=0), 2, axis=1) for k, v in big.images.items()}  # 64x64
    next_actions(backend, "r", big)
    m = backend.match("r")
    assert m is not None and m.demo_index == 2 and m.similarity > 0.99


def test_bad_library_and_observation_name_the_field() -> None:
    with pytest.raises(ValueError, match="demonstrations"):
        RetrievalPolicyBackend([], pixel_embed)
    lib = make_library()
    lib[1].actions = np.zeros((4, 6), np.float32)
    with pytest.raises(ValueError, match=r"demonstrations\[1\].actions"):
        RetrievalPolicyBackend(lib, pixel_embed)
    lib = make_library()
    with pytest.raises(ValueError, match="embed_fn"):
        RetrievalPolicyBackend(lib, lambda obs: np.full((len(obs), 4), np.nan, np.float32))
    backend = RetrievalPolicyBackend(lib, pixel_embed)
    with pytest.raises(ValueError, match="observation.images"):
        next_actions(backend, "x", DecodedObservation({"image": lib[0].first_images["image"]}, None, "hi"))


@pytest.mark.slow
def test_recorded_demonstration_replays_to_success_in_libero(tmp_path) -> None:
    """Record one expert demonstration (LeRobotDataset), load it as the library, and solve the seen scene."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks
    from services.policy.demonstrations import load_demonstrations
    from tools.expert.record import RecordConfig, record_demonstrations

    root = tmp_path / "demos"
    summary = record_demonstrations(
        RecordConfig(
            root=str(root), suites=("libero_object",), task_ids=(2,), init_states=(0,), image_size=32
        ),
        progress=False,
    )
    assert len(summary.episodes) == 1, summary.skipped
    demos = load_demonstrations(root)
    assert len(demos) == 1 and demos[0].actions.shape == (summary.episodes[0].steps, 7)
    assert demos[0].first_images["image"].shape == (32, 32, 3)
    task = list_tasks("libero_object")[2]
    assert demos[0].instruction == task.language
    backend = RetrievalPolicyBackend(demos, pixel_embed, chunk_length=20)
    rendered = LiberoEpisodeEnv(task, render=True, image_size=32)
    try:
        first = rendered.reset(0)
    finally:
        rendered.close()
    # The stored first frame is the env's first observation (PNG round trip is lossless).
    np.testing.assert_array_equal(demos[0].first_images["image"], first["images"]["image"])
    query = DecodedObservation(first["images"], first["state"], first["instruction"])
    # Rendering does not change the physics: the actions are played in a camera-less env of the same scene.
    env = LiberoEpisodeEnv(task, render=False)
    try:
        env.reset(0)
        done = success = False
        while not done:
            for a in next_actions(backend, "e", query):  # open loop: later observations are not looked at
                _, success, done = env.step(a)
                if done:
                    break
        assert success
        assert backend.match("e") is not None and backend.match("e").similarity > 0.999
    finally:
        env.close()
