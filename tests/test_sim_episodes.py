"""Short real LIBERO episodes against in-process gRPC servers (loopback, port 0), in both modes.

The servers here implement the generated Policy / Gateway / Embedding servicer base classes with constant
chunks and scripted decisions (chosen by the init_index tag) so that every path of the runner is exercised:
Act, Think -> Act, Abstain, a policy and a gateway that fail mid-episode. The clients are the real SDK.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from concurrent import futures
from typing import Any

import grpc
import numpy as np
import pytest

from att_wire.frames import FrameEncoding

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from sim_env_wrapper import WrappedEnv

from att_wire.observation import ObservationSpec, observation_from_proto  # noqa: E402
from att_wire.pb import (  # noqa: E402
    embedding_pb2,
    embedding_pb2_grpc,
    gateway_pb2,
    gateway_pb2_grpc,
    policy_pb2,
    policy_pb2_grpc,
    router_pb2,
    tensor_pb2,
)
from att_wire.tensors import to_proto  # noqa: E402
from clients.sim.collection import write_collection  # noqa: E402
from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig  # noqa: E402
from clients.sim.records import EpisodeSpec, RunnerError, read_cache  # noqa: E402
from clients.sim.report import build_report  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402
from detector.dataset import load_dataset  # noqa: E402

CHUNK = 4
MAX_STEPS = 6
SPEC = ObservationSpec(
    cameras=("image", "wrist_image"), image_shape=(64, 64), state_dim=8, require_state=True
)
DV, DT = 6, 4


def chunk_for(index: int) -> np.ndarray:
    """A recognisable chunk: small +x motion growing with the step, gripper open."""
    actions = np.zeros((CHUNK, 7), np.float32)
    actions[:, 0] = 0.01 * (np.arange(CHUNK) + 1 + CHUNK * index)
    actions[:, 6] = -1.0
    return actions


def z_vis_of(obs: Any) -> np.ndarray:
    """Deterministic 'embedding' of the two images: per-channel means."""
    return np.concatenate([obs.images[c].reshape(-1, 3).mean(0) for c in ("image", "wrist_image")]).astype(
        np.float32
    )


class ConstantPolicy(policy_pb2_grpc.PolicyServicer):
    """Constant chunks; PredictChunk fails with UNAVAILABLE for episodes whose id names init state 3."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.resets: list[str] = []
        self.observations: dict[str, list[Any]] = {}

    def Reset(
        self, request: policy_pb2.ResetRequest, context: grpc.ServicerContext
    ) -> policy_pb2.ResetResponse:
        with self.lock:
            self.resets.append(request.episode_id)
        return policy_pb2.ResetResponse()

    def PredictChunk(self, request: policy_pb2.PredictChunkRequest, context: grpc.ServicerContext) -> Any:
        obs = observation_from_proto(request.observation, SPEC)
        with self.lock:
            seen = self.observations.setdefault(request.episode_id, [])
            seen.append(obs)
            index = len(seen) - 1
        if request.episode_id.split("/")[3] == "3" and index >= 1:
            context.abort(grpc.StatusCode.UNAVAILABLE, "policy went away")
        return policy_pb2.PredictChunkResponse(actions=to_proto(chunk_for(index)))


