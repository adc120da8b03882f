# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
"""Gateway on loopback, in front of real scoring and router services and synthetic embedding / policy peers
(plus one full chain with the real tiny SmolVLA embedding and policy services, marked slow)."""

from __future__ import annotations

import dataclasses
import threading

import grpc
import numpy as np
import pytest
import torch
from backbone_fixtures import make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401
from metrics_page import metrics_text

from att_wire.client import EpisodeNotActing, GatewayClient, RoutedPolicy
from att_wire.observation import observation_dict_to_proto
from att_wire.pb import gateway_pb2, gateway_pb2_grpc, tensor_pb2
from att_wire.tensors import to_proto
from detector import CalibrationBundle, load_dataset
from services.common.config import cache_dir
from services.common.server import ServerConfig
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import build_gateway_server
from services.gateway.settings import GatewaySettings
from services.gateway.store import EpisodeStore
from services.router.core import RouterSettings
from services.router.server import RouterServiceConfig, build_router_server
from services.scoring.core import BundleExpectation, BundleMismatch
from services.scoring.server import ScoringServiceConfig, build_scoring_server
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_synthetic_embedding,
    start_synthetic_policy,
    think_texts_by_resolution,
)

torch.set_num_threads(1)
CACHE = cache_dir()
ENRICHED_ACT = "think and act. Objects: red bowl. Target: red bowl. Plan: 1. grasp 2. place."
SETTINGS_FIELDS = {f.name for f in dataclasses.fields(GatewaySettings)}


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def world():
    backbone = SyntheticBackbone()
    path = cached_synthetic_bundle(CACHE, backbone, seed=0)
    bundle = CalibrationBundle.load(path)
    cases = embeddings_by_decision(bundle, backbone)
    assert sorted(cases) == [0, 1, 2]
    texts = think_texts_by_resolution(bundle, cases[1][0], backbone)
    assert sorted(texts) == [0, 2]
    backbone.embeddings.update(
        {
            "act task": cases[0],
            "abstain task": cases[2],
            "think and act": cases[1],
            "think and abstain": cases[1],
        }
    )
    backbone.thoughts["think and act"] = (ENRICHED_ACT, texts[0])
    backbone.thoughts["think and abstain"] = (
        "think and abstain. Objects: ?. Target: ?. Plan: 1. ?.",
        texts[2],
    )
    return {"backbone": backbone, "bundle_path": path, "cases": cases, "texts": texts}


def _start_stack(world, tmp_path, clock=None, score_in_process=False, **gateway_options):
    backbone = world["backbone"]
    embedding = start_synthetic_embedding(backbone)
    policy = start_synthetic_policy(backbone)
    scoring = build_scoring_server(ScoringServiceConfig(bundle=str(world["bundle_path"])))
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(world["bundle_path"]),
            scoring_target=f"127.0.0.1:{scoring.port}",
            embedding_target=embedding.target,
            settings=RouterSettings(think_timeout_s=2.0),
            score_in_process=score_in_process,
        )
    )
    settings = {"embed_timeout_s": 1.0, "route_timeout_s": 3.0, "policy_timeout_s": 1.0}
    settings.update((k, gateway_options.pop(k)) for k in list(gateway_options) if k in SETTINGS_FIELDS)
    options = {
        "embedding_target": embedding.target,
        "router_target": f"127.0.0.1:{router.port}",
        "policy_target": policy.target,
        "scoring_target": f"127.0.0.1:{scoring.port}",
        "settings": GatewaySettings(**settings),
        "episode_store": str(tmp_path / "episodes"),
        "startup_timeout_s": 30.0,
        "server": ServerConfig(metrics_port=0, max_message_bytes=1024 * 1024),
        **gateway_options,
    }
    gateway = build_gateway_server(GatewayServiceConfig(**options), **({"clock": clock} if clock else {}))
    stack = {
        "embedding": embedding,
        "policy": policy,
        "scoring": scoring,
        "router": router,
        "gateway": gateway,
    }
    return stack, GatewayClient(f"127.0.0.1:{gateway.port}", timeout_s=5.0)


def _stop_stack(stack, client):
    client.close()
    for name in ("gateway", "router", "scoring", "embedding", "policy"):
        stack[name].stop()


@pytest.fixture
def stack(world, tmp_path):
    stack, client = _start_stack(world, tmp_path)
    yield stack, client
    _stop_stack(stack, client)


@pytest.fixture(params=["router service", "route in process"])
def routed(request, world, tmp_path):
    """The gateway routing through the router service, or in its own process (route_in_process): the same
    decisions, Think trace, timings and errors either way."""
    if request.param == "router service":
        stack, client = _start_stack(world, tmp_path)
    else:
        stack, client = _start_stack(world, tmp_path, route_in_process=True, bundle=str(world["bundle_path"]))
        stack["router"].stop()  # only the gateway's own router answers now
        stack["scoring"].stop()
    yield stack, client
    _stop_stack(stack, client)


def _metrics(stack) -> str:
    return metrics_text(stack["gateway"].handle.metrics_port)


def _broken_score(z_vis, z_text):
    """Stands in for Scorer.score when the bundle's arrays are gone: in-process scoring then fails."""
    raise RuntimeError("bundle arrays gone")


