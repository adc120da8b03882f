"""Dynamic batching: the batcher alone, and Embed / PredictChunk batched over gRPC on the tiny SmolVLA.

The batches are made deterministic without sleeps: the test holds the model (the backbone's lock, or a gate in
``run_batch``) while the next callers queue, and waits on the batcher's own condition until they are queued.
"""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from backbone_fixtures import chunk, make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401

from att_wire.observation import observation_to_proto
from att_wire.options import parse_config
from att_wire.pb import embedding_pb2, embedding_pb2_grpc, policy_pb2, policy_pb2_grpc
from att_wire.tensors import from_proto
from backbone import BackboneConfig
from services.common.batching import BatchingConfig, DynamicBatcher, QueueDeadlineExceeded
from services.common.server import ServerConfig
from services.embedding.server import EmbeddingServiceConfig, build_embedding_server


def _queued(batcher: DynamicBatcher, n: int) -> None:
    with batcher._cond:
        assert batcher._cond.wait_for(lambda: len(batcher._queue) == n, timeout=30)


def _taken(batcher: DynamicBatcher, n: int) -> None:
    with batcher._cond:
        assert batcher._cond.wait_for(lambda: batcher.batches_taken >= n, timeout=30)


class GatedModel:
    """run_batch that records each batch and holds the first one until ``gate`` is set."""

    def __init__(self) -> None:
        self.batches: list[list[int]] = []
        self.entered = threading.Event()
        self.gate = threading.Event()

    def __call__(self, items: list[int]) -> list[int | BaseException]:
        self.batches.append(list(items))
        self.entered.set()
        assert self.gate.wait(30)
        if any(i < 0 for i in items):
            raise ValueError("item: negative")  # a bad item breaks the whole batch it is in
        return [ValueError(f"item {i}: refused") if i == 13 else i * 10 for i in items]


def test_concurrent_calls_share_one_batch_each_with_its_own_result_or_error() -> None:
    model = GatedModel()
    batcher = DynamicBatcher(model, BatchingConfig(max_batch=4, max_queue_delay_ms=0), name="t")
    with ThreadPoolExecutor(8) as pool:
        first = pool.submit(batcher.submit, 1)
        assert model.entered.wait(30)
        rest = {i: pool.submit(batcher.submit, i) for i in (2, 13, -1, 5, 6)}
        _queued(batcher, 5)
        model.gate.set()
        assert first.result(30) == 10
        assert rest[2].result(30) == 20
        with pytest.raises(ValueError, match="item 13: refused"):  # its own error only
            rest[13].result(30)
        with pytest.raises(ValueError, match="negative"):  # broke its batch: run alone, fails alone
            rest[-1].result(30)
        assert rest[5].result(30) == 50 and rest[6].result(30) == 60
    # One alone, then four (max_batch) together, whose failure reran them one by one, then the fifth.
    assert model.batches[:2] == [[1], [2, 13, -1, 5]]
    assert model.batches[2:6] == [[2], [13], [-1], [5]]
    assert model.batches[6:] == [[6]]
    batcher.close()


def test_an_item_larger_than_max_batch_runs_alone_and_rows_count() -> None:
    rows: list[int] = []
    batcher = DynamicBatcher(
        lambda items: [sum(i) for i in items],
        BatchingConfig(max_batch=3),
        name="t",
        size=len,
        on_batch=rows.append,
    )
    assert batcher.submit([1, 2, 3, 4]) == 10
    assert rows == [4]  # four rows, over max_batch: alone, counted as four
    batcher.close()
    with pytest.raises(RuntimeError, match="closed"):
        batcher.submit([1])


def test_a_caller_whose_deadline_passes_in_the_queue_is_never_run() -> None:
    model = GatedModel()
    batcher = DynamicBatcher(model, BatchingConfig(max_batch=8), name="t")
    with ThreadPoolExecutor(2) as pool:
        first = pool.submit(batcher.submit, 1)
        assert model.entered.wait(30)
        with pytest.raises(QueueDeadlineExceeded, match="deadline"):
            batcher.submit(2, timeout_s=0.05)
        model.gate.set()
        assert first.result(30) == 10
    assert batcher.submit(3, timeout_s=30) == 30
    assert [2] not in model.batches and [1] in model.batches
    batcher.close()


def test_config_flags_and_validation() -> None:
    config = parse_config(
        EmbeddingServiceConfig, ["--batching-max-batch=16", "--batching-max-queue-delay-ms=0.5"]
    )
    assert config.batching == BatchingConfig(max_batch=16, max_queue_delay_ms=0.5)
    assert config.limits.max_batch == 32  # the per-request limit keeps its own --max-batch
    assert not BatchingConfig(max_batch=1).enabled
    with pytest.raises(ValueError, match="batching.max_batch"):
        BatchingConfig(max_batch=0)
    with pytest.raises(ValueError, match="batching.max_queue_delay_ms"):
        BatchingConfig(max_queue_delay_ms=-1)


