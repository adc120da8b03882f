"""att_wire.client's clients, each against its service: the synthetic chain (real scoring, router and gateway
servers, synthetic embedding and policy peers) on loopback port 0; and a peer double that fails each method's
first call with UNAVAILABLE, to see which calls the channel retries."""

from __future__ import annotations

import collections
import contextlib
from concurrent import futures

import grpc
import numpy as np
import pytest

from att_wire.client import (
    EmbeddingClient,
    GatewayClient,
    PolicyClient,
    RouterClient,
    ScoringClient,
)
from att_wire.pb import embedding_pb2, gateway_pb2, policy_pb2, router_pb2, scoring_pb2
from att_wire.services import IDEMPOTENT
from att_wire.tensors import TensorError
from detector import CalibrationBundle
from services.common.config import cache_dir
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
    think_texts_by_resolution,
)

ENRICHED = "think and act. Objects: red bowl. Target: red bowl. Plan: 1. grasp 2. place."


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    backbone = SyntheticBackbone()
    path = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    bundle = CalibrationBundle.load(path)
    cases = embeddings_by_decision(bundle, backbone)
    texts = think_texts_by_resolution(bundle, cases[1][0], backbone)
    backbone.embeddings.update({"act task": cases[0], "think and act": cases[1]})
    backbone.thoughts["think and act"] = (ENRICHED, texts[0])
    chain = start_chain(backbone, path, episode_store=tmp_path_factory.mktemp("episodes"))
    yield {"chain": chain, "backbone": backbone, "bundle": bundle, "path": path, "cases": cases}
    chain.stop()


def _rpc_error(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value


def test_scoring_client_scores_and_tells_its_bundle(chain):
    bundle, cases = chain["bundle"], chain["cases"]
    with ScoringClient(f"127.0.0.1:{chain['chain'].scoring.port}", timeout_s=10) as client:
        info = client.bundle_info()
        assert (info.bundle_id, info.backbone_id) == (bundle.bundle_id, chain["backbone"].backbone_id)
        assert (info.vision_dim, info.text_dim) == (16, 12) and info.manifest["bundle_id"] == bundle.bundle_id
        z_vis = np.stack([cases[d][0] for d in (0, 1, 2)])
        z_text = np.stack([cases[d][1] for d in (0, 1, 2)])
        scores = client.score(z_vis, z_text)
        assert scores.bundle_id == bundle.bundle_id
        assert scores.detector_scores.shape == (3, len(scores.detector_names)) == (3, 4)
        assert scores.score_vector.shape == (3, len(scores.score_vector_names))
        np.testing.assert_allclose(scores.score_vector, bundle.score_vector(z_vis, z_text), rtol=1e-6)
        err = _rpc_error(lambda: client.score(z_vis, z_text[:, :3]))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("z_text")
        assert client.reload_bundle(chain["path"].name).bundle_id == bundle.bundle_id
        err = _rpc_error(lambda: client.reload_bundle(str(chain["path"])))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("name")


def test_router_client_classifies_routes_and_continues_a_think(chain):
    bundle, cases, backbone = chain["bundle"], chain["cases"], chain["backbone"]
    with RouterClient(f"127.0.0.1:{chain['chain'].router.port}", timeout_s=10) as client:
        assert client.bundle_info().bundle_id == bundle.bundle_id
        u = np.array([[0.5], [3.0], [9.0]], np.float32)
        probabilities, decisions = client.classify(u)
        np.testing.assert_allclose(probabilities, bundle.classify(u), rtol=1e-6)
        names = ("act", "think", "abstain")
        assert decisions == tuple(names[i] for i in np.argmax(probabilities, axis=1))
        err = _rpc_error(lambda: client.classify(np.full((1, 1), np.nan)))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("score_vector")

        act = client.route("wire-act", *cases[0])
        assert (act.decision, act.initial_decision, act.failure) == ("act", "act", "")
        assert act.think is None and not act.observation_needed and act.bundle_id == bundle.bundle_id
        thinking = client.route("wire-think", *cases[1])
        assert (thinking.decision, thinking.observation_needed) == ("think", True)
        resolved = client.continue_route("wire-think", backbone.observation("think and act"))
        assert (resolved.initial_decision, resolved.decision) == ("think", "act")
        assert resolved.think is not None and resolved.think["enriched_instruction"] == ENRICHED
        assert resolved.think["z_text_think"].shape == (1, 12)
        err = _rpc_error(lambda: client.continue_route("wire-think", backbone.observation("think and act")))
        assert err.code() == grpc.StatusCode.FAILED_PRECONDITION
        two = np.stack([cases[0][0]] * 2)
        err = _rpc_error(lambda: client.route("wire-two", two, np.stack([cases[0][1]] * 2)))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("z_vis")
        assert client.reload_bundle(chain["path"].name).bundle_id == bundle.bundle_id
        err = _rpc_error(lambda: client.reload_bundle(str(chain["path"])))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("name")


def test_embedding_and_policy_clients(chain):
    backbone = chain["backbone"]
    obs = backbone.observation("think and act")
    with EmbeddingClient(chain["chain"].embedding.target, timeout_s=10) as embedding:
        assert embedding.backbone_info()["cameras"] == backbone.cameras
        z_vis, z_text = embedding.embed([obs, backbone.observation("act task")])
        assert z_vis.shape == (2, 16) and z_text.shape == (2, 12)
        np.testing.assert_allclose(z_vis[0], chain["cases"][1][0])
        assert embedding.embed_text(["a", "b", "c"]).shape == (3, 12)
        thought = embedding.think(obs)
        assert thought["parsed"] and thought["enriched_instruction"] == ENRICHED
        assert thought["z_text"].shape == (1, 12)
        err = _rpc_error(lambda: embedding.embed([{**obs, "state": np.zeros(3, np.float32)}]))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "state" in err.details()
    with PolicyClient(chain["chain"].policy.target, timeout_s=10) as policy:
        assert policy.backbone_info()["action_dim"] == backbone.action_dim
        policy.reset("wire-policy")
        chunk = policy.predict_chunk("wire-policy", obs)
        assert chunk.dtype == np.float32 and chunk.shape == (backbone.chunk_length, backbone.action_dim)


def test_gateway_client_runs_an_episode(chain):
    backbone = chain["backbone"]
    with GatewayClient(chain["chain"].target, timeout_s=10) as client:
        info = client.backbone_info()
        assert (info["image_height"], info["image_width"]) == backbone.image_shape
        start = client.start_episode(backbone.observation("act task"), tags={"suite": "wire"})
        assert start.acts and start.first_chunk is not None and start.first_chunk.shape == (10, 7)
        assert client.step(start.episode_id, backbone.observation("act task", seed=1)).shape == (10, 7)
        end = client.end_episode(start.episode_id, True)
        assert end.recorded and end.steps == 1


def test_idempotent_methods_exist_in_the_protos():
    modules = {
        "att.v1.Gateway": gateway_pb2,
        "att.v1.Embedding": embedding_pb2,
        "att.v1.Scoring": scoring_pb2,
        "att.v1.Router": router_pb2,
        "att.v1.Policy": policy_pb2,
    }
    for service, method in IDEMPOTENT:
        descriptor = modules[service].DESCRIPTOR.services_by_name[service.rsplit(".", 1)[1]]
        assert method in descriptor.methods_by_name, (service, method)


class _FirstCallUnavailable(grpc.GenericRpcHandler):
    """Any att.v1 method: its first call fails with UNAVAILABLE, later ones answer an empty message."""

    def __init__(self) -> None:
        self.calls: collections.Counter[str] = collections.Counter()

    def service(self, handler_call_details):
        method = handler_call_details.method

        def answer(request: bytes, context: grpc.ServicerContext) -> bytes:
            self.calls[method] += 1
            if self.calls[method] == 1:
                context.abort(grpc.StatusCode.UNAVAILABLE, "first call fails")
            return b""

        return grpc.unary_unary_rpc_method_handler(answer)


@pytest.fixture
def flaky_peer():
    handler = _FirstCallUnavailable()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2), handlers=[handler])
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield handler, f"127.0.0.1:{port}"
    server.stop(None)


