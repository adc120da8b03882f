"""Router service on loopback: Classify, and Route through Act, Abstain, Think -> Act, Think -> Abstain, failures."""

from __future__ import annotations

import uuid

import grpc
import numpy as np
import pytest
import torch
from metrics_page import metrics_text

from att_wire.observation import observation_dict_to_proto
from att_wire.pb import router_pb2, router_pb2_grpc, scoring_pb2, tensor_pb2
from att_wire.tensors import from_proto, to_proto
from detector import CalibrationBundle, resolve_think
from services.common.config import cache_dir
from services.common.server import ServerConfig
from services.router.core import RouterSettings
from services.router.server import RouterServiceConfig, build_router_server
from services.scoring.server import ScoringServiceConfig, build_scoring_server
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_synthetic_embedding,
    think_texts_by_resolution,
)

torch.set_num_threads(1)
CACHE = cache_dir()
ACT, THINK, ABSTAIN = tensor_pb2.DECISION_ACT, tensor_pb2.DECISION_THINK, tensor_pb2.DECISION_ABSTAIN


@pytest.fixture(scope="module")
def world():
    backbone = SyntheticBackbone()
    path_a = cached_synthetic_bundle(CACHE, backbone, seed=0)
    path_b = cached_synthetic_bundle(CACHE, backbone, seed=1)
    bundle = CalibrationBundle.load(path_a)
    cases = embeddings_by_decision(bundle, backbone)
    assert sorted(cases) == [0, 1, 2], "the synthetic bundle must make all three decisions"
    think_vis = cases[1][0]
    texts = think_texts_by_resolution(bundle, think_vis, backbone)
    assert sorted(texts) == [0, 2]
    backbone.thoughts["think and act"] = ("think and act. Objects: a. Target: a. Plan: 1. act.", texts[0])
    backbone.thoughts["think and abstain"] = (
        "think and abstain. Objects: b. Target: b. Plan: 1. stop.",
        texts[2],
    )
    return {
        "backbone": backbone,
        "bundle": bundle,
        "path_a": path_a,
        "path_b": path_b,
        "cases": cases,
        "texts": texts,
    }


@pytest.fixture
def services(world):
    embedding = start_synthetic_embedding(world["backbone"])
    scoring = build_scoring_server(ScoringServiceConfig(bundle=str(world["path_a"])))
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(world["path_a"]),
            bundle_root=str(world["path_a"].parent),
            scoring_target=f"127.0.0.1:{scoring.port}",
            embedding_target=embedding.target,
            settings=RouterSettings(score_timeout_s=2.0, think_timeout_s=1.0),
            server=ServerConfig(),
        )
    )
    channel = grpc.insecure_channel(f"127.0.0.1:{router.port}")
    yield {
        "embedding": embedding,
        "scoring": scoring,
        "router": router,
        "stub": router_pb2_grpc.RouterStub(channel),
    }
    channel.close()
    router.stop()
    scoring.stop()
    embedding.stop()


def _route(stub, world, case: int, instruction: str = "pick the bowl", episode_id: str | None = None):
    z_vis, z_text = world["cases"][case]
    obs = observation_dict_to_proto(world["backbone"].observation(instruction))
    request = router_pb2.RouteRequest(
        episode_id=episode_id or uuid.uuid4().hex,
        observation=obs,
        z_vis=to_proto(z_vis.reshape(1, -1)),
        z_text=to_proto(z_text.reshape(1, -1)),
    )
    return stub.Route(request, timeout=10)


def test_classify_matches_the_bundle(services, world):
    stub = services["stub"]
    u = np.array([[0.5], [3.0], [9.0]], np.float32)
    response = stub.Classify(router_pb2.ClassifyRequest(score_vector=to_proto(u)), timeout=5)
    probabilities = from_proto(response.probabilities, "p", dtype="float32", shape=(3, 3))
    np.testing.assert_allclose(probabilities, world["bundle"].classify(u), rtol=1e-6)
    assert list(response.decisions) == [int(d) + 1 for d in np.argmax(probabilities, axis=1)]
    for bad, word in (
        (np.ones((2, 2), np.float32), "score_vector"),
        (np.full((1, 1), np.nan, np.float32), "NaN"),
    ):
        with pytest.raises(grpc.RpcError) as err:
            stub.Classify(router_pb2.ClassifyRequest(score_vector=to_proto(bad)), timeout=5)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and word in err.value.details()