class ScriptedGateway(gateway_pb2_grpc.GatewayServicer):
    """init 0: Act; init 1: Think -> Act; init 2: Abstain; init 3: Act, then Step fails (DEADLINE_EXCEEDED)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.starts: dict[str, tuple[dict[str, str], Any]] = {}
        self.steps: dict[str, list[Any]] = {}
        self.ended: dict[str, int] = {}

    def StartEpisode(self, request: gateway_pb2.StartEpisodeRequest, context: grpc.ServicerContext) -> Any:
        obs = observation_from_proto(request.observation, SPEC)
        tags = dict(request.tags)
        eid = f"gw-{len(self.starts)}-{tags['init_index']}"
        with self.lock:
            self.starts[eid] = (tags, obs)
            self.steps[eid] = []
        init = int(tags["init_index"])
        resp = gateway_pb2.StartEpisodeResponse(
            episode_id=eid, bundle_id="test-bundle", reason=f"scripted {init}"
        )
        resp.timings.total_seconds = 0.001
        if init == 2:
            resp.decision = resp.initial_decision = tensor_pb2.DECISION_ABSTAIN
            return resp
        resp.decision = tensor_pb2.DECISION_ACT
        resp.initial_decision = tensor_pb2.DECISION_THINK if init == 1 else tensor_pb2.DECISION_ACT
        if init == 1:
            resp.think.CopyFrom(
                router_pb2.ThinkTrace(
                    ran=True,
                    parsed=True,
                    enriched_instruction=obs.instruction + ". Objects: soup.",
                    decision_after=tensor_pb2.DECISION_ACT,
                    z_text_think=to_proto(np.full((1, DT), 0.5, np.float32)),
                )
            )
        resp.first_chunk.CopyFrom(to_proto(chunk_for(0)))
        return resp

    def Step(self, request: gateway_pb2.StepRequest, context: grpc.ServicerContext) -> Any:
        obs = observation_from_proto(request.observation, SPEC)
        with self.lock:
            if request.episode_id not in self.steps:
                context.abort(grpc.StatusCode.NOT_FOUND, f"episode_id: unknown {request.episode_id}")
            self.steps[request.episode_id].append(obs)
            index = len(self.steps[request.episode_id])
        if request.episode_id.endswith("-3"):
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "policy timed out")
        return gateway_pb2.StepResponse(actions=to_proto(chunk_for(index)), step_index=index)

    def EndEpisode(self, request: gateway_pb2.EndEpisodeRequest, context: grpc.ServicerContext) -> Any:
        with self.lock:
            self.ended[request.episode_id] = int(request.outcome)
        return gateway_pb2.EndEpisodeResponse(recorded=True)


class MeanEmbedding(embedding_pb2_grpc.EmbeddingServicer):
    def __init__(self) -> None:
        self.calls: list[np.ndarray] = []
        self.thinks: list[Any] = []

    def Embed(self, request: embedding_pb2.EmbedRequest, context: grpc.ServicerContext) -> Any:
        obs = [observation_from_proto(o, SPEC) for o in request.observations]
        z_vis = np.stack([z_vis_of(o) for o in obs])
        z_text = np.stack([np.array([len(o.instruction), 1, 2, 3], np.float32) for o in obs])
        self.calls.append(z_vis)
        return embedding_pb2.EmbedResponse(
            z_vis=to_proto(z_vis), z_text=to_proto(z_text), backbone_id="test-backbone"
        )

    def Think(self, request: embedding_pb2.ThinkRequest, context: grpc.ServicerContext) -> Any:
        """Parses on every other call (the first one does), as a VLM that follows the format only sometimes."""
        obs = observation_from_proto(request.observation, SPEC)
        self.thinks.append(obs)
        if len(self.thinks) % 2 == 0:
            return embedding_pb2.ThinkResponse(parsed=False, raw_text="hmm", parse_error="no fields found")
        z_think = np.full((1, DT), 0.25 * len(self.thinks), np.float32)
        return embedding_pb2.ThinkResponse(
            parsed=True,
            enriched_instruction=obs.instruction + ". Objects: soup. Target: soup. Plan: grasp; place.",
            z_text=to_proto(z_think),
            backbone_id="test-backbone",
        )

    def GetBackboneInfo(self, request: Any, context: grpc.ServicerContext) -> tensor_pb2.BackboneInfo:
        return tensor_pb2.BackboneInfo(
            backbone_id="test-backbone", vision_dim=DV, text_dim=DT, state_dim=8, action_dim=7
        )


class RecordingEnv(WrappedEnv):
    """The real LIBERO env, recording what the runner asked of it; close() is left to the fixture."""

    def __init__(self, env: LiberoEpisodeEnv) -> None:
        super().__init__(env)
        self.resets: list[dict[str, Any]] = []
        self.actions: list[list[np.ndarray]] = []
        self.after: list[list[dict[str, Any]]] = []
        self.rendered: list[list[bool]] = []

    def reset(self, index: int) -> dict[str, Any]:
        obs = self.env.reset(index)
        self.resets.append(obs)
        self.actions.append([])
        self.after.append([])
        self.rendered.append([])
        return obs

    def step(self, action: np.ndarray, *, render: bool = True) -> tuple[dict[str, Any], bool, bool]:
        self.actions[-1].append(np.array(action))
        self.rendered[-1].append(render)
        obs, success, done = self.env.step(action, render=render)
        self.after[-1].append(obs)
        return obs, success, done

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def stack():
    policy, gateway, embedding = ConstantPolicy(), ScriptedGateway(), MeanEmbedding()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    policy_pb2_grpc.add_PolicyServicer_to_server(policy, server)
    gateway_pb2_grpc.add_GatewayServicer_to_server(gateway, server)
    embedding_pb2_grpc.add_EmbeddingServicer_to_server(embedding, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield {"target": f"127.0.0.1:{port}", "policy": policy, "gateway": gateway, "embedding": embedding}
    server.stop(None)


@pytest.fixture(scope="module")
def run(stack, tmp_path_factory):
    task = list_tasks("libero_object")[0]
    real = LiberoEpisodeEnv(task, render=True, image_size=64, settle_steps=2, max_steps=MAX_STEPS)
    recorder = RecordingEnv(real)
    out = tmp_path_factory.mktemp("sim")
    config = RunConfig(
        suites="libero_object",
        variants="base",
        tasks=(0,),
        modes="baseline,routed",
        workers=0,
        image_size=64,
        max_steps=MAX_STEPS,
        settle_steps=2,
        gateway=stack["target"],
        policy=stack["target"],
        embedding=stack["target"],
        timeout_s=20.0,
        cache_path=str(out / "episodes.jsonl"),
        collect=True,
        progress=False,
        video_dir=str(out / "videos"),
    )
    specs = [EpisodeSpec("libero_object", "base", 0, i, 0, "baseline") for i in (0, 2, 3)]
    specs += [EpisodeSpec("libero_object", "base", 0, i, 0, "routed") for i in (0, 1, 2, 3)]
    summary = run_episodes(config, specs, env_factory=lambda *a: recorder)
    yield {"config": config, "specs": specs, "summary": summary, "env": recorder, "out": out}
    real.close()


def _by_key(run: dict[str, Any]) -> dict[str, Any]:
    return {r.key: r for r in run["summary"].records}


def test_baseline_episode(run, stack) -> None:
    rec = _by_key(run)["libero_object/base/0/0/0/baseline"]
    assert rec.status == "ok" and rec.steps == MAX_STEPS and rec.max_steps == MAX_STEPS
    assert rec.success is False  # six steps of +x motion do not put the soup in the basket
    assert rec.n_chunks == 2 and rec.decision is None
    assert rec.ttfa_s is not None and 0 < rec.ttfa_s <= rec.inference_s
    assert stack["policy"].resets[0] == rec.key  # Reset before the first PredictChunk
    assert len(stack["policy"].observations[rec.key]) == 2


def test_observation_and_action_mapping(run, stack) -> None:
    env: RecordingEnv = run["env"]
    key = "libero_object/base/0/0/0/baseline"
    first = stack["policy"].observations[key][0]
    reset_obs = env.resets[0]
    assert set(first.images) == {"image", "wrist_image"}
    for cam in ("image", "wrist_image"):
        np.testing.assert_array_equal(first.images[cam], reset_obs["images"][cam])
    np.testing.assert_array_equal(first.state, reset_obs["state"])
    assert (
        first.instruction
        == reset_obs["instruction"]
        == "pick up the alphabet soup and place it in the basket"
    )
    # the whole first chunk, then the first two actions of the second one (the step cap), in order
    executed = np.stack(env.actions[0])
    expected = np.concatenate([chunk_for(0), chunk_for(1)[:2]]).astype(np.float64)
    np.testing.assert_array_equal(executed, expected)
    # the second request carries the observation after the 4th step
    second = stack["policy"].observations[key][1]
    np.testing.assert_array_equal(second.images["image"], env.after[0][CHUNK - 1]["images"]["image"])
    np.testing.assert_array_equal(second.state, env.after[0][CHUNK - 1]["state"])


def test_routed_episodes_act_think_abstain(run, stack) -> None:
    recs = _by_key(run)
    act = recs["libero_object/base/0/0/0/routed"]
    assert (act.status, act.decision, act.initial_decision, act.steps, act.n_chunks) == (
        "ok",
        "act",
        "act",
        6,
        2,
    )
    assert act.bundle_id == "test-bundle" and act.ttfa_s is not None and act.saved_steps == 0
    think = recs["libero_object/base/0/1/0/routed"]
    assert (think.decision, think.initial_decision, think.think_ran, think.through_think) == (
        "act",
        "think",
        True,
        True,
    )
    abstain = recs["libero_object/base/0/2/0/routed"]
    assert (abstain.status, abstain.decision, abstain.steps, abstain.success) == ("ok", "abstain", 0, False)
    assert abstain.saved_steps == MAX_STEPS and abstain.ttfa_s is None
    gw = stack["gateway"]
    assert (
        gw.ended[abstain.episode_id] == gateway_pb2.EPISODE_OUTCOME_FAILURE
    )  # ended at once, nothing stepped
    assert gw.steps[abstain.episode_id] == []
    assert gw.ended[act.episode_id] == gateway_pb2.EPISODE_OUTCOME_FAILURE
    tags, _ = gw.starts[act.episode_id]
    assert tags["suite"] == "libero_object" and tags["sim_key"] == act.key


def test_failing_policy_and_gateway_mark_episodes_errored(run) -> None:
    recs = _by_key(run)
    base = recs["libero_object/base/0/3/0/baseline"]
    assert (base.status, base.error_stage, base.success) == ("errored", "policy", False)
    assert base.error.startswith("UNAVAILABLE") and base.steps == CHUNK
    routed = recs["libero_object/base/0/3/0/routed"]
    assert (routed.status, routed.error_stage, routed.success) == ("errored", "gateway", False)
    assert routed.error.startswith("DEADLINE_EXCEEDED")
    # the run went on: every planned episode has a record, and the report counts the errored ones apart
    assert len(run["summary"].records) == len(run["specs"]) and run["summary"].errored == 2
    row = build_report(run["summary"].records)[0]
    assert row.baseline is not None and row.routed is not None
    assert (row.baseline.episodes, row.baseline.errored) == (3, 1)
    assert (row.routed.episodes, row.routed.errored, row.routed.act, row.routed.abstain) == (4, 1, 2, 1)
    assert (row.routed.act_through_think, row.routed.prevented_failures) == (1, 1)


def test_cache_resumes_without_rerunning(run, stack) -> None:
    config: RunConfig = run["config"]
    cached = read_cache(config.cache_path)
    assert set(cached) == {s.key for s in run["specs"]}
    n_starts = len(stack["gateway"].starts)
    again = run_episodes(config, run["specs"], env_factory=lambda *a: pytest.fail("nothing should run"))
    assert (again.ran, again.cached) == (0, len(run["specs"]))
    assert len(stack["gateway"].starts) == n_starts


def test_collection_is_a_detector_dataset(run, stack) -> None:
    summary = write_collection(run["summary"].records, run["config"].cache_path, run["out"] / "D.npz")
    assert (summary.rows, summary.skipped_errored, summary.skipped_abstained) == (4, 2, 1)
    ds = load_dataset(run["out"] / "D.npz")
    assert list(ds.episode_id) == [
        "libero_object/base/0/0/0/baseline",
        "libero_object/base/0/2/0/baseline",
        "libero_object/base/0/0/0/routed",
        "libero_object/base/0/1/0/routed",
    ]
    assert ds.vision_dim == DV and ds.text_dim == DT and ds.outcome.tolist() == [0, 0, 0, 0]
    assert ds.backbone_id == "test-backbone"  # from Embedding.GetBackboneInfo
    # the frames Embed got (the run's default encoding; this backbone says no encoder size, so none resized)
    assert ds.meta["frame_encoding"] == "raw"
    assert ds.meta["frame_sizes"] == {"image": "none", "wrist_image": "none"}
    assert ds.has_think.tolist() == [False, False, False, True]
    np.testing.assert_array_equal(ds.z_text_think[3], np.full(DT, 0.5, np.float32))
    # z_vis is the embedding of the first observation of that episode
    env: RecordingEnv = run["env"]
    first_routed = env.resets[3]  # order: baseline 0, 2, 3, then routed 0, ...
    expected = np.concatenate(
        [first_routed["images"][c].reshape(-1, 3).mean(0) for c in ("image", "wrist_image")]
    ).astype(np.float32)
    np.testing.assert_allclose(ds.z_vis[2], expected, rtol=1e-6)


def test_think_offline_on_the_first_frame_gives_z_text_think(run, stack, tmp_path) -> None:
    """--think-offline: Think on each collected episode's first frame; parsed answers become z_text_think, and a
    cache collected without Think is run again for it."""
    config = dataclasses.replace(run["config"], cache_path=str(tmp_path / "episodes.jsonl"), video_dir=None)
    specs = [EpisodeSpec("libero_object", "base", 0, i, 0, "baseline") for i in (0, 2)]
    env: RecordingEnv = run["env"]
    first = run_episodes(config, specs, env_factory=lambda *a: env)
    assert [r.think_offline for r in first.records] == [{}, {}] and stack["embedding"].thinks == []

    thinking = dataclasses.replace(config, think_offline=True)
    resets = len(env.resets)
    again = run_episodes(thinking, specs, env_factory=lambda *a: env)
    assert (again.ran, again.cached) == (2, 0)
    # Think saw each episode's first frame, the one the Embedding service embedded.
    for think_obs, first_obs in zip(stack["embedding"].thinks, env.resets[resets:], strict=True):
        np.testing.assert_array_equal(think_obs.images["image"], first_obs["images"]["image"])
        assert think_obs.instruction == first_obs["instruction"]
    parsed = [r.think_offline["parsed"] for r in again.records]
    assert parsed == [True, False]
    assert again.records[1].think_offline["parse_error"] == "no fields found"
    assert all(r.think_offline["seconds"] >= 0 and not r.errored for r in again.records)

    summary = write_collection(again.records, thinking.cache_path, tmp_path / "D.npz")
    assert (summary.rows, summary.think_rows, summary.think_unparsed) == (2, 1, 1)
    ds = load_dataset(tmp_path / "D.npz")
    assert ds.has_think.tolist() == [True, False]
    np.testing.assert_array_equal(ds.z_text_think[0], np.full(DT, 0.25, np.float32))
    # Now the cache has Think: nothing runs again.
    cached = run_episodes(thinking, specs, env_factory=lambda *a: pytest.fail("nothing should run"))
    assert (cached.ran, cached.cached) == (0, 2)
    with pytest.raises(RunnerError, match="think_offline: needs collect"):
        dataclasses.replace(thinking, collect=False)


def test_episodes_cached_in_another_encoding_run_again(run, tmp_path) -> None:
    config = dataclasses.replace(run["config"], cache_path=str(tmp_path / "episodes.jsonl"), video_dir=None)
    specs = [EpisodeSpec("libero_object", "base", 0, 0, 0, "baseline")]
    env: RecordingEnv = run["env"]
    first = run_episodes(config, specs, env_factory=lambda *a: env)
    assert [r.frame_encoding for r in first.records] == ["raw"]
    jpeg = dataclasses.replace(config, frames=FrameEncoding("jpeg", 80))
    again = run_episodes(jpeg, specs, env_factory=lambda *a: env)
    assert (again.ran, again.cached) == (1, 0) and [r.frame_encoding for r in again.records] == ["jpeg80"]
    cached = run_episodes(jpeg, specs, env_factory=lambda *a: pytest.fail("nothing should run"))
    assert (cached.ran, cached.cached) == (0, 1)


@pytest.mark.slow
def test_parallel_spawn_workers_own_their_env_and_channels(stack, tmp_path) -> None:
    config = RunConfig(
        suites="libero_object",
        variants="base",
        tasks=(0, 1),
        modes="baseline",
        workers=2,
        image_size=64,
        max_steps=3,
        settle_steps=2,
        policy=stack["target"],
        timeout_s=20.0,
        cache_path=str(tmp_path / "episodes.jsonl"),
        progress=False,
    )
    specs = [EpisodeSpec("libero_object", "base", t, 0, 1, "baseline") for t in (0, 1)]
    summary = run_episodes(config, specs)
    assert [r.key for r in summary.records] == [s.key for s in specs]
    assert all(r.status == "ok" and r.steps == 3 for r in summary.records), [r.error for r in summary.records]
    assert all(r.worker_pid not in (0, os.getpid()) for r in summary.records)
    assert set(read_cache(config.cache_path)) == {s.key for s in specs}
    for spec in specs:  # each episode reached the policy with its own first observation
        assert len(stack["policy"].observations[spec.key]) == 1


def test_videos_of_first_episodes(run) -> None:
    import cv2

    recs = _by_key(run)
    for key, frames in (
        ("libero_object/base/0/0/0/baseline", 1 + MAX_STEPS),
        ("libero_object/base/0/0/0/routed", 1 + MAX_STEPS),
    ):
        path = recs[key].video_file
        assert path.endswith(".mp4") and os.path.isfile(path)
        cap = cv2.VideoCapture(path)
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == frames
        ok, frame = cap.read()
        cap.release()
        assert ok and frame.shape == (64, 64, 3)
    assert recs["libero_object/base/0/2/0/routed"].video_file == ""  # only init state 0 is filmed


def test_cameras_render_only_at_chunk_boundaries(run) -> None:
    env: RecordingEnv = run["env"]
    # order of resets: baseline 0, 2, 3, then routed 0, 1, 2 (abstained: no step), 3
    filmed, plain = env.rendered[0], env.rendered[1]
    assert filmed == [True] * MAX_STEPS  # the video needs every frame
    # chunk 0 (steps 1-4): only its last frame goes to the policy; chunk 1 ends at the step limit (no request)
    assert plain == [False, False, False, True, False, False]
    assert all(o["images"] == {} for o, r in zip(env.after[1], plain, strict=True) if not r)
    assert set(env.after[1][CHUNK - 1]["images"]) == {"image", "wrist_image"}
