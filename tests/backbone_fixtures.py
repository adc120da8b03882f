"""Shared fixtures for the backbone, embedding and policy tests: one tiny random SmolVLA per session.

The checkpoint is built offline once into $ATT_CACHE_DIR/checkpoints and reused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from att_wire.observation import DecodedObservation
from backbone import Backbone, BackboneConfig, ChunkPredictor, ChunkRequest, ChunkResult, load_backbone
from services.common.config import cache_dir
from testing.checkpoints import tiny_smolvla_checkpoint

torch.set_num_threads(1)


def checkpoint_cache_dir() -> Path:
    return cache_dir() / "checkpoints"


def make_observation(
    seed: int,
    instruction: str = "pick up the black bowl and place it on the plate",
    size: int = 64,
    cameras: tuple[str, ...] = ("image", "wrist_image"),
) -> DecodedObservation:
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cameras}
    state = rng.normal(size=8).astype(np.float32)
    return DecodedObservation(images=images, state=state, instruction=instruction)


def chunk(
    predictor: ChunkPredictor, episode_id: str, observation: DecodedObservation, **request: Any
) -> ChunkResult:
    """One chunk: ``predict_chunks`` with a batch of one (``request``: ChunkRequest's other fields)."""
    [result] = predictor.predict_chunks([ChunkRequest(episode_id, observation, **request)])
    return result


@pytest.fixture(scope="session")
def tiny_checkpoint() -> Path:
    return tiny_smolvla_checkpoint(checkpoint_cache_dir())


@pytest.fixture(scope="session")
def tiny_backbone(tiny_checkpoint: Path) -> Backbone:
    return load_backbone(
        BackboneConfig(checkpoint=str(tiny_checkpoint), noise_seed=0, think_max_new_tokens=16)
    )


def check_batched_chunks_equal_one_by_one(backbone: Backbone) -> None:
    """``predict_chunks`` of several requests (the dynamic batcher's path) gives each row what a batch of one gives
    it alone: rows of different instructions (token lengths), none / all / some with an Embed pass's cached vision
    features."""
    texts = ["pick up the bowl", "open the top drawer of the wooden cabinet and put the bowl inside", "push"]
    obs = [make_observation(70 + i, instruction=t) for i, t in enumerate(texts)]
    alone = [chunk(backbone, "", o).actions for o in obs]
    ids = ["b0", "b1", "b2"]
    for cached in ([], ids, ["b0", "b2"]):
        if cached:
            backbone.embed([obs[ids.index(e)] for e in cached], cached)
        count = backbone.vision_forward_count
        rows = backbone.predict_chunks([ChunkRequest(e, o) for e, o in zip(ids, obs, strict=True)])
        assert [r.reused_vision_features for r in rows] == [e in cached for e in ids]
        for row, want in zip(rows, alone, strict=True):
            np.testing.assert_allclose(row.actions, want, rtol=1e-5, atol=1e-5)
        cams = len(backbone.cameras)
        # One batched vision pass per camera over the rows that had none cached (none when all had).
        assert backbone.vision_forward_count - count == (0 if cached == ids else cams)
    with pytest.raises(ValueError, match="requests: at least one is required"):
        backbone.predict_chunks([])
