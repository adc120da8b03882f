"""Cameras render only where somebody looks: at chunk boundaries, with the frames of a fully rendered run.

Real LIBERO (libero_object task 0, 64 px), a real gRPC Policy server on loopback port 0 that records what it
receives, and the real runner. The reference is the same episode stepped with rendering on every step.
"""

from __future__ import annotations

import os
import threading
from concurrent import futures
from typing import Any

import grpc
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from sim_env_wrapper import WrappedEnv

from att_wire.observation import ObservationSpec, observation_from_proto  # noqa: E402
from att_wire.pb import policy_pb2, policy_pb2_grpc  # noqa: E402
from att_wire.tensors import to_proto  # noqa: E402
from clients.sim.libero_env import CAMERAS, LiberoEnvError, LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig  # noqa: E402
from clients.sim.records import EpisodeSpec  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402

SIZE = 64
CHUNK = 5
MAX_STEPS = 13  # 2 full chunks, then 3 steps of a third one that end at the step limit
SETTLE = 3
SPEC = ObservationSpec(cameras=tuple(CAMERAS), image_shape=(SIZE, SIZE), state_dim=8, require_state=True)


def chunk_for(index: int) -> np.ndarray:
    """Deterministic, visibly moving chunks (the wrist camera sees the motion)."""
    rng = np.random.default_rng(index)
    actions = rng.uniform(-1.0, 1.0, (CHUNK, 7)).astype(np.float32)
    actions[:, 6] = 1.0 if index % 2 else -1.0
    return actions


class RecordingPolicy(policy_pb2_grpc.PolicyServicer):
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.observations: dict[str, list[Any]] = {}

    def Reset(self, request: Any, context: grpc.ServicerContext) -> policy_pb2.ResetResponse:
        return policy_pb2.ResetResponse()

    def PredictChunk(self, request: Any, context: grpc.ServicerContext) -> policy_pb2.PredictChunkResponse:
        obs = observation_from_proto(request.observation, SPEC)
        with self.lock:
            seen = self.observations.setdefault(request.episode_id, [])
            seen.append(obs)
            index = len(seen) - 1
        return policy_pb2.PredictChunkResponse(actions=to_proto(chunk_for(index)))


class CountingEnv(WrappedEnv):
    """The real env; remembers the camera renders before and after every step the runner asked for."""

    def __init__(self, env: LiberoEpisodeEnv) -> None:
        super().__init__(env)
        self.steps: list[tuple[bool, int]] = []  # (render asked, camera renders during the step)

    def reset(self, index: int) -> dict[str, Any]:
        self.steps = []
        return self.env.reset(index)

    def step(self, action: np.ndarray, *, render: bool = True) -> tuple[dict[str, Any], bool, bool]:
        before = self.env.gate.renders
        out = self.env.step(action, render=render)
        self.steps.append((render, self.env.gate.renders - before))
        return out

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def env():
    e = LiberoEpisodeEnv(
        list_tasks("libero_object")[0], render=True, image_size=SIZE, settle_steps=SETTLE, max_steps=MAX_STEPS
    )
    yield e
    e.close()


def fully_rendered(env: LiberoEpisodeEnv, init: int, actions: np.ndarray) -> list[dict[str, Any]]:
    """Reference: the reset observation, then the observation after every action, all rendered."""
    out = [env.reset(init)]
    for a in actions:
        obs, _, done = env.step(a)
        out.append(obs)
        if done:
            break
    return out


def test_unrendered_steps_keep_physics_and_later_frames(env: LiberoEpisodeEnv) -> None:
    actions = np.concatenate([chunk_for(i) for i in range(3)]).astype(np.float64)[:MAX_STEPS]
    reference = fully_rendered(env, 1, actions)
    looked_at = {4, 9}  # steps whose frame is rendered in the gated run
    before = env.gate.renders
    first = env.reset(1, render=True)
    assert env.gate.renders - before == len(CAMERAS)  # settle steps render only their last frame
    gated = [first]
    for k, a in enumerate(actions, 1):
        before = env.gate.renders
        obs, _, _ = env.step(a, render=k in looked_at)
        assert env.gate.renders - before == (len(CAMERAS) if k in looked_at else 0)
        gated.append(obs)
    for k, (ref, got) in enumerate(zip(reference, gated, strict=True)):
        np.testing.assert_array_equal(got["state"], ref["state"], err_msg=f"state after step {k}")
        if k == 0 or k in looked_at:
            assert set(got["images"]) == set(CAMERAS)
            for cam in CAMERAS:
                np.testing.assert_array_equal(
                    got["images"][cam], ref["images"][cam], err_msg=f"{cam} step {k}"
                )
        else:
            assert got["images"] == {}
    # the frames really change over the episode (the comparison above is not between constant images)
    assert not np.array_equal(gated[4]["images"]["wrist_image"], gated[9]["images"]["wrist_image"])
    assert not set(CAMERAS.values()) & set(env.last_raw_obs or {})  # the last step was not rendered


def test_reset_without_render_and_camera_less_env(env: LiberoEpisodeEnv) -> None:
    before = env.gate.renders
    obs = env.reset(0, render=False)
    assert obs["images"] == {} and obs["state"].shape == (8,) and env.gate.renders == before
    bare = LiberoEpisodeEnv(list_tasks("libero_object")[0], render=False, settle_steps=1)
    try:
        bare.reset(0)
        with pytest.raises(LiberoEnvError, match="render"):
            bare.step(np.zeros(7), render=True)
    finally:
        bare.close()


def test_runner_sends_the_fully_rendered_frames_and_renders_nothing_else(
    env: LiberoEpisodeEnv, tmp_path
) -> None:
    policy = RecordingPolicy()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    policy_pb2_grpc.add_PolicyServicer_to_server(policy, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    counting = CountingEnv(env)
    try:
        config = RunConfig(
            suites="libero_object",
            variants="base",
            tasks=(0,),
            modes="baseline",
            workers=0,
            image_size=SIZE,
            max_steps=MAX_STEPS,
            settle_steps=SETTLE,
            policy=f"127.0.0.1:{port}",
            timeout_s=30.0,
            cache_path=str(tmp_path / "episodes.jsonl"),
            progress=False,
        )
        spec = EpisodeSpec("libero_object", "base", 0, 2, 0, "baseline")
        summary = run_episodes(config, [spec], env_factory=lambda *a: counting)
    finally:
        server.stop(None)
    (rec,) = summary.records
    assert rec.status == "ok" and rec.steps == MAX_STEPS and rec.n_chunks == 3, rec.error
    sent = policy.observations[spec.key]
    assert len(sent) == 3
    # rendered exactly at the two chunk boundaries with a request after them; never at the step limit
    asked = [r for r, _ in counting.steps]
    assert asked == [k in (CHUNK, 2 * CHUNK) for k in range(1, MAX_STEPS + 1)]
    assert [n for _, n in counting.steps] == [len(CAMERAS) if r else 0 for r in asked]
    actions = np.concatenate([chunk_for(i) for i in range(3)]).astype(np.float64)
    reference = fully_rendered(env, 2, actions)
    assert set(CAMERAS) == {"image", "wrist_image"}  # the frames compared below, camera by camera
    for i, step in enumerate((0, CHUNK, 2 * CHUNK)):
        for cam in CAMERAS:
            np.testing.assert_array_equal(
                sent[i].images[cam], reference[step]["images"][cam], err_msg=f"request {i} {cam}"
            )
        np.testing.assert_array_equal(sent[i].state, reference[step]["state"])
