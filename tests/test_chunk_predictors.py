"""One chunk call: every backbone, policy backend and double is a ChunkPredictor that states what it can do, and the
policy core and servicer go by what it states (batching, real-time chunking, z_vis)."""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
import pytest
from backbone_fixtures import make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401

from att_wire.observation import DecodedObservation, observation_to_proto
from att_wire.pb import policy_pb2, policy_pb2_grpc
from att_wire.tensors import from_proto, to_proto
from backbone import (
    Backbone,
    ChunkCapabilities,
    ChunkPredictor,
    ChunkRequest,
    ChunkResult,
    RTCConditioning,
    RTCUnsupported,
)
from services.common.batching import BatchingConfig
from services.common.server import ServerConfig
from services.policy.backend import BackendInfo, LerobotPolicyBackend, PolicyBackend
from services.policy.core import PolicyCore
from services.policy.retrieval import CAMERAS, RetrievalPolicyBackend
from services.policy.server import PolicyServiceConfig, build_policy_server

ACTION_DIM = 2


@dataclass
class ScriptedBackend:
    """A PolicyBackend double: the capabilities it is given, ``actions`` for every chunk (cut to the request's
    length), z_vis of ones when wanted, and every batch it was asked for."""

    capabilities: ChunkCapabilities
    actions: np.ndarray = field(default_factory=lambda: np.arange(8, dtype=np.float32).reshape(4, ACTION_DIM))
    info: BackendInfo = field(
        default_factory=lambda: BackendInfo("scripted", ("image",), 0, ACTION_DIM, chunk_length=4)
    )
    batches: list[list[ChunkRequest]] = field(default_factory=list)
    answered: list[ChunkResult] = field(default_factory=list)

    def reset(self, episode_id: str) -> None:
        pass

    def predict_chunks(self, requests: Sequence[ChunkRequest]) -> list[ChunkResult]:
        self.batches.append(list(requests))
        results = [
            ChunkResult(
                self.actions[: r.chunk_length or self.info.chunk_length],
                z_vis=np.ones((1, 3), np.float32) if r.want_z_vis and self.capabilities.z_vis else None,
            )
            for r in requests
        ]
        self.answered.extend(results)
        return results


def _observation() -> DecodedObservation:
    return DecodedObservation({"image": np.zeros((8, 8, 3), np.uint8)}, None, "push the block")


def _retrieval(**options: Any) -> RetrievalPolicyBackend:
    @dataclass
    class Demo:
        first_images: dict[str, np.ndarray]
        first_state: np.ndarray
        instruction: str
        actions: np.ndarray

    rng = np.random.default_rng(0)
    demo = Demo(
        {c: rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for c in CAMERAS},
        np.zeros(8, np.float32),
        "pick it up",
        np.ones((6, 7), np.float32),
    )
    return RetrievalPolicyBackend(
        [demo], lambda obs: np.ones((len(obs), 4), np.float32), chunk_length=3, **options
    )


def _served(backend: PolicyBackend) -> PolicyBackend:
    """Typed: mypy checks that each argument satisfies the PolicyBackend Protocol; isinstance checks it at run time."""
    assert isinstance(backend, PolicyBackend) and isinstance(backend, ChunkPredictor)
    return backend


def test_every_backbone_backend_and_double_is_a_chunk_predictor_stating_its_capabilities(
    tiny_backbone: Backbone,
) -> None:
    predictor: ChunkPredictor = tiny_backbone  # the SmolVLA backbone (pi0's: tests/test_backbone_pi0.py)
    assert isinstance(predictor, Backbone) and isinstance(predictor, ChunkPredictor)
    assert tiny_backbone.capabilities == ChunkCapabilities(batches=True, z_vis=True, rtc_refusal="")
    lerobot = _served(LerobotPolicyBackend(tiny_backbone))
    assert lerobot.capabilities is tiny_backbone.capabilities
    plain, watched = _served(_retrieval()), _served(_retrieval(vision_fn=lambda obs: np.ones((1, 5))))
    refusal = "policy backend 'retrieval' has no real-time chunking"
    assert plain.capabilities == ChunkCapabilities(batches=False, z_vis=False, rtc_refusal=refusal)
    assert watched.capabilities.z_vis and not watched.capabilities.rtc
    _served(ScriptedBackend(ChunkCapabilities(batches=False, z_vis=False)))


def test_the_core_batches_only_a_backend_that_says_it_batches() -> None:
    on = BatchingConfig(max_batch=4)
    assert PolicyCore(ScriptedBackend(ChunkCapabilities(batches=False, z_vis=False)), on).batcher is None
    backend = ScriptedBackend(ChunkCapabilities(batches=True, z_vis=False))
    batching = PolicyCore(backend, on)
    assert batching.batcher is not None
    try:
        result = batching.predict_chunk(ChunkRequest("e", _observation(), chunk_length=2))
        np.testing.assert_array_equal(result.actions, backend.actions[:2])
        assert len(backend.batches) == 1
    finally:
        batching.batcher.close()
    assert PolicyCore(ScriptedBackend(ChunkCapabilities(batches=True, z_vis=False))).batcher is None