def test_full_chain_act_step_end_records_the_episode(routed, world, tmp_path):
    stack, client = routed
    obs = world["backbone"].observation("act task")
    start = client.start_episode(obs, tags={"suite": "libero_spatial", "variant": "base", "task": "3"})
    assert start.decision == "act" and start.initial_decision == "act" and start.acts
    assert (
        start.first_chunk is not None
        and start.first_chunk.shape == (10, 7)
        and start.first_chunk.dtype == np.float32
    )
    assert start.think is None and start.bundle_id
    assert start.score_vector_names == ("gmm_fused",) and start.probabilities.shape == (3,)
    assert start.detector_names == ("gmm_vision", "gmm_text", "gmm_fused", "knn_vision")
    t = start.timings
    assert min(t["embed"], t["score"], t["route"], t["policy"]) > 0 and t["think"] == 0
    assert t["total"] >= t["embed"] + t["policy"]
    assert stack["policy"].servicer.resets == []  # a fresh episode id has no policy state to reset

    raw = gateway_pb2_grpc.GatewayStub(client.channel)
    for i in (1, 2):
        step = raw.Step(
            gateway_pb2.StepRequest(episode_id=start.episode_id, observation=observation_dict_to_proto(obs)),
            timeout=5,
        )
        assert step.step_index == i and step.timings.policy_seconds > 0
    assert client.step(start.episode_id, obs).shape == (10, 7)
    end = client.end_episode(start.episode_id, success=True)
    assert end.recorded and end.decision == "act" and end.steps == 3
    assert stack["policy"].servicer.resets == [start.episode_id]  # the end frees the policy's episode state

    store = EpisodeStore(tmp_path / "episodes")
    assert len(store) == 1
    dataset = load_dataset(store.export(tmp_path / "next_calibration.npz"))
    assert len(dataset) == 1 and dataset.backbone_id == world["backbone"].backbone_id
    np.testing.assert_array_equal(dataset.z_vis[0], world["cases"][0][0])
    np.testing.assert_array_equal(dataset.z_text[0], world["cases"][0][1])
    assert dataset.outcome.tolist() == [1] and dataset.suite.tolist() == ["libero_spatial"]
    assert dataset.episode_id.tolist() == [start.episode_id]
    assert not dataset.has_think.any()

    text = _metrics(stack)
    assert 'att_decisions_total{decision="act"} 1.0' in text
    assert 'att_episodes_total{outcome="success"} 1.0' in text
    assert "att_time_to_first_action_seconds_count 1.0" in text
    assert 'att_stage_duration_seconds_count{stage="embed"} 1.0' in text
    assert (
        'grpc_server_handled_total{grpc_code="OK",grpc_method="Step",grpc_service="att.v1.Gateway",grpc_type="unary"} 3.0'
        in text
    )


def test_abstain_has_no_actions(routed, world):
    stack, client = routed
    start = client.start_episode(world["backbone"].observation("abstain task"))
    assert (start.decision, start.initial_decision) == ("abstain", "abstain")
    assert start.first_chunk is None and "Abstain" in start.reason
    with pytest.raises(grpc.RpcError) as err:
        client.step(start.episode_id, world["backbone"].observation("abstain task"))
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "abstained" in err.value.details()
    end = client.end_episode(start.episode_id, success=False)
    assert not end.recorded and "abstained" in end.reason
    assert stack["policy"].controls.calls.get("PredictChunk", 0) == 0
    assert 'att_episodes_total{outcome="abstained"} 1.0' in _metrics(stack)


def test_think_resolving_to_act_runs_the_policy_on_the_enriched_instruction(routed, world, tmp_path):
    stack, client = routed
    obs = world["backbone"].observation("think and act")
    start = client.start_episode(obs)
    assert (start.initial_decision, start.decision) == ("think", "act")
    assert start.think is not None and start.think["parsed"] and start.think["decision_after"] == "act"
    assert start.think["enriched_instruction"] == ENRICHED_ACT
    np.testing.assert_array_equal(start.think["z_text_think"][0], world["texts"][0])
    assert start.timings["think"] > 0 and start.first_chunk is not None
    assert stack["policy"].servicer.instructions == [ENRICHED_ACT]
    client.step(start.episode_id, obs)  # the robot keeps sending its own instruction
    assert stack["policy"].servicer.instructions == [ENRICHED_ACT, ENRICHED_ACT]
    assert client.end_episode(start.episode_id, success=False).recorded
    dataset = load_dataset(EpisodeStore(tmp_path / "episodes").export(tmp_path / "d.npz"))
    np.testing.assert_array_equal(dataset.z_text_think[0], world["texts"][0])
    assert dataset.outcome.tolist() == [0]
    assert 'att_think_resolutions_total{resolution="act"} 1.0' in _metrics(stack)


def test_think_resolving_to_abstain(routed, world):
    stack, client = routed
    start = client.start_episode(world["backbone"].observation("think and abstain"))
    assert (start.initial_decision, start.decision) == ("think", "abstain")
    assert start.think["ran"] and start.think["decision_after"] == "abstain"
    assert start.first_chunk is None
    assert stack["policy"].controls.calls.get("PredictChunk", 0) == 0
    assert 'att_think_resolutions_total{resolution="abstain"} 1.0' in _metrics(stack)


def _raw_start(stub, observation: tensor_pb2.Observation, **kwargs):
    return stub.StartEpisode(gateway_pb2.StartEpisodeRequest(observation=observation, **kwargs), timeout=5)


