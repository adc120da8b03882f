"""The Embedding gRPC service on loopback port 0 with the tiny SmolVLA: answers, and every bad request."""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

import grpc
import numpy as np
import pytest
from backbone_fixtures import make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401

from att_wire.frames import FrameEncoding
from att_wire.observation import observation_to_proto
from att_wire.pb import embedding_pb2, embedding_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto, to_proto
from backbone import BackboneConfig
from detector import fuse
from services.common.server import ServerConfig
from services.embedding.core import EmbeddingLimits
from services.embedding.server import EmbeddingServiceConfig, build_embedding_server

MAX_MESSAGE = 256 * 1024


@pytest.fixture(scope="module")
def server(tiny_backbone, tiny_checkpoint):
    config = EmbeddingServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_checkpoint), think_max_new_tokens=8),
        limits=EmbeddingLimits(max_batch=4, max_instruction_chars=200, max_new_tokens=32),
        server=ServerConfig(port=0, max_message_bytes=MAX_MESSAGE, max_workers=2),
    )
    built = build_embedding_server(config, backbone=tiny_backbone)
    yield built
    built.stop()


@pytest.fixture(scope="module")
def stub(server):
    channel = grpc.insecure_channel(
        f"127.0.0.1:{server.port}", options=[("grpc.max_send_message_length", 4 * MAX_MESSAGE)]
    )
    yield embedding_pb2_grpc.EmbeddingStub(channel)
    channel.close()


def _proto(obs, **kwargs):
    return observation_to_proto(obs.images, obs.state, obs.instruction, **kwargs)


def _still_serving(stub):
    response = stub.Embed(embedding_pb2.EmbedRequest(observations=[_proto(make_observation(99))]), timeout=60)
    assert from_proto(response.z_vis, "z_vis").shape == (1, 32)


def test_embed_matches_the_backbone(stub, tiny_backbone):
    obs = [make_observation(1), make_observation(2, instruction="open the drawer")]
    response = stub.Embed(embedding_pb2.EmbedRequest(observations=[_proto(o) for o in obs]), timeout=60)
    z_vis = from_proto(response.z_vis, "z_vis", dtype="float32", shape=(2, 32))
    z_text = from_proto(response.z_text, "z_text", dtype="float32", shape=(2, 64))
    z_fused = from_proto(response.z_fused, "z_fused", dtype="float32", shape=(2, 96))
    want_vis, want_text = tiny_backbone.embed(obs)
    np.testing.assert_allclose(z_vis, want_vis, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z_text, want_text, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z_fused, fuse(want_vis, want_text), rtol=1e-5, atol=1e-6)
    assert response.backbone_id == tiny_backbone.info.backbone_id


def test_embed_accepts_jpeg_images(stub):
    obs = make_observation(3)
    response = stub.Embed(
        embedding_pb2.EmbedRequest(observations=[_proto(obs, encoding=FrameEncoding("jpeg", 90))]), timeout=60
    )
    assert from_proto(response.z_vis, "z_vis").shape == (1, 32)


def test_embed_text_and_info(stub, tiny_backbone):
    response = stub.EmbedText(
        embedding_pb2.EmbedTextRequest(texts=["open the drawer", "push the plate"]), timeout=60
    )
    z = from_proto(response.z_text, "z_text", dtype="float32", shape=(2, 64))
    np.testing.assert_allclose(z, tiny_backbone.embed_text(["open the drawer", "push the plate"]), rtol=1e-5)
    info = stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=10)
    assert (info.backbone_id, info.vision_dim, info.text_dim) == (tiny_backbone.info.backbone_id, 32, 64)
    assert list(info.cameras) == ["image", "wrist_image"] and (info.image_height, info.image_width) == (
        64,
        64,
    )
    assert (info.state_dim, info.action_dim) == (8, 7)


def test_think_reports_unparsed_random_generation(stub):
    response = stub.Think(
        embedding_pb2.ThinkRequest(observation=_proto(make_observation(4)), max_new_tokens=6), timeout=60
    )
    assert not response.parsed and response.parse_error
    assert response.enriched_instruction == "" and not response.HasField("z_text")


def test_think_parsed_carries_the_enriched_text_embedding(stub, tiny_backbone, monkeypatch):
    text = "Objects: [black, bowl]\nTarget: black bowl\nSteps: grasp the bowl; lift it"
    monkeypatch.setattr(tiny_backbone, "_generate_think", lambda obs, prompt, cap: text)
    response = stub.Think(
        embedding_pb2.ThinkRequest(observation=_proto(make_observation(5, "lift the bowl"))), timeout=60
    )
    assert response.parsed and list(response.steps) == ["grasp the bowl", "lift it"]
    assert (
        response.enriched_instruction
        == "lift the bowl. Objects: [black, bowl]. Target: black bowl. Plan: grasp the bowl; lift it."
    )
    z = from_proto(response.z_text, "z_text", dtype="float32", shape=(1, 64))
    np.testing.assert_allclose(z, tiny_backbone.embed_text([response.enriched_instruction]), rtol=1e-5)


