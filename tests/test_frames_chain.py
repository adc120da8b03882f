# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
"""Frames through the real servers on loopback: the gateway forwards the client's bytes without decoding them,
each service counts them, and every bad frame is refused with INVALID_ARGUMENT naming its camera (at the
gateway, and at the embedding and policy services directly)."""

from __future__ import annotations

import tracemalloc

import grpc
import numpy as np
import pytest
from backbone_fixtures import tiny_backbone, tiny_checkpoint  # noqa: F401
from frame_cases import bad_frames, noisy_frame, refused_field
from metrics_page import metrics_text

from att_wire.frames import EncoderInput, FrameEncoding, encoder_inputs_from_proto
from att_wire.observation import observation_to_proto
from att_wire.pb import (
    embedding_pb2,
    embedding_pb2_grpc,
    gateway_pb2,
    gateway_pb2_grpc,
    policy_pb2,
    policy_pb2_grpc,
    tensor_pb2,
)
from att_wire.tensors import to_proto
from backbone import BackboneConfig
from detector import fuse
from services.common.config import cache_dir
from services.common.server import ServerConfig, build_server
from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import build_gateway_server
from services.gateway.settings import GatewaySettings
from services.router.server import RouterServiceConfig, build_router_server
from services.scoring.server import ScoringServiceConfig, build_scoring_server
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_synthetic_embedding,
    start_synthetic_policy,
)

CAMERAS = ("image", "wrist_image")
# Frames of 32x32 may come resized at the client to 16x16, what the synthetic encoder takes.
BACKBONE = SyntheticBackbone(camera_inputs=tuple(EncoderInput(c, 16, 16, "center") for c in CAMERAS))
ENCODINGS = [FrameEncoding("raw"), FrameEncoding("jpeg"), FrameEncoding("png")]


def sample(metrics: str, name: str, **labels: str) -> float:
    """The value of one series in a Prometheus text page (0 when absent)."""
    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    for line in metrics.splitlines():
        if line.startswith(name + "{"):
            series, value = line.rsplit(" ", 1)
            got = ",".join(sorted(series[len(name) + 1 : -1].split(",")))
            if got == want:
                return float(value)
    return 0.0


class RecordingEmbedding(embedding_pb2_grpc.EmbeddingServicer):
    """An embedding peer that keeps the observation bytes it got and answers from the instruction alone."""

    def __init__(self) -> None:
        self.received: list[bytes] = []

    def Embed(self, request, context):
        self.received.append(request.observations[0].SerializeToString())
        z_vis, z_text = (z[None, :] for z in BACKBONE.embedding_of(request.observations[0].instruction))
        return embedding_pb2.EmbedResponse(
            z_vis=to_proto(z_vis),
            z_text=to_proto(z_text),
            z_fused=to_proto(fuse(z_vis, z_text)),
            backbone_id=BACKBONE.backbone_id,
        )

    def GetBackboneInfo(self, request, context):
        return BACKBONE.info()


class RecordingPolicy(policy_pb2_grpc.PolicyServicer):
    def __init__(self) -> None:
        self.received: list[bytes] = []

    def PredictChunk(self, request, context):
        self.received.append(request.observation.SerializeToString())
        return policy_pb2.PredictChunkResponse(
            actions=to_proto(np.zeros((BACKBONE.chunk_length, BACKBONE.action_dim), np.float32))
        )

    def Reset(self, request, context):
        return policy_pb2.ResetResponse()

    def GetBackboneInfo(self, request, context):
        return BACKBONE.info()


@pytest.fixture(scope="module")
def act_task():
    """An instruction whose synthetic embeddings the bundle Acts on (so StartEpisode runs the policy too)."""
    from detector import CalibrationBundle

    path = cached_synthetic_bundle(cache_dir(), BACKBONE, seed=0)
    BACKBONE.embeddings["act task"] = embeddings_by_decision(CalibrationBundle.load(path), BACKBONE)[0]
    return path


def _gateway(bundle_path, embedding_target: str, policy_target: str):
    scoring = build_scoring_server(ScoringServiceConfig(bundle=str(bundle_path)))
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(bundle_path),
            scoring_target=f"127.0.0.1:{scoring.port}",
            embedding_target=embedding_target,
        )
    )
    gateway = build_gateway_server(
        GatewayServiceConfig(
            embedding_target=embedding_target,
            router_target=f"127.0.0.1:{router.port}",
            policy_target=policy_target,
            scoring_target=f"127.0.0.1:{scoring.port}",
            settings=GatewaySettings(embed_timeout_s=2.0, route_timeout_s=3.0, policy_timeout_s=2.0),
            startup_timeout_s=30.0,
            server=ServerConfig(metrics_port=0, max_message_bytes=4 * 1024 * 1024),
        )
    )
    return gateway, (gateway, router, scoring)