OBS = {"images": {"image": np.zeros((2, 2, 3), np.uint8)}, "state": np.zeros(2), "instruction": "x"}
Z = np.zeros((1, 2), np.float32)
# Per client: the calls the channel retries, and those it must not.
RETRY_CASES = {
    GatewayClient: (
        [("GetBackboneInfo", lambda c: c.backbone_info())],
        [
            ("StartEpisode", lambda c: c.start_episode(OBS)),
            ("Step", lambda c: c.step("e", OBS)),
            ("EndEpisode", lambda c: c.end_episode("e", True)),
        ],
    ),
    PolicyClient: (
        [("Reset", lambda c: c.reset("e")), ("GetBackboneInfo", lambda c: c.backbone_info())],
        [("PredictChunk", lambda c: c.predict_chunk("e", OBS))],
    ),
    EmbeddingClient: (
        [
            ("Embed", lambda c: c.embed([OBS])),
            ("EmbedText", lambda c: c.embed_text(["x"])),
            ("GetBackboneInfo", lambda c: c.backbone_info()),
        ],
        [("Think", lambda c: c.think(OBS))],
    ),
    ScoringClient: (
        [("Score", lambda c: c.score(Z, Z)), ("GetBundleInfo", lambda c: c.bundle_info())],
        [("ReloadBundle", lambda c: c.reload_bundle("b"))],
    ),
    RouterClient: (
        [("Classify", lambda c: c.classify(Z)), ("GetBundleInfo", lambda c: c.bundle_info())],
        [
            ("Route", lambda c: c.route("e", Z, Z)),
            ("ContinueRoute", lambda c: c.continue_route("e", OBS)),
            ("ReloadBundle", lambda c: c.reload_bundle("b")),
        ],
    ),
}


@pytest.mark.parametrize("client_class", list(RETRY_CASES), ids=lambda c: c.__name__)
def test_clients_retry_unavailable_for_idempotent_methods_only(flaky_peer, client_class):
    handler, target = flaky_peer
    service = f"att.v1.{client_class.__name__.removesuffix('Client')}"
    retried, once = RETRY_CASES[client_class]
    assert {(service, m) for m, _ in retried} == {(s, m) for s, m in IDEMPOTENT if s == service}
    with client_class(target, timeout_s=10) as client:
        for method, call in retried:
            with contextlib.suppress(TensorError):  # the double's empty answer lacks the tensors
                call(client)
            assert handler.calls[f"/{service}/{method}"] == 2, method  # gRPC retried the UNAVAILABLE
        for method, call in once:
            assert _rpc_error(lambda call=call: call(client)).code() == grpc.StatusCode.UNAVAILABLE
            assert handler.calls[f"/{service}/{method}"] == 1, method