def _bad_observations():
    good = make_observation(6)
    cases = {}
    msg = _proto(good)
    del msg.images["wrist_image"]
    cases["missing camera"] = (msg, "observations[0].images")
    msg = _proto(good)
    to_proto(np.zeros((64, 64, 3), np.uint8), out=msg.images["extra"].raw)
    cases["extra camera"] = (msg, "observations[0].images")
    msg = _proto(good)
    to_proto(np.zeros((32, 64, 3), np.uint8), out=msg.images["image"].raw)
    cases["wrong shape"] = (msg, "observations[0].images['image'].raw")
    msg = _proto(good)
    to_proto(np.zeros((64, 64, 3), np.float32), out=msg.images["wrist_image"].raw)
    cases["wrong dtype"] = (msg, "observations[0].images['wrist_image'].raw")
    msg = _proto(good)
    msg.images["image"].raw.data = msg.images["image"].raw.data[:-5]
    cases["byte count"] = (msg, "observations[0].images['image'].raw")
    msg = _proto(good)
    msg.images["image"].jpeg = b"\xff\xd8 not a jpeg"
    cases["bad jpeg"] = (msg, "observations[0].images['image'].jpeg")
    msg = _proto(good)
    state = good.state.copy()
    state[2] = np.nan
    to_proto(state, out=msg.state)
    cases["nan state"] = (msg, "observations[0].state")
    msg = _proto(good)
    to_proto(np.zeros(5, np.float32), out=msg.state)
    cases["state dim"] = (msg, "observations[0].state")
    msg = _proto(good)
    msg.instruction = "   "
    cases["empty instruction"] = (msg, "observations[0].instruction")
    msg = _proto(good)
    msg.instruction = "x" * 201
    cases["oversized instruction"] = (msg, "observations[0].instruction")
    return cases


@pytest.mark.parametrize("case", list(_bad_observations()))
def test_bad_observation_is_invalid_argument_naming_the_field(stub, case):
    msg, field = _bad_observations()[case]
    with pytest.raises(grpc.RpcError) as err:
        stub.Embed(embedding_pb2.EmbedRequest(observations=[msg]), timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith(field), err.value.details()
    # The same observation in Think is named without the batch index.
    with pytest.raises(grpc.RpcError) as err:
        stub.Think(embedding_pb2.ThinkRequest(observation=msg), timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith(field.replace("observations[0]", "observation")), (
        err.value.details()
    )
    _still_serving(stub)


def test_other_bad_requests(stub):
    good = _proto(make_observation(7))
    cases = [
        (stub.Embed, embedding_pb2.EmbedRequest(), grpc.StatusCode.INVALID_ARGUMENT, "observations"),
        (
            stub.Embed,
            embedding_pb2.EmbedRequest(observations=[good] * 5),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "observations",
        ),
        (
            stub.Embed,
            embedding_pb2.EmbedRequest(observations=[good, good], episode_ids=["a"]),
            grpc.StatusCode.INVALID_ARGUMENT,
            "episode_ids",
        ),
        (stub.EmbedText, embedding_pb2.EmbedTextRequest(), grpc.StatusCode.INVALID_ARGUMENT, "texts"),
        (
            stub.EmbedText,
            embedding_pb2.EmbedTextRequest(texts=["ok", " "]),
            grpc.StatusCode.INVALID_ARGUMENT,
            "texts[1]",
        ),
        (
            stub.EmbedText,
            embedding_pb2.EmbedTextRequest(texts=["y" * 5000]),
            grpc.StatusCode.INVALID_ARGUMENT,
            "texts[0]",
        ),
        (
            stub.EmbedText,
            embedding_pb2.EmbedTextRequest(texts=["a"] * 5),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "texts",
        ),
        (stub.Think, embedding_pb2.ThinkRequest(), grpc.StatusCode.INVALID_ARGUMENT, "observation"),
        (
            stub.Think,
            embedding_pb2.ThinkRequest(observation=good, max_new_tokens=33),
            grpc.StatusCode.INVALID_ARGUMENT,
            "max_new_tokens",
        ),
        (
            stub.Think,
            embedding_pb2.ThinkRequest(observation=good, max_new_tokens=-1),
            grpc.StatusCode.INVALID_ARGUMENT,
            "max_new_tokens",
        ),
    ]
    for method, request, code, field in cases:
        with pytest.raises(grpc.RpcError) as err:
            method(request, timeout=30)
        assert err.value.code() == code, (field, err.value.details())
        assert err.value.details().startswith(f"{field}:"), err.value.details()
    _still_serving(stub)


def test_message_over_the_size_limit_is_resource_exhausted(stub):
    big = make_observation(8, size=64)
    msg = _proto(big)
    to_proto(np.zeros((512, 512, 3), np.uint8), out=msg.images["image"].raw)  # 768 KiB > 256 KiB limit
    with pytest.raises(grpc.RpcError) as err:
        stub.Embed(embedding_pb2.EmbedRequest(observations=[msg]), timeout=30)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    _still_serving(stub)