def test_route_act_and_abstain_without_think(services, world):
    stub, controls = services["stub"], services["embedding"].controls
    act = _route(stub, world, 0)
    assert (act.decision, act.initial_decision) == (ACT, ACT)
    assert not act.think.ran and "Act" in act.reason
    assert act.bundle_id == world["bundle"].bundle_id
    assert list(act.score_vector_names) == ["gmm_fused"] and len(act.score_vector) == 1
    assert len(act.detector_scores) == 4 and len(act.probabilities) == 3
    assert act.timings.score_seconds > 0 and act.timings.total_seconds >= act.timings.score_seconds
    abstain = _route(stub, world, 2)
    assert (abstain.decision, abstain.initial_decision) == (ABSTAIN, ABSTAIN)
    assert not abstain.think.ran
    assert controls.calls.get("Think", 0) == 0


def test_think_resolves_to_act(services, world):
    stub, controls = services["stub"], services["embedding"].controls
    response = _route(stub, world, 1, instruction="think and act")
    assert (response.initial_decision, response.decision) == (THINK, ACT)
    trace = response.think
    assert trace.ran and trace.parsed and trace.decision_after == ACT
    assert trace.enriched_instruction.startswith("think and act. Objects:")
    z_think = from_proto(trace.z_text_think, "z", dtype="float32", shape=(1, None))
    np.testing.assert_array_equal(z_think[0], world["texts"][0])
    expected = resolve_think(world["bundle"], world["cases"][1][0], world["texts"][0])
    np.testing.assert_allclose(trace.probabilities_after, expected.probabilities, rtol=1e-6)
    np.testing.assert_allclose(trace.score_vector_after, expected.score_vector, rtol=1e-6)
    assert list(trace.score_vector_after_names) == ["gmm_fused"]
    assert int(np.argmax(trace.probabilities_before)) == 1
    assert controls.calls["Think"] == 1
    assert response.timings.think_seconds > 0


def test_think_resolves_to_abstain(services, world):
    stub = services["stub"]
    response = _route(stub, world, 1, instruction="think and abstain")
    assert (response.initial_decision, response.decision) == (THINK, ABSTAIN)
    assert response.think.ran and response.think.parsed and response.think.decision_after == ABSTAIN
    assert "Think resolved to Abstain" in response.reason
    unparsed = _route(stub, world, 1, instruction="an instruction Think cannot parse")
    assert (unparsed.initial_decision, unparsed.decision) == (THINK, ABSTAIN)
    assert unparsed.think.ran and not unparsed.think.parsed and unparsed.think.raw_text == "I am not sure."
    assert "not usable" in unparsed.reason


def test_think_runs_at_most_once_per_episode(services, world):
    stub, controls = services["stub"], services["embedding"].controls
    episode_id = uuid.uuid4().hex
    first = _route(stub, world, 1, instruction="think and act", episode_id=episode_id)
    assert first.think.ran
    with pytest.raises(grpc.RpcError) as err:
        _route(stub, world, 1, instruction="think and act", episode_id=episode_id)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "at most once" in err.value.details()
    assert controls.calls["Think"] == 1


def test_failures_abstain_with_the_reason(services, world):
    stub, embedding = services["stub"], services["embedding"]
    # Think hangs past the router's think deadline (1 s).
    embedding.controls.release.clear()
    hung = _route(stub, world, 1, instruction="think and act")
    embedding.controls.release.set()
    assert (hung.initial_decision, hung.decision) == (THINK, ABSTAIN)
    assert "think deadline" in hung.reason
    # Think answers an error.
    embedding.controls.fail_code = grpc.StatusCode.INTERNAL
    failed = _route(stub, world, 1, instruction="think and act")
    embedding.controls.fail_code = None
    assert failed.decision == ABSTAIN and "think failed" in failed.reason
    # The router's bundle differs from the scoring service's: no evidence.
    services["router"].servicer.router.holder.reload(world["path_b"].name)
    mismatch = _route(stub, world, 0)
    assert mismatch.decision == ABSTAIN and "bundle" in mismatch.reason
    assert mismatch.initial_decision == tensor_pb2.DECISION_UNSPECIFIED
    info = stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5)
    assert info.bundle_id == CalibrationBundle.load(world["path_b"]).bundle_id
    stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=world["path_a"].name), timeout=30)
    assert _route(stub, world, 0).decision == ACT
    # Scoring goes away: Abstain, never Act.
    services["scoring"].stop()
    gone = _route(stub, world, 0)
    assert gone.decision == ABSTAIN and "scoring unavailable" in gone.reason
    assert gone.initial_decision == tensor_pb2.DECISION_UNSPECIFIED


