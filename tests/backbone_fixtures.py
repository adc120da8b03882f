"""Shared fixtures for the backbone, embedding and policy tests: one tiny random SmolVLA per session.

The checkpoint is built offline once into $ATT_CACHE_DIR/checkpoints and reused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from att_wire.observation import DecodedObservation
from backbone import Backbone, BackboneConfig, load_backbone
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


@pytest.fixture(scope="session")
def tiny_checkpoint() -> Path:
    return tiny_smolvla_checkpoint(checkpoint_cache_dir())


@pytest.fixture(scope="session")
def tiny_backbone(tiny_checkpoint: Path) -> Backbone:
    return load_backbone(
        BackboneConfig(checkpoint=str(tiny_checkpoint), noise_seed=0, think_max_new_tokens=16)
    )