def test_a_chunk_through_the_core_is_the_backends_own_answer_uncopied() -> None:
    backend = ScriptedBackend(ChunkCapabilities(batches=False, z_vis=True))
    core = PolicyCore(backend)
    request = ChunkRequest("e", _observation(), want_z_vis=True)
    result = core.predict_chunk(request)
    assert backend.batches == [[request]] and result is backend.answered[0]
    assert np.shares_memory(result.actions, backend.actions)
    assert result.z_vis is not None and result.z_vis.shape == (1, 3)


def test_the_core_refuses_what_the_backend_states_it_cannot_do_before_asking_it() -> None:
    backend = ScriptedBackend(ChunkCapabilities(batches=False, z_vis=False, rtc_refusal="scripted: no RTC"))
    core = PolicyCore(backend)
    rtc = RTCConditioning(np.zeros((2, ACTION_DIM), np.float32), 1)
    with pytest.raises(RTCUnsupported) as err:
        core.predict_chunk(ChunkRequest("e", _observation(), rtc=rtc))
    assert str(err.value) == "scripted: no RTC"
    with pytest.raises(ValueError, match=r"^chunk_length: at most 4 actions per chunk, got 5$"):
        core.predict_chunk(ChunkRequest("e", _observation(), chunk_length=5))
    with pytest.raises(ValueError, match="episode_id: must not be empty"):
        core.predict_chunk(ChunkRequest(" ", _observation()))
    assert backend.batches == []
    # The retrieval backend's reason, as the policy service answers it (FAILED_PRECONDITION).
    with pytest.raises(RTCUnsupported) as err:
        PolicyCore(_retrieval()).predict_chunk(ChunkRequest("e", _observation(), rtc=rtc))
    assert str(err.value) == "policy backend 'retrieval' has no real-time chunking"


def test_the_core_refuses_actions_a_backend_should_not_have_returned() -> None:
    backend = ScriptedBackend(ChunkCapabilities(batches=False, z_vis=False))
    core = PolicyCore(backend)
    backend.actions = np.full((4, ACTION_DIM), np.nan, np.float32)
    with pytest.raises(RuntimeError, match="non-finite"):
        core.predict_chunk(ChunkRequest("e", _observation()))
    backend.actions = np.zeros((4, ACTION_DIM + 1), np.float32)
    with pytest.raises(RuntimeError, match=r"shape \(4, 3\)"):
        core.predict_chunk(ChunkRequest("e", _observation()))
    backend.predict_chunks = lambda requests: []  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="backend returned 0 chunks for 1 requests"):
        core.predict_chunk(ChunkRequest("e", _observation()))


@pytest.mark.parametrize("z_vis", [True, False])
def test_the_servicer_asks_for_z_vis_when_the_backend_can_give_it(z_vis: bool) -> None:
    backend = ScriptedBackend(ChunkCapabilities(batches=False, z_vis=z_vis, rtc_refusal="scripted: no RTC"))
    built = build_policy_server(PolicyServiceConfig(server=ServerConfig(port=0)), backend=backend)
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    try:
        stub = policy_pb2_grpc.PolicyStub(channel)
        obs = _observation()
        request = policy_pb2.PredictChunkRequest(
            episode_id="e",
            observation=observation_to_proto(obs.images, obs.state, obs.instruction),
            chunk_length=3,
        )
        response = stub.PredictChunk(request, timeout=30)
        [[asked]] = backend.batches
        assert asked.want_z_vis == z_vis and asked.chunk_length == 3 and asked.rtc is None
        np.testing.assert_array_equal(from_proto(response.actions, "actions"), backend.actions[:3])
        assert response.HasField("z_vis") == z_vis
        to_proto(np.zeros((2, ACTION_DIM), np.float32), out=request.rtc_prefix)
        with pytest.raises(grpc.RpcError) as err:
            stub.PredictChunk(request, timeout=30)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert err.value.details() == "scripted: no RTC"
        assert len(backend.batches) == 1
    finally:
        channel.close()
        built.stop()


def test_a_backbone_gives_z_vis_only_to_the_rows_that_want_it(tiny_backbone: Backbone) -> None:
    obs = [make_observation(120), make_observation(121)]
    rows = tiny_backbone.predict_chunks(
        [ChunkRequest("", obs[0], want_z_vis=True), ChunkRequest("", obs[1], 3)]
    )
    assert rows[0].z_vis is not None and rows[0].z_vis.shape == (1, 32) and rows[1].z_vis is None
    assert rows[0].actions.shape == (8, 7) and rows[1].actions.shape == (3, 7)
    with pytest.raises(ValueError, match="chunk_length: at most 8 actions per chunk, got 9"):
        tiny_backbone.predict_chunks([ChunkRequest("", obs[0], 9)])
