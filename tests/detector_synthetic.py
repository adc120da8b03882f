"""Synthetic three-regime rollout datasets for the detector tests (no backbone needed).

Rollouts come from a few "tasks", each a vision cluster in a low-dimensional subspace plus a fixed instruction
embedding, all buried in isotropic noise:

- ``base`` (in distribution): mostly successes;
- ``swap`` (partially OOD): the scene is shifted part-way off the task cluster; about half succeed; a Think
  embedding (instruction + scene cues) exists for every row;
- ``task`` (fully OOD): far-off scenes with unseen instructions; almost all fail.
"""

from __future__ import annotations

import json

import numpy as np

from detector.dataset import Dataset


def make_three_regime_dataset(
    n: int = 600,
    vision_dim: int = 48,
    text_dim: int = 40,
    seed: int = 0,
    n_tasks: int = 3,
    signal_dim: int = 6,
    noise: float = 0.35,
    backbone_id: str = "synthetic-smolvla",
) -> Dataset:
    rng = np.random.default_rng(seed)
    basis_vis = np.linalg.qr(rng.standard_normal((vision_dim, signal_dim)))[0].T  # (s, Dv) orthonormal rows
    basis_text = np.linalg.qr(rng.standard_normal((text_dim, signal_dim)))[0].T
    centres = rng.standard_normal((n_tasks, signal_dim)) * 3.0
    instructions = rng.standard_normal((n_tasks, signal_dim)) * 2.0
    regimes = rng.choice(3, size=n, p=[0.45, 0.3, 0.25])
    tasks = rng.integers(0, n_tasks, size=n)
    latent_vis = centres[tasks] + rng.standard_normal((n, signal_dim)) * 0.5
    latent_text = instructions[tasks] + rng.standard_normal((n, signal_dim)) * 0.1
    shift_dir = rng.standard_normal((n, signal_dim))
    shift_dir /= np.linalg.norm(shift_dir, axis=1, keepdims=True)
    partial, ood = regimes == 1, regimes == 2
    latent_vis[partial] += shift_dir[partial] * rng.uniform(1.5, 3.0, size=(int(partial.sum()), 1))
    latent_vis[ood] += shift_dir[ood] * rng.uniform(6.0, 9.0, size=(int(ood.sum()), 1))
    latent_text[ood] = rng.standard_normal((int(ood.sum()), signal_dim)) * 2.0
    z_vis = latent_vis @ basis_vis + rng.standard_normal((n, vision_dim)) * noise + 5.0
    z_text = latent_text @ basis_text + rng.standard_normal((n, text_dim)) * noise * 0.5
    success_p = np.array([0.92, 0.5, 0.04])[regimes]
    outcome = (rng.random(n) < success_p).astype(np.int8)
    # Think text: the instruction plus scene cues, a modest move in text space; present for partial shifts only.
    z_text_think = np.full((n, text_dim), np.nan, dtype=np.float32)
    cues = rng.standard_normal((int(partial.sum()), text_dim)) * 0.2
    z_text_think[partial] = z_text[partial] + cues
    names = np.array(["base", "swap", "task"])
    meta = {"backbone_id": backbone_id, "vision_dim": vision_dim, "text_dim": text_dim, "created_by": "tests"}
    ds = Dataset(
        z_vis=z_vis.astype(np.float32),
        z_text=z_text.astype(np.float32),
        outcome=outcome,
        episode_id=np.array([f"ep{i:05d}" for i in range(n)]),
        suite=np.array(["libero_goal"] * n),
        variant=names[regimes],
        meta=json.loads(json.dumps(meta)),
        z_text_think=z_text_think,
    )
    return ds


def add_step_arrays(
    ds: Dataset,
    steps: int = 12,
    chunk: int = 10,
    seed: int = 0,
    drift: float = 1.5,
    shift: float = 4.0,
    disagreement: bool = True,
) -> Dataset:
    """The dataset with per-step arrays: each episode's z_vis drifts along a task-specific path over time.

    Successes follow their first frame plus ``drift`` x progress along one direction (the same for every
    episode: "the scene changes as the task proceeds"); a failed episode leaves the path at a random onset in
    the first two thirds, by ``shift`` in its own random direction, and its chunk disagreement rises there.
    Episode lengths vary (failures often run to the horizon; successes stop early), so ``steps_valid`` is a
    prefix of varying length. The env step of entry j is j * chunk.
    """
    rng = np.random.default_rng(seed)
    n, dv = ds.z_vis.shape
    direction = rng.standard_normal(dv)
    direction /= np.linalg.norm(direction)
    length = np.where(ds.outcome == 1, rng.integers(steps // 2, steps + 1, size=n), steps)
    valid = np.arange(steps)[None, :] < length[:, None]
    progress = np.arange(steps)[None, :] / steps
    z = ds.z_vis[:, None, :] + drift * progress[..., None] * direction
    z = z + rng.standard_normal((n, steps, dv)) * 0.2
    onset = rng.integers(1, max(2, 2 * steps // 3), size=n)
    failed = ds.outcome == 0
    away = rng.standard_normal((n, dv))
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    after = (np.arange(steps)[None, :] >= onset[:, None]) & failed[:, None]
    z = z + after[..., None] * shift * away[:, None, :]
    out = {
        "steps_z_vis": np.where(valid[..., None], z, 0.0).astype(np.float32),
        "steps_valid": valid,
        "steps_t": (np.arange(steps, dtype=np.int32)[None, :] * chunk).repeat(n, axis=0).astype(np.int32),
    }
    if disagreement:
        noise = np.abs(rng.standard_normal((n, steps))) * 0.05
        value = noise + after * 0.3
        value[:, 0] = np.nan  # the first chunk has no previous one to disagree with
        out["steps_action_disagreement"] = np.where(valid, value, np.nan).astype(np.float32)
    for name, array in out.items():
        setattr(ds, name, array)
    return ds