def test_bad_route_requests(services, world):
    stub = services["stub"]
    z_vis, z_text = world["cases"][0]
    obs = observation_dict_to_proto(world["backbone"].observation("x"))
    good = {
        "episode_id": "e1",
        "observation": obs,
        "z_vis": to_proto(z_vis[None]),
        "z_text": to_proto(z_text[None]),
    }
    cases = {
        "episode_id": {**good, "episode_id": ""},
        "z_vis": {**good, "z_vis": to_proto(np.ones((1, 3), np.float32))},
        "z_text": {**good, "z_text": to_proto(np.ones((2, z_text.size), np.float32))},
    }
    for field, kwargs in cases.items():
        with pytest.raises(grpc.RpcError) as err:
            stub.Route(router_pb2.RouteRequest(**kwargs), timeout=5)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, field
        assert err.value.details().startswith(field), err.value.details()
    assert _route(stub, world, 0).decision == ACT


def test_two_phase_route_asks_for_the_observation_only_when_it_thinks(services, world):
    stub, controls = services["stub"], services["embedding"].controls

    def phase_one(case: int, episode_id: str):
        z_vis, z_text = world["cases"][case]
        request = router_pb2.RouteRequest(
            episode_id=episode_id,
            z_vis=to_proto(z_vis.reshape(1, -1)),
            z_text=to_proto(z_text.reshape(1, -1)),
        )
        return stub.Route(request, timeout=10)

    act = phase_one(0, "two-phase-act")
    assert act.decision == ACT and not act.observation_needed
    thinking = phase_one(1, "two-phase-think")
    assert (thinking.decision, thinking.initial_decision) == (THINK, THINK) and thinking.observation_needed
    assert not thinking.think.ran and controls.calls.get("Think", 0) == 0
    obs = observation_dict_to_proto(world["backbone"].observation("think and act"))
    resolved = stub.ContinueRoute(
        router_pb2.ContinueRouteRequest(episode_id="two-phase-think", observation=obs), timeout=10
    )
    assert (resolved.initial_decision, resolved.decision) == (THINK, ACT) and not resolved.observation_needed
    assert resolved.think.ran and resolved.think.decision_after == ACT and controls.calls["Think"] == 1
    assert list(resolved.score_vector) == list(thinking.score_vector)
    for episode_id in (
        "two-phase-think",
        "two-phase-act",
        "never-routed",
    ):  # Think at most once, and only if asked
        with pytest.raises(grpc.RpcError) as err:
            stub.ContinueRoute(
                router_pb2.ContinueRouteRequest(episode_id=episode_id, observation=obs), timeout=10
            )
        assert (
            err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            and "no Think is waiting" in err.value.details()
        )
    with pytest.raises(grpc.RpcError) as err:
        stub.ContinueRoute(router_pb2.ContinueRouteRequest(episode_id="x"), timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and err.value.details().startswith(
        "observation"
    )
    assert controls.calls["Think"] == 1


def test_in_process_scoring_decides_alike_without_the_scoring_service(services, world):
    """score_in_process: the same decisions and scores as through the scoring service, with no scoring service
    at all; the router exports the score metrics; a reload changes what it scores with; a scoring failure
    abstains."""
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(world["path_a"]),
            bundle_root=str(world["path_a"].parent),
            score_in_process=True,
            scoring_target="",
            embedding_target=services["embedding"].target,
            settings=RouterSettings(think_timeout_s=1.0),
            server=ServerConfig(metrics_port=0),
        )
    )
    channel = grpc.insecure_channel(f"127.0.0.1:{router.port}")
    try:
        local = router_pb2_grpc.RouterStub(channel)
        for case, instruction in ((0, "pick the bowl"), (2, "pick the bowl"), (1, "think and act")):
            remote, mine = (
                _route(services["stub"], world, case, instruction),
                _route(local, world, case, instruction),
            )
            assert (mine.initial_decision, mine.decision) == (remote.initial_decision, remote.decision)
            assert list(mine.score_vector) == list(remote.score_vector)
            assert (
                list(mine.detector_scores) == list(remote.detector_scores)
                and mine.bundle_id == remote.bundle_id
            )
        text = metrics_text(router.handle.metrics_port)
        assert 'att_detector_score_count{detector="gmm_fused"} 3.0' in text
        assert "att_scored_embeddings_total 3.0" in text

        reloaded = local.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=world["path_b"].name), timeout=30)
        after = _route(local, world, 0)
        assert after.bundle_id == reloaded.bundle_id == CalibrationBundle.load(world["path_b"]).bundle_id
        assert after.failure == ""  # the scores and the MLP come from one bundle: no mismatch is possible

        def broken(z_vis, z_text):
            raise RuntimeError("bundle arrays gone")

        router.servicer.router.scoring.scorer.score = broken
        failed = _route(local, world, 0)
        assert failed.decision == ABSTAIN and failed.failure == "scoring failed"
        assert (
            "in-process scoring" in failed.reason
            and failed.initial_decision == tensor_pb2.DECISION_UNSPECIFIED
        )
    finally:
        channel.close()
        router.stop()