def _observation(frame_size: int, encoding: FrameEncoding, seed: int = 0) -> tensor_pb2.Observation:
    rng = np.random.default_rng(seed)
    images = {c: noisy_frame(frame_size, frame_size, seed + i) for i, c in enumerate(CAMERAS)}
    state = rng.normal(size=BACKBONE.state_dim).astype(np.float32)
    return observation_to_proto(images, state, "act task", encoding=encoding)


@pytest.fixture(scope="module")
def recording_stack(act_task):
    embedding, policy = RecordingEmbedding(), RecordingPolicy()
    servers = []
    for servicer, add, name in (
        (embedding, embedding_pb2_grpc.add_EmbeddingServicer_to_server, "att.v1.Embedding"),
        (policy, policy_pb2_grpc.add_PolicyServicer_to_server, "att.v1.Policy"),
    ):
        _server, port, handle = build_server(ServerConfig(), lambda s, a=add, v=servicer: a(v, s), [name])
        handle.mark_serving()
        servers.append((port, handle))
    gateway, stops = _gateway(act_task, f"127.0.0.1:{servers[0][0]}", f"127.0.0.1:{servers[1][0]}")
    with grpc.insecure_channel(f"127.0.0.1:{gateway.port}") as channel:
        yield gateway_pb2_grpc.GatewayStub(channel), gateway, embedding, policy
    for server in stops:
        server.stop()
    for _port, handle in servers:
        handle.stop(None)


@pytest.mark.parametrize("encoding", ENCODINGS, ids=lambda e: e.label())
@pytest.mark.parametrize("frame_size", [32, 16], ids=["camera size", "resized at the client"])
def test_gateway_forwards_the_client_bytes_without_decoding(
    recording_stack, monkeypatch, encoding, frame_size
):
    stub, gateway, embedding, policy = recording_stack
    import PIL.Image

    def no_decode(*args, **kwargs):
        raise AssertionError("the gateway decoded a frame")

    monkeypatch.setattr(PIL.Image, "open", no_decode)  # the fake peers decode nothing either
    before = metrics_text(gateway.handle.metrics_port)
    sent = _observation(frame_size, encoding, seed=frame_size)
    start = stub.StartEpisode(gateway_pb2.StartEpisodeRequest(observation=sent), timeout=10)
    assert start.decision == tensor_pb2.DECISION_ACT
    step = _observation(frame_size, encoding, seed=frame_size + 1)
    stub.Step(gateway_pb2.StepRequest(episode_id=start.episode_id, observation=step), timeout=10)
    stub.EndEpisode(
        gateway_pb2.EndEpisodeRequest(
            episode_id=start.episode_id, outcome=gateway_pb2.EPISODE_OUTCOME_SUCCESS
        ),
        timeout=10,
    )
    assert embedding.received[-1] == sent.SerializeToString()
    assert policy.received[-2:] == [sent.SerializeToString(), step.SerializeToString()]

    after = metrics_text(gateway.handle.metrics_port)
    labels = {"service": "gateway", "encoding": encoding.encoding}
    assert (
        sample(after, "att_observations_total", **labels) - sample(before, "att_observations_total", **labels)
        == 2
    )
    frame_bytes = sum(cam.ByteSize() for o in (sent, step) for cam in o.images.values())
    grown = sample(after, "att_observation_bytes_total", **labels) - sample(
        before, "att_observation_bytes_total", **labels
    )
    assert grown == frame_bytes


def test_gateway_advertises_the_encoder_inputs(recording_stack):
    stub = recording_stack[0]
    info = stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=10)
    assert encoder_inputs_from_proto(info) == {c: EncoderInput(c, 16, 16, "center") for c in CAMERAS}


def _with_bad_frame(
    observation: tensor_pb2.Observation, frame: tensor_pb2.CameraImage
) -> tensor_pb2.Observation:
    bad = tensor_pb2.Observation()
    bad.CopyFrom(observation)
    bad.images["wrist_image"].CopyFrom(frame)
    return bad