# ---- over gRPC, on the tiny SmolVLA ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batched(tiny_backbone, tiny_checkpoint):
    """Embedding and Policy on one model with batching on (the default configuration)."""
    config = EmbeddingServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)),
        serve_policy=True,
        server=ServerConfig(port=0),
    )
    assert config.batching.enabled
    built = build_embedding_server(config, backbone=tiny_backbone)
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    yield built, embedding_pb2_grpc.EmbeddingStub(channel), policy_pb2_grpc.PolicyStub(channel)
    channel.close()
    built.stop()


def _proto(obs):
    return observation_to_proto(obs.images, obs.state, obs.instruction)


def test_concurrent_embeds_run_as_one_pass_with_each_callers_rows(batched, tiny_backbone):
    built, embed, _ = batched
    batcher = built.servicer.core.batcher
    texts = ["pick up the bowl", "open the top drawer of the cabinet", "push the plate to the front"]
    obs = [make_observation(40 + i, instruction=t) for i, t in enumerate(texts)]
    alone = [tiny_backbone.embed([o]) for o in obs]
    n_cams = len(tiny_backbone.cameras)
    bad = _proto(make_observation(49, cameras=("image",)))  # a camera missing: refused before batching

    def call(request):
        return embed.Embed(request, timeout=60)

    with ThreadPoolExecutor(5) as pool:
        with tiny_backbone._lock:  # the model is busy: the first call's batch waits here, the rest queue
            count = tiny_backbone.vision_forward_count
            taken = batcher.batches_taken
            first = pool.submit(call, embedding_pb2.EmbedRequest(observations=[_proto(obs[0])]))
            _taken(batcher, taken + 1)
            rest = [
                pool.submit(call, embedding_pb2.EmbedRequest(observations=[_proto(o)], episode_ids=[f"b{i}"]))
                for i, o in enumerate(obs[1:])
            ]
            refused = pool.submit(call, embedding_pb2.EmbedRequest(observations=[bad]))
            with pytest.raises(grpc.RpcError) as err:
                refused.result(60)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            _queued(batcher, 2)
        replies = [first.result(60)] + [f.result(60) for f in rest]
    for reply, (z_vis, z_text) in zip(replies, alone, strict=True):
        np.testing.assert_allclose(from_proto(reply.z_vis, "z_vis"), z_vis, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(from_proto(reply.z_text, "z_text"), z_text, rtol=1e-5, atol=1e-6)
    # Two passes (the first call alone, then its two batch-mates together), not three.
    assert tiny_backbone.vision_forward_count - count == 2 * n_cams


def test_batched_chunks_reuse_the_shared_vision_pass_and_match_one_by_one(batched, tiny_backbone):
    _, embed, policy = batched
    obs = [make_observation(50 + i) for i in range(3)]
    alone = [chunk(tiny_backbone, "", o).actions for o in obs]
    eids = [f"shared-{i}" for i in range(3)]
    for eid in eids:
        policy.Reset(policy_pb2.ResetRequest(episode_id=eid), timeout=10)
    embed.Embed(
        embedding_pb2.EmbedRequest(observations=[_proto(o) for o in obs], episode_ids=eids), timeout=60
    )
    count = tiny_backbone.vision_forward_count
    with ThreadPoolExecutor(3) as pool:
        replies = list(
            pool.map(
                lambda args: policy.PredictChunk(
                    policy_pb2.PredictChunkRequest(episode_id=args[0], observation=_proto(args[1])),
                    timeout=60,
                ),
                zip(eids, obs, strict=True),
            )
        )
    assert all(r.reused_vision_features for r in replies)
    assert tiny_backbone.vision_forward_count == count  # no vision forward for any of them, batched or not
    for reply, want in zip(replies, alone, strict=True):
        np.testing.assert_allclose(from_proto(reply.actions, "actions"), want, rtol=1e-5, atol=1e-5)


def test_a_deadline_that_passes_in_the_queue_gets_deadline_exceeded_and_no_forward(batched, tiny_backbone):
    built, embed, _ = batched
    batcher = built.servicer.core.batcher
    obs = [_proto(make_observation(60 + i)) for i in range(3)]
    with ThreadPoolExecutor(2) as pool:
        with tiny_backbone._lock:
            count = tiny_backbone.vision_forward_count
            taken = batcher.batches_taken
            first = pool.submit(embed.Embed, embedding_pb2.EmbedRequest(observations=[obs[0]]), timeout=60)
            _taken(batcher, taken + 1)
            with pytest.raises(grpc.RpcError) as err:
                embed.Embed(embedding_pb2.EmbedRequest(observations=[obs[1]]), timeout=0.3)
            assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        first.result(60)
        embed.Embed(embedding_pb2.EmbedRequest(observations=[obs[2]]), timeout=60)
    assert tiny_backbone.vision_forward_count - count == 2 * len(tiny_backbone.cameras)