def test_bad_inputs_each_get_their_status(routed, world):
    stack, client = routed
    backbone = world["backbone"]
    stub = gateway_pb2_grpc.GatewayStub(client.channel)
    good = backbone.observation("act task")

    def proto(**changes):
        obs = {**good, **changes}
        return observation_dict_to_proto(obs)

    wrong_cameras = proto(images={"image": good["images"]["image"]})
    extra_camera = proto(images={**good["images"], "third": good["images"]["image"]})
    wrong_shape = proto(images={**good["images"], "wrist_image": np.zeros((16, 16, 3), np.uint8)})
    wrong_dtype = proto()
    to_proto(good["images"]["image"].astype(np.float32), out=wrong_dtype.images["image"].raw)
    short_bytes = proto()
    short_bytes.images["image"].raw.data = short_bytes.images["image"].raw.data[:-5]
    nan_state = proto(state=np.full(8, np.nan, np.float32))
    wrong_state = proto(state=np.zeros(5, np.float32))
    no_state = proto()
    no_state.ClearField("state")
    cases = [
        (wrong_cameras, "observation.images", "missing"),
        (extra_camera, "observation.images", "unexpected"),
        (wrong_shape, "observation.images['wrist_image'].raw", "expected 32x32"),
        (wrong_dtype, "observation.images['image'].raw", "dtype"),
        (short_bytes, "observation.images['image'].raw", "bytes"),
        (nan_state, "observation.state", "NaN"),
        (wrong_state, "observation.state", "shape"),
        (no_state, "observation.state", "required"),
        (proto(instruction=""), "observation.instruction", "empty"),
        (proto(instruction="x" * 1025), "observation.instruction", "characters"),
    ]
    for observation, field, word in cases:
        with pytest.raises(grpc.RpcError) as err:
            _raw_start(stub, observation)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, field
        assert err.value.details().startswith(field) and word in err.value.details(), err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        stub.StartEpisode(gateway_pb2.StartEpisodeRequest(), timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details().startswith(
        "observation"
    )
    with pytest.raises(grpc.RpcError) as err:
        _raw_start(stub, proto(), tags={f"k{i}": "v" for i in range(65)})
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details().startswith("tags")
    huge = proto(images={**good["images"], "image": np.zeros((600, 600, 3), np.uint8)})
    with pytest.raises(grpc.RpcError) as err:
        _raw_start(stub, huge)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED

    # Episode-level errors.
    for call in (
        lambda: client.step("no-such-episode", good),
        lambda: client.end_episode("no-such-episode", True),
    ):
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == grpc.StatusCode.NOT_FOUND and err.value.details().startswith("episode_id")
    with pytest.raises(grpc.RpcError) as err:
        client.step("", good)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    start = client.start_episode(good)
    assert start.acts
    with pytest.raises(grpc.RpcError) as err:
        client.step(start.episode_id, {**good, "instruction": "another task"})
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "instruction" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        client.step(start.episode_id, {**good, "state": np.zeros(3, np.float32)})
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details().startswith(
        "observation.state"
    )
    with pytest.raises(grpc.RpcError) as err:
        stub.EndEpisode(gateway_pb2.EndEpisodeRequest(episode_id=start.episode_id), timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details().startswith("outcome")
    assert client.end_episode(start.episode_id, True).recorded
    with pytest.raises(grpc.RpcError) as err:
        client.step(start.episode_id, good)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "ended" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        client.end_episode(start.episode_id, True)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "already ended" in err.value.details()

    # And the gateway keeps serving.
    again = client.start_episode(good)
    assert again.acts and client.step(again.episode_id, good).shape == (10, 7)
    assert client.backbone_info()["cameras"] == ("image", "wrist_image")


def test_downstream_failures_abstain_within_the_deadline(stack, world):
    stack, client = stack
    obs = world["backbone"].observation("act task")
    # Embedding hangs past the gateway's 1 s embed deadline.
    stack["embedding"].controls.release.clear()
    hung = client.start_episode(obs)
    stack["embedding"].controls.release.set()
    assert hung.decision == "abstain" and hung.initial_decision == "unspecified"
    assert "embedding deadline" in hung.reason and hung.first_chunk is None
    # Policy fails on the first chunk: Abstain too.
    stack["policy"].controls.fail_code = grpc.StatusCode.UNAVAILABLE
    no_policy = client.start_episode(obs)
    stack["policy"].controls.fail_code = None
    assert no_policy.decision == "abstain" and "policy failed on the first chunk" in no_policy.reason
    assert no_policy.initial_decision == "act"
    # Scoring goes away mid-test: the router has no evidence, so the episode abstains.
    stack["scoring"].stop()
    no_scoring = client.start_episode(obs)
    assert no_scoring.decision == "abstain" and "scoring unavailable" in no_scoring.reason
    # The router goes away mid-test.
    stack["router"].stop()
    no_router = client.start_episode(obs)
    assert no_router.decision == "abstain" and "router unavailable" in no_router.reason
    # The embedding service goes away.
    stack["embedding"].stop()
    no_embedding = client.start_episode(obs)
    assert no_embedding.decision == "abstain" and "embedding unavailable" in no_embedding.reason
    with pytest.raises(grpc.RpcError) as err:
        client.step(no_embedding.episode_id, obs)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    text = _metrics(stack)
    assert 'att_failsafe_abstains_total{reason="embedding unavailable"} 1.0' in text
    assert 'att_failsafe_abstains_total{reason="scoring unavailable"} 1.0' in text
    assert 'att_decisions_total{decision="abstain"} 5.0' in text


@pytest.fixture
def speculative(world, tmp_path):
    stack, client = _start_stack(world, tmp_path, speculative_first_chunk=True)
    assert stack["gateway"].gateway.settings.speculative_first_chunk  # separate policy server: on
    yield stack, client
    _stop_stack(stack, client)


def test_router_scoring_in_process_needs_no_scoring_service(world, tmp_path):
    stack, client = _start_stack(world, tmp_path, score_in_process=True)
    try:
        stack["scoring"].stop()  # only waited for at startup; no StartEpisode calls it now
        backbone = world["backbone"]
        act = client.start_episode(backbone.observation("act task"))
        assert act.acts and act.first_chunk is not None and act.timings["score"] > 0
        assert client.step(act.episode_id, backbone.observation("act task")).shape == (10, 7)
        assert client.end_episode(act.episode_id, success=True).recorded
        assert client.start_episode(backbone.observation("abstain task")).decision == "abstain"
        thought = client.start_episode(backbone.observation("think and act"))
        assert (thought.initial_decision, thought.decision) == ("think", "act") and thought.think["parsed"]
    finally:
        _stop_stack(stack, client)


def test_routing_in_process_serves_the_router_api_metrics_and_reloads(world, tmp_path):
    """route_in_process (with the speculative first chunk: the bench's fastest setting): the gateway answers
    att.v1.Router on its own port (health, GetBundleInfo, ReloadBundle that refuses another backbone's bundle),
    exports the router's and the score metrics, and an in-process failure abstains."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from att_wire.pb import router_pb2_grpc, scoring_pb2
    from att_wire.services import ROUTER_SERVICE

    stack, client = _start_stack(
        world,
        tmp_path,
        route_in_process=True,
        bundle=str(world["bundle_path"]),
        bundle_root=str(world["bundle_path"].parent),
        speculative_first_chunk=True,
    )
    stack["router"].stop()
    stack["scoring"].stop()
    backbone = world["backbone"]
    try:
        health = health_pb2_grpc.HealthStub(client.channel)
        status = health.Check(health_pb2.HealthCheckRequest(service=ROUTER_SERVICE), timeout=5).status
        assert status == health_pb2.HealthCheckResponse.SERVING
        router = router_pb2_grpc.RouterStub(client.channel)
        info = router.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5)
        assert info.bundle_id == CalibrationBundle.load(world["bundle_path"]).bundle_id

        act = client.start_episode(backbone.observation("act task"))
        assert act.acts and act.bundle_id == info.bundle_id and act.first_chunk is not None
        assert stack["policy"].controls.calls["PredictChunk"] == 1  # the speculative chunk was the answer
        thought = client.start_episode(backbone.observation("think and abstain"))
        assert (thought.initial_decision, thought.decision) == ("think", "abstain")
        text = _metrics(stack)
        assert 'att_router_decisions_total{decision="act",stage="final"} 1.0' in text
        assert 'att_router_think_resolutions_total{resolution="abstain"} 1.0' in text
        assert 'att_detector_score_count{detector="gmm_fused"} 2.0' in text
        assert 'att_decisions_total{decision="act"} 1.0' in text

        other = cached_synthetic_bundle(CACHE, SyntheticBackbone(backbone_id="synthetic:other"), seed=0)
        with pytest.raises(grpc.RpcError) as err:
            router.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=other.name), timeout=30)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "backbone" in err.value.details()
        assert err.value.details().count(other.name) == 1, err.value.details()
        assert str(other.parent) not in err.value.details()
        newer = cached_synthetic_bundle(CACHE, backbone, seed=1)
        reloaded = router.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=newer.name), timeout=30)
        assert reloaded.bundle_id != info.bundle_id
        after = client.start_episode(backbone.observation("act task"))
        assert after.bundle_id == reloaded.bundle_id

        stack["gateway"].gateway.router.router.scoring.scorer.score = _broken_score
        failed = client.start_episode(backbone.observation("act task"))
        assert failed.decision == "abstain" and failed.first_chunk is None
        assert "in-process scoring" in failed.reason and failed.initial_decision == "unspecified"
        assert 'att_router_failsafe_abstains_total{reason="scoring failed"} 1.0' in _metrics(stack)
    finally:
        _stop_stack(stack, client)


def test_routing_in_process_in_error_mode_fails_the_call(world, tmp_path):
    stack, client = _start_stack(
        world,
        tmp_path,
        route_in_process=True,
        bundle=str(world["bundle_path"]),
        on_downstream_failure="error",
    )
    try:
        obs = world["backbone"].observation("act task")
        assert client.start_episode(obs).acts

        stack["gateway"].gateway.router.router.scoring.scorer.score = _broken_score
        with pytest.raises(grpc.RpcError) as err:
            client.start_episode(obs)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "scoring failed" in err.value.details()
        assert 'att_failsafe_abstains_total{reason="scoring failed"} 1.0' in _metrics(stack)
    finally:
        _stop_stack(stack, client)


def test_routing_in_process_refuses_a_bundle_of_another_backbone(world, tmp_path):
    other = cached_synthetic_bundle(CACHE, SyntheticBackbone(backbone_id="synthetic:other"), seed=0)
    embedding = start_synthetic_embedding(world["backbone"])
    policy = start_synthetic_policy(world["backbone"])
    try:
        with pytest.raises(BundleMismatch, match="backbone_id"):
            build_gateway_server(
                GatewayServiceConfig(
                    embedding_target=embedding.target,
                    policy_target=policy.target,
                    router_target="",
                    route_in_process=True,
                    bundle=str(other),
                    startup_timeout_s=30.0,
                )
            )
    finally:
        embedding.stop()
        policy.stop()
    # no bundle with route_in_process is collection mode (tests/test_bundles.py), not an error
    assert GatewayServiceConfig(route_in_process=True, router_target="").bundle == ""


def test_speculative_first_chunk_is_the_act_answer(speculative, world):
    stack, client = speculative
    obs = world["backbone"].observation("act task")
    start = client.start_episode(obs)
    assert start.acts and start.first_chunk is not None and start.first_chunk.shape == (10, 7)
    policy = stack["policy"]
    assert policy.controls.calls["PredictChunk"] == 1 and policy.servicer.instructions == ["act task"]
    assert policy.servicer.resets == [] and start.timings["policy"] > 0
    assert client.step(start.episode_id, obs).shape == (10, 7)
    assert client.end_episode(start.episode_id, success=True).recorded
    assert 'att_speculative_first_chunks_total{result="used"} 1.0' in _metrics(stack)


def test_speculative_first_chunk_never_leaves_on_abstain(speculative, world):
    stack, client = speculative
    policy = stack["policy"]
    obs = world["backbone"].observation("abstain task")
    start = client.start_episode(obs)
    assert start.decision == "abstain" and start.first_chunk is None
    with pytest.raises(grpc.RpcError) as err:
        client.step(start.episode_id, obs)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "abstained" in err.value.details()
    # What the policy kept of the episode is released once the speculative call has ended.
    assert policy.controls.wait_finished("Reset", 1, timeout_s=10)
    assert policy.servicer.resets == [start.episode_id]
    assert policy.controls.calls["PredictChunk"] <= 1
    assert 'att_speculative_first_chunks_total{result="discarded"} 1.0' in _metrics(stack)
    # A failed embedding also abstains, with the chunk dropped and the policy's episode released.
    stack["embedding"].controls.fail_code = grpc.StatusCode.UNAVAILABLE
    failed = client.start_episode(world["backbone"].observation("act task"))
    stack["embedding"].controls.fail_code = None
    assert (
        failed.decision == "abstain"
        and "embedding unavailable" in failed.reason
        and failed.first_chunk is None
    )
    assert policy.controls.wait_finished("Reset", 2, timeout_s=10)
    assert policy.servicer.resets == [start.episode_id, failed.episode_id]


def test_speculative_first_chunk_is_asked_again_after_think_changes_the_instruction(speculative, world):
    stack, client = speculative
    policy = stack["policy"]
    start = client.start_episode(world["backbone"].observation("think and act"))
    assert (start.initial_decision, start.decision) == ("think", "act") and start.first_chunk is not None
    # The speculative chunk answered the robot's instruction; the episode is Reset and asked on the enriched one.
    assert policy.servicer.instructions == ["think and act", ENRICHED_ACT]
    assert policy.servicer.resets == [start.episode_id]
    assert 'att_speculative_first_chunks_total{result="discarded"} 1.0' in _metrics(stack)


def test_speculative_first_chunk_failing_abstains(speculative, world):
    stack, client = speculative
    stack["policy"].controls.fail_code = grpc.StatusCode.UNAVAILABLE
    start = client.start_episode(world["backbone"].observation("act task"))
    stack["policy"].controls.fail_code = None
    assert start.decision == "abstain" and start.initial_decision == "act" and start.first_chunk is None
    assert "policy failed on the first chunk" in start.reason and "policy unavailable" in start.reason
    with pytest.raises(grpc.RpcError) as err:
        client.step(start.episode_id, world["backbone"].observation("act task"))
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_speculation_is_off_when_the_policy_shares_the_embedding_model(world, tmp_path):
    from att_wire.pb import embedding_pb2_grpc, policy_pb2_grpc
    from att_wire.services import EMBEDDING_SERVICE, POLICY_SERVICE
    from services.common.server import build_server
    from services.gateway.peers import policy_shares_embedding
    from testing.synthetic import (
        PeerControls,
        SyntheticEmbeddingServicer,
        SyntheticPolicyServicer,
    )

    backbone = world["backbone"]
    controls = PeerControls()

    def register(server: grpc.Server) -> None:  # one server with both, like the embedding's serve_policy
        embedding_pb2_grpc.add_EmbeddingServicer_to_server(
            SyntheticEmbeddingServicer(backbone, controls), server
        )
        policy_pb2_grpc.add_PolicyServicer_to_server(SyntheticPolicyServicer(backbone, controls), server)

    _server, port, handle = build_server(ServerConfig(), register, [EMBEDDING_SERVICE, POLICY_SERVICE])
    handle.mark_serving()
    separate = start_synthetic_policy(backbone)
    try:
        with (
            grpc.insecure_channel(f"localhost:{port}") as both,
            grpc.insecure_channel(separate.target) as alone,
        ):
            assert policy_shares_embedding(
                f"localhost:{port}", f"127.0.0.1:{port}", both
            )  # told by its health
            assert policy_shares_embedding("a:1", "a:1", alone)  # the same target
            assert not policy_shares_embedding(separate.target, f"127.0.0.1:{port}", alone)
        router = build_router_server(
            RouterServiceConfig(
                bundle=str(world["bundle_path"]),
                scoring_target="127.0.0.1:1",
                embedding_target=f"127.0.0.1:{port}",
            )
        )
        gateway = build_gateway_server(
            GatewayServiceConfig(
                embedding_target=f"127.0.0.1:{port}",
                policy_target=f"localhost:{port}",
                router_target=f"127.0.0.1:{router.port}",
                settings=GatewaySettings(speculative_first_chunk=True),
                startup_timeout_s=30.0,
            )
        )
        try:
            assert not gateway.gateway.settings.speculative_first_chunk
            start = GatewayClient(f"127.0.0.1:{gateway.port}", timeout_s=5.0).start_episode(
                backbone.observation("act task")
            )
            assert controls.calls.get("PredictChunk", 0) == (1 if start.acts else 0)
        finally:
            gateway.stop()
            router.stop()
    finally:
        separate.stop()
        handle.stop(None)


def test_error_mode_fails_the_call_instead(world, tmp_path):
    stack, client = _start_stack(world, tmp_path, on_downstream_failure="error")
    try:
        obs = world["backbone"].observation("act task")
        assert client.start_episode(obs).acts
        stack["scoring"].stop()
        with pytest.raises(grpc.RpcError) as err:
            client.start_episode(obs)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "scoring" in err.value.details()
        stack["router"].stop()
        with pytest.raises(grpc.RpcError) as err:
            client.start_episode(obs)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "router unavailable" in err.value.details()
    finally:
        _stop_stack(stack, client)


def test_policy_failure_ends_only_that_episode(stack, world):
    stack, client = stack
    obs = world["backbone"].observation("act task")
    doomed = client.start_episode(obs)
    survivor = client.start_episode(obs)
    stack["policy"].controls.fail_code = grpc.StatusCode.INTERNAL
    with pytest.raises(grpc.RpcError) as err:
        client.step(doomed.episode_id, obs)
    stack["policy"].controls.fail_code = None
    assert err.value.code() == grpc.StatusCode.INTERNAL
    assert "policy failed" in err.value.details() and doomed.episode_id in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        client.step(doomed.episode_id, obs)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "policy failure" in err.value.details()
    assert client.step(survivor.episode_id, obs).shape == (10, 7)
    end = client.end_episode(doomed.episode_id, success=False)
    assert not end.recorded and "policy failed" in end.reason
    assert client.end_episode(survivor.episode_id, success=True).recorded
    text = _metrics(stack)
    assert 'att_episodes_total{outcome="policy_failed"} 1.0' in text


def test_open_episodes_are_capped(world, tmp_path):
    stack, client = _start_stack(world, tmp_path, max_episodes=2)
    try:
        obs = world["backbone"].observation("act task")
        first, second = (
            client.start_episode(obs),
            client.start_episode(world["backbone"].observation("abstain task")),
        )
        with pytest.raises(grpc.RpcError) as err:
            client.start_episode(obs)
        assert (
            err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            and "2 episodes are open" in err.value.details()
        )
        client.end_episode(second.episode_id, False)  # an abstained episode counts until it ends, too
        third = client.start_episode(obs)
        assert third.acts and stack["gateway"].gateway.open_episodes() == 2
        client.end_episode(first.episode_id, True)
        client.end_episode(third.episode_id, True)
        assert stack["gateway"].gateway.open_episodes() == 0
    finally:
        _stop_stack(stack, client)


def test_abandoned_episodes_expire(world, tmp_path):
    clock = FakeClock()
    stack, client = _start_stack(world, tmp_path, clock=clock, episode_ttl_s=60.0, ended_ttl_s=60.0)
    try:
        obs = world["backbone"].observation("act task")
        abandoned = client.start_episode(obs)
        kept = client.start_episode(obs)
        gateway = stack["gateway"].gateway
        assert gateway.open_episodes() == 2
        clock.now += 45
        client.step(kept.episode_id, obs)  # touching an episode keeps it alive
        clock.now += 30
        with pytest.raises(grpc.RpcError) as err:
            client.step(abandoned.episode_id, obs)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND and "expired" in err.value.details()
        assert gateway.open_episodes() == 1  # the expired one is counted out, once
        assert client.step(kept.episode_id, obs).shape == (10, 7)
        client.end_episode(kept.episode_id, True)
        assert gateway.open_episodes() == 0
        clock.now += 61
        stack["gateway"].gateway.expire_now()
        with pytest.raises(grpc.RpcError) as err:
            client.end_episode(kept.episode_id, True)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        assert 'att_episodes_total{outcome="expired"} 1.0' in _metrics(stack)
        assert stack["gateway"].gateway.open_episodes() == 0
    finally:
        _stop_stack(stack, client)


def test_routed_policy_and_concurrent_episodes(stack, world):
    stack, client = stack
    backbone = world["backbone"]
    policy = RoutedPolicy(client, tags={"suite": "test"})
    with pytest.raises(EpisodeNotActing):
        policy.infer(backbone.observation("act task"))
    start = policy.start(backbone.observation("act task"))
    assert start.acts and policy.acting
    assert policy.infer(backbone.observation("act task", seed=1)).shape == (10, 7)
    assert policy.end(True).recorded and not policy.acting
    policy.start(backbone.observation("abstain task"))
    with pytest.raises(EpisodeNotActing, match="abstained"):
        policy.infer(backbone.observation("abstain task"))
    policy.end(False)

    errors: list[BaseException] = []

    def episode(i: int) -> None:
        try:
            obs = backbone.observation("act task", seed=i)
            s = client.start_episode(obs)
            assert s.acts
            for _ in range(3):
                client.step(s.episode_id, obs)
            assert client.end_episode(s.episode_id, i % 2 == 0).recorded
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=episode, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors[:2]


# ---- the whole chain with the real tiny SmolVLA embedding and policy services --------------------------------
ID_INSTRUCTIONS = (
    "pick up the black bowl and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl in the top drawer and place it on the plate",
)
OOD_INSTRUCTIONS = (
    "open the top drawer of the cabinet",
    "turn on the stove and put the moka pot on it",
    "put both the alphabet soup and the tomato sauce in the basket",
    "push the plate to the front of the stove",
)


@pytest.mark.slow
def test_full_chain_with_the_real_tiny_backbone(tiny_backbone, tiny_checkpoint, tmp_path):
    from backbone import BackboneConfig
    from detector import DetectorSettings, TrainSettings, calibrate, save_dataset
    from services.embedding.server import EmbeddingServiceConfig, build_embedding_server

    backbone = tiny_backbone
    info = backbone.info
    # A bundle calibrated on this backbone's own embeddings: the ID instructions succeeded, others failed.
    success = [make_observation(i, ID_INSTRUCTIONS[i % 4]) for i in range(40)]
    failure = [make_observation(100 + i, OOD_INSTRUCTIONS[i % 4]) for i in range(40)]
    rows = [backbone.embed(success[i : i + 8]) for i in range(0, 40, 8)] + [
        backbone.embed(failure[i : i + 8]) for i in range(0, 40, 8)
    ]
    z_vis = np.concatenate([r[0] for r in rows])
    z_text = np.concatenate([r[1] for r in rows])
    data = save_dataset(
        tmp_path / "tiny.npz",
        z_vis=z_vis,
        z_text=z_text,
        outcome=np.r_[np.ones(40), np.zeros(40)].astype(np.int8),
        episode_id=np.array([f"e{i}" for i in range(80)]),
        suite=np.array(["libero_spatial"] * 80),
        variant=np.array(["base"] * 40 + ["task"] * 40),
        meta={"backbone_id": info.backbone_id},
    )
    bundle = calibrate(
        load_dataset(data),
        "gmm_fused",
        seed=0,
        detector_settings=DetectorSettings(pca_dim=4, n_init=1),
        train_settings=TrainSettings(max_epochs=60),
        evaluate=False,
    )
    bundle.save(tmp_path / "bundle")
    bundle = CalibrationBundle.load(tmp_path / "bundle", backbone_id=info.backbone_id)

    # Observations the bundle Acts on and Abstains on, judged locally from the backbone's own embeddings.
    candidates = [make_observation(500 + i, ID_INSTRUCTIONS[i % 4]) for i in range(6)] + [
        make_observation(600 + i, OOD_INSTRUCTIONS[i % 4]) for i in range(6)
    ]
    cz_vis, cz_text = backbone.embed(candidates)
    local = np.argmax(bundle.classify(bundle.score_vector(cz_vis, cz_text)), axis=1)
    assert (local == 0).any() and (local == 2).any(), (
        f"the bundle should Act on some and Abstain on others: {local}"
    )

    embedding = build_embedding_server(
        EmbeddingServiceConfig(
            backbone=BackboneConfig(checkpoint=str(tiny_checkpoint), think_max_new_tokens=8),
            serve_policy=True,
        ),
        backbone=backbone,
    )
    scoring = build_scoring_server(
        ScoringServiceConfig(bundle=str(tmp_path / "bundle"), expectation=BundleExpectation(info.backbone_id))
    )
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(tmp_path / "bundle"),
            scoring_target=f"127.0.0.1:{scoring.port}",
            embedding_target=f"127.0.0.1:{embedding.port}",
        )
    )
    target = f"127.0.0.1:{embedding.port}"
    gateway = build_gateway_server(
        GatewayServiceConfig(
            embedding_target=target,
            policy_target=target,
            router_target=f"127.0.0.1:{router.port}",
            episode_store=str(tmp_path / "episodes"),
        )
    )
    client = GatewayClient(f"127.0.0.1:{gateway.port}", timeout_s=120)
    try:
        assert client.backbone_info()["image_height"] == info.image_height
        names = {0: "act", 1: "think", 2: "abstain"}
        acted = 0
        for i, obs in enumerate(candidates):
            plain = obs.as_dict()
            start = client.start_episode(plain, tags={"suite": "libero_spatial", "variant": "base"})
            assert start.initial_decision == names[int(local[i])], (i, start.reason)
            np.testing.assert_allclose(
                start.score_vector,
                bundle.score_vector(cz_vis[i : i + 1], cz_text[i : i + 1])[0],
                rtol=1e-3,
                atol=1e-3,
            )
            if start.initial_decision == "think":
                assert start.think is not None and start.think["ran"]  # the real (tiny) Think ran once
            else:
                assert start.decision == start.initial_decision and start.think is None
            if start.decision == "act":
                acted += 1
                assert start.first_chunk.shape == (info.chunk_size, info.action_dim)
                chunk = client.step(start.episode_id, plain)
                assert chunk.shape == (info.chunk_size, info.action_dim) and np.isfinite(chunk).all()
                assert client.end_episode(start.episode_id, success=True).recorded
            else:
                assert start.first_chunk is None
                assert not client.end_episode(start.episode_id, success=False).recorded
        assert acted >= int((local == 0).sum()) >= 1
        # Reset ran before Embed, so each first chunk reused the vision features of the Embed pass (one vision
        # pass for routing and acting); the Steps after it ran their own.
        registry = embedding.handle.registry
        assert registry.get_sample_value("att_policy_chunks_total", {"vision": "shared"}) == acted
        assert registry.get_sample_value("att_policy_chunks_total", {"vision": "own"}) == acted
        dataset = load_dataset(EpisodeStore(tmp_path / "episodes").export(tmp_path / "next.npz"))
        assert len(dataset) == acted and dataset.backbone_id == info.backbone_id
        assert dataset.vision_dim == info.vision_dim and dataset.text_dim == info.text_dim
    finally:
        client.close()
        for s in (gateway, router, scoring, embedding):
            s.stop()


def test_episode_store_exports_the_detector_dataset(tmp_path, capsys):
    import argparse

    from services.gateway import store as store_module
    from services.gateway.store import EpisodeRecord

    store = EpisodeStore(tmp_path / "episodes")
    rng = np.random.default_rng(0)
    for i in range(3):
        store.append(
            EpisodeRecord(
                episode_id=f"ep/{i}",
                z_vis=rng.normal(size=6).astype(np.float32),
                z_text=rng.normal(size=4).astype(np.float32),
                success=i != 1,
                z_text_think=rng.normal(size=4).astype(np.float32) if i == 2 else None,
                backbone_id="bb:one",
                tags={"suite": "libero_object", "variant": "swap"},
            )
        )
    assert len(store) == 3 and not list((tmp_path / "episodes").glob(".tmp-*"))
    with pytest.raises(ValueError, match="z_text_think"):
        store.append(EpisodeRecord("bad", np.zeros(6), np.zeros(4), True, z_text_think=np.zeros(3)))
    parser = argparse.ArgumentParser()
    store_module.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["episodes", "export", "--store", str(tmp_path / "episodes"), "--out", str(tmp_path / "d.npz")]
    )
    assert args.func(args) == 0 and "3 recorded episodes" in capsys.readouterr().out
    dataset = load_dataset(tmp_path / "d.npz")
    assert dataset.outcome.tolist() == [1, 0, 1] and dataset.episode_id.tolist() == ["ep/0", "ep/1", "ep/2"]
    assert dataset.has_think.tolist() == [False, False, True] and dataset.variant.tolist() == ["swap"] * 3
    assert dataset.backbone_id == "bb:one" and (dataset.vision_dim, dataset.text_dim) == (6, 4)
    store.append(
        EpisodeRecord("other", np.zeros(6, np.float32), np.zeros(4, np.float32), True, backbone_id="bb:two")
    )
    with pytest.raises(ValueError, match="mixes backbones"):
        store.export(tmp_path / "mixed.npz")
    assert len(load_dataset(store.export(tmp_path / "two.npz", backbone_id="bb:two"))) == 1


def test_a_hung_peer_still_gets_an_answer_within_the_callers_deadline(world, tmp_path):
    """Peer timeouts far longer than the robot's deadline: the gateway answers before that deadline anyway."""
    stack, client = _start_stack(
        world, tmp_path, embed_timeout_s=30.0, route_timeout_s=30.0, policy_timeout_s=30.0
    )
    short = GatewayClient(f"127.0.0.1:{stack['gateway'].port}", timeout_s=1.5)
    try:
        obs = world["backbone"].observation("act task")
        stack["embedding"].controls.release.clear()
        start = short.start_episode(obs)  # would raise DEADLINE_EXCEEDED if the gateway answered late
        stack["embedding"].controls.release.set()
        assert start.decision == "abstain" and "embedding deadline" in start.reason
        acting = short.start_episode(obs)
        assert acting.acts
        stack["policy"].controls.release.clear()
        with pytest.raises(grpc.RpcError) as err:
            short.step(acting.episode_id, obs)
        stack["policy"].controls.release.set()
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "policy failed" in err.value.details()  # the gateway's answer, not the client's own timeout
    finally:
        short.close()
        _stop_stack(stack, client)


def test_gateway_waits_for_its_peers_to_be_serving(world, tmp_path):
    backbone = world["backbone"]
    embedding = start_synthetic_embedding(backbone)
    policy = start_synthetic_policy(backbone)
    scoring = build_scoring_server(ScoringServiceConfig(bundle=str(world["bundle_path"])))
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(world["bundle_path"]),
            scoring_target=f"127.0.0.1:{scoring.port}",
            embedding_target=embedding.target,
        )
    )
    config = GatewayServiceConfig(
        embedding_target=embedding.target,
        router_target=f"127.0.0.1:{router.port}",
        policy_target=policy.target,
        startup_timeout_s=1.0,
    )
    try:
        embedding.handle.mark_not_serving()  # e.g. still loading its model
        with pytest.raises(TimeoutError, match="att.v1.Embedding not SERVING"):
            build_gateway_server(config)
        embedding.handle.mark_serving()
        gateway = build_gateway_server(config)
        try:
            with GatewayClient(f"127.0.0.1:{gateway.port}", timeout_s=5) as client:
                assert client.backbone_info()["state_dim"] == backbone.state_dim
                assert client.start_episode(backbone.observation("act task")).acts
        finally:
            gateway.stop()
    finally:
        for s in (router, scoring, embedding, policy):
            s.stop()