def _refuses_all(call, observation, prefix: str, height: int, width: int) -> None:
    """Every bad frame in the wrist camera: INVALID_ARGUMENT naming it; the bombs without a large allocation."""
    for name, (frame, kind) in bad_frames(height, width).items():
        with pytest.raises(grpc.RpcError) as err:
            call(_with_bad_frame(observation, frame))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
        assert refused_field("wrist_image", kind, prefix) in err.value.details(), (name, err.value.details())
    bombs = [f for n, (f, _) in bad_frames(height, width).items() if "bomb" in n]
    tracemalloc.start()  # this process holds the servers: their allocations are traced too
    try:
        for _ in range(10):
            for frame in bombs:
                with pytest.raises(grpc.RpcError):
                    call(_with_bad_frame(observation, frame))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"peak {peak} bytes while refusing frames that declare up to 10.8 GB"


def test_gateway_refuses_bad_frames_naming_the_camera(act_task):
    embedding, policy = start_synthetic_embedding(BACKBONE), start_synthetic_policy(BACKBONE)
    gateway, stops = _gateway(act_task, embedding.target, policy.target)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{gateway.port}") as channel:
            stub = gateway_pb2_grpc.GatewayStub(channel)
            good = _observation(32, FrameEncoding("raw"))
            _refuses_all(
                lambda o: stub.StartEpisode(gateway_pb2.StartEpisodeRequest(observation=o), timeout=10),
                good,
                "observation",
                32,
                32,
            )
            episode = stub.StartEpisode(gateway_pb2.StartEpisodeRequest(observation=good), timeout=10)
            _refuses_all(
                lambda o: stub.Step(
                    gateway_pb2.StepRequest(episode_id=episode.episode_id, observation=o), timeout=10
                ),
                good,
                "observation",
                32,
                32,
            )
    finally:
        for server in stops:
            server.stop()
        embedding.stop()
        policy.stop()


@pytest.fixture(scope="module")
def tiny_services(tiny_backbone, tiny_checkpoint):
    config = EmbeddingServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)),
        serve_policy=True,
        server=ServerConfig(port=0, metrics_port=0, max_workers=4),
    )
    built = build_embedding_server(config, backbone=tiny_backbone)
    with grpc.insecure_channel(f"127.0.0.1:{built.port}") as channel:
        yield built, embedding_pb2_grpc.EmbeddingStub(channel), policy_pb2_grpc.PolicyStub(channel)
    built.stop()


def _tiny_observation(encoding: FrameEncoding) -> tensor_pb2.Observation:
    images = {c: noisy_frame(64, 64, i) for i, c in enumerate(CAMERAS)}
    return observation_to_proto(images, np.zeros(8, np.float32), "pick up the bowl", encoding=encoding)


def test_embedding_and_policy_refuse_bad_frames_naming_the_camera(tiny_services):
    _built, embedding, policy = tiny_services
    good = _tiny_observation(FrameEncoding("raw"))
    _refuses_all(
        lambda o: embedding.Embed(embedding_pb2.EmbedRequest(observations=[o]), timeout=30),
        good,
        "observations[0]",
        64,
        64,
    )
    _refuses_all(
        lambda o: policy.PredictChunk(
            policy_pb2.PredictChunkRequest(episode_id="e", observation=o), timeout=30
        ),
        good,
        "observation",
        64,
        64,
    )


@pytest.mark.parametrize("encoding", ENCODINGS, ids=lambda e: e.label())
def test_embedding_and_policy_count_bytes_and_time_decodes(tiny_services, encoding):
    built, embedding, policy = tiny_services
    observation = _tiny_observation(encoding)
    before = metrics_text(built.handle.metrics_port)
    embedding.Embed(embedding_pb2.EmbedRequest(observations=[observation]), timeout=30)
    policy.PredictChunk(policy_pb2.PredictChunkRequest(episode_id="m", observation=observation), timeout=60)
    after = metrics_text(built.handle.metrics_port)
    frame_bytes = sum(cam.ByteSize() for cam in observation.images.values())
    for service in ("embedding", "policy"):
        labels = {"service": service, "encoding": encoding.encoding}
        moved = {
            name: sample(after, name, **labels) - sample(before, name, **labels)
            for name in (
                "att_observations_total",
                "att_observation_bytes_total",
                "att_frame_decode_seconds_count",
            )
        }
        assert moved == {
            "att_observations_total": 1,
            "att_observation_bytes_total": frame_bytes,
            "att_frame_decode_seconds_count": len(CAMERAS),
        }, service
