"""A baseline LIBERO episode against the real Embedding + Policy service (tiny random-weight SmolVLA, lerobot),
collecting the rollout into a detector dataset with the backbone's real embeddings."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from clients.sim.collection import write_collection  # noqa: E402
from clients.sim.planning import RunConfig, preflight  # noqa: E402
from clients.sim.records import EpisodeSpec  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402
from detector.dataset import load_dataset  # noqa: E402

CHUNK = 3


@pytest.mark.slow
def test_baseline_episode_with_the_real_smolvla_services(tmp_path: Path) -> None:
    import torch

    from backbone import BackboneConfig
    from services.common.config import cache_dir
    from services.common.server import ServerConfig
    from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
    from testing.checkpoints import tiny_smolvla_checkpoint

    torch.set_num_threads(1)
    cache = cache_dir() / "checkpoints"
    config = EmbeddingServiceConfig(
        backbone=BackboneConfig(checkpoint=str(tiny_smolvla_checkpoint(cache))),
        serve_policy=True,
        chunk_length=CHUNK,
        server=ServerConfig(port=0),
    )
    server = build_embedding_server(config)
    try:
        target = f"127.0.0.1:{server.port}"
        run = RunConfig(
            suites="libero_object",
            variants="base",
            modes="baseline",
            workers=0,
            image_size=64,
            max_steps=2 * CHUNK,
            settle_steps=2,
            policy=target,
            embedding=target,
            timeout_s=60.0,
            cache_path=str(tmp_path / "episodes.jsonl"),
            collect=True,
            progress=False,
        )
        info = preflight(run)["baseline"]
        spec = EpisodeSpec("libero_object", "base", 0, 0, 0, "baseline")
        (rec,) = run_episodes(run, [spec]).records
        assert rec.status == "ok", rec.error
        assert (rec.steps, rec.n_chunks) == (2 * CHUNK, 2)
        assert rec.backbone_id == info["backbone_id"] and rec.backbone_id
        coll = write_collection([rec], run.cache_path, tmp_path / "D.npz")
        ds = load_dataset(coll.path)
        assert len(ds) == 1 and ds.backbone_id == info["backbone_id"]
        assert (ds.vision_dim, ds.text_dim) == (info["vision_dim"], info["text_dim"])
        assert np.isfinite(ds.z_vis).all() and np.linalg.norm(ds.z_vis) > 0
    finally:
        server.stop()
