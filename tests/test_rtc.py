# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
"""Real-time chunking on the tiny random SmolVLA: lerobot's RTC conditions a chunk on the
committed-but-unexecuted actions of the previous one, per row of a batched forward pass, and the policy service
takes them on the wire (PredictChunkRequest.rtc_prefix / rtc_inference_delay).

Random weights cannot show a smoother or better trajectory; what they show is the mechanism: the guided chunk's
first actions follow the leftover (the committed ones almost exactly), the unguided one's do not."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from backbone_fixtures import chunk, make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401

from att_wire.observation import observation_to_proto
from att_wire.pb import policy_pb2, policy_pb2_grpc
from att_wire.tensors import from_proto, to_proto
from backbone import BackboneConfig, ChunkRequest, RTCConditioning
from services.common.server import ServerConfig
from services.policy.backend import LerobotPolicyBackend
from services.policy.server import PolicyServiceConfig, build_policy_server


def _seam(chunk: np.ndarray, leftover: np.ndarray, n: int) -> float:
    """Mean absolute distance of the chunk's first ``n`` actions from the leftover's."""
    return float(np.abs(chunk[:n] - leftover[:n]).mean())


def test_rtc_chunk_follows_the_leftover_more_closely_than_without(tiny_backbone):
    previous = chunk(tiny_backbone, "", make_observation(90)).actions
    leftover, delay = previous[3:], 2  # 3 executed when the next observation was taken, 2 more meanwhile
    obs = make_observation(91)
    plain = chunk(tiny_backbone, "", obs).actions
    rtc = chunk(tiny_backbone, "", obs, rtc=RTCConditioning(leftover, delay)).actions
    assert rtc.shape == plain.shape
    h = len(leftover)
    # Measured (noise_seed 0): committed seam ~1e-7 with RTC vs ~0.6 without; whole leftover ~0.16 vs ~0.5.
    assert _seam(rtc, leftover, delay) < 0.01 * _seam(plain, leftover, delay)
    assert _seam(rtc, leftover, h) < 0.6 * _seam(plain, leftover, h)
    # The leftover is compared in the model's normalised space: un-normalised here (std 0.5), the committed
    # actions come back as they went in only if the conversion is right.
    np.testing.assert_allclose(rtc[:delay], leftover[:delay], atol=1e-3)


def test_batched_rows_with_mixed_conditioning_equal_each_row_alone(tiny_backbone):
    previous = chunk(tiny_backbone, "", make_observation(92)).actions
    obs = [make_observation(93 + i) for i in range(3)]
    rtc = [RTCConditioning(previous[2:], 1), None, RTCConditioning(previous[4:], 3)]
    together = tiny_backbone.predict_chunks(
        [ChunkRequest(e, o, rtc=r) for e, o, r in zip(["a", "b", "c"], obs, rtc, strict=True)]
    )
    for i in range(3):
        alone = chunk(tiny_backbone, "", obs[i], rtc=rtc[i]).actions
        np.testing.assert_allclose(together[i].actions, alone, rtol=1e-4, atol=1e-5)


def test_bad_conditioning_names_the_field(tiny_backbone):
    obs = make_observation(96)
    a = tiny_backbone.action_dim
    cases = [
        (RTCConditioning(np.zeros((3, a + 1), np.float32), 0), "rtc[0].prefix: must be float (H >= 1, 7)"),
        (RTCConditioning(np.zeros((9, a), np.float32), 0), "rtc[0].prefix: at most 8 actions"),
        (RTCConditioning(np.full((3, a), np.nan, np.float32), 0), "rtc[0].prefix: must be finite"),
        (RTCConditioning(np.zeros((3, a), np.float32), 4), "rtc[0].inference_delay: must be in [0, 3]"),
    ]
    for rtc, message in cases:
        with pytest.raises(ValueError) as err:
            chunk(tiny_backbone, "", obs, rtc=rtc)
        assert str(err.value).startswith(message)


@pytest.fixture(scope="module")
def policy(tiny_backbone, tiny_checkpoint):
    config = PolicyServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)), server=ServerConfig(port=0)
    )
    built = build_policy_server(config, backend=LerobotPolicyBackend(tiny_backbone))
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    yield policy_pb2_grpc.PolicyStub(channel)
    channel.close()
    built.stop()


def _request(obs, prefix=None, delay=0) -> policy_pb2.PredictChunkRequest:
    request = policy_pb2.PredictChunkRequest(
        episode_id="rtc", observation=observation_to_proto(obs.images, obs.state, obs.instruction)
    )
    if prefix is not None:
        to_proto(np.asarray(prefix, dtype=np.float32), out=request.rtc_prefix)
    request.rtc_inference_delay = delay
    return request


def test_policy_service_conditions_on_the_wire_prefix(policy, tiny_backbone):
    previous = from_proto(policy.PredictChunk(_request(make_observation(97)), timeout=60).actions, "a")
    obs = make_observation(98)
    leftover = np.array(previous[3:])
    got = from_proto(policy.PredictChunk(_request(obs, leftover, 2), timeout=60).actions, "a")
    want = chunk(tiny_backbone, "", obs, rtc=RTCConditioning(leftover, 2)).actions
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    a = tiny_backbone.action_dim
    bad = [
        (_request(obs, None, 2), "rtc_inference_delay: only with rtc_prefix"),
        (_request(obs, np.zeros((3, a + 1))), "rtc_prefix: must be (H, 7) with 1 <= H <= 8, got (3, 8)"),
        (
            _request(obs, np.zeros((3, a)), 5),
            "rtc_inference_delay: must be in [0, 3] (rtc_prefix's H), got 5",
        ),
        (_request(obs, np.full((2, a), np.inf)), "rtc_prefix"),
    ]
    for request, message in bad:
        with pytest.raises(grpc.RpcError) as err:
            policy.PredictChunk(request, timeout=60)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.details().startswith(message)
