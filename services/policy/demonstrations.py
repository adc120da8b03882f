"""The demonstration dataset the retrieval policy reads: a lerobot v3 dataset written by `att demos`.

Layout of ``root``: ``meta/info.json``, ``data/...parquet`` and ``meta/att_demonstrations.json`` with, per
episode index, the suite, variant, task id, init-state index and step count. The writer is
``tools.expert.record``; this module is the format's reader, so the policy service needs no client code.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

META_FILE = "att_demonstrations.json"
REPO_ID = "att/libero_expert"
DEMONSTRATION_CAMERAS = ("image", "wrist_image")


@dataclass
class Demonstration:
    episode_index: int
    instruction: str
    first_images: dict[str, np.ndarray]  # camera -> HxWx3 uint8, upright
    first_state: np.ndarray  # (8,) float32
    actions: np.ndarray  # (T, 7) float32
    meta: dict[str, Any]


def load_demonstrations(root: str | os.PathLike[str]) -> list[Demonstration]:
    """The recorded demonstrations: first frame, instruction and the whole action sequence per episode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    meta_path = root / "meta" / META_FILE
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"root: {meta_path} missing; not a demonstration dataset recorded by `att demos`"
        )
    meta = {int(e["episode_index"]): e for e in json.loads(meta_path.read_text())["episodes"]}
    info = json.loads((root / "meta" / "info.json").read_text())
    ds = LeRobotDataset(info.get("repo_id", REPO_ID) if "repo_id" in info else REPO_ID, root=root)
    hf = ds.hf_dataset.with_format(None)
    ep_col = np.asarray(hf["episode_index"])
    actions_all = np.asarray(hf["action"], dtype=np.float32)
    demos: list[Demonstration] = []
    for ep in sorted(set(ep_col.tolist())):
        idx = np.flatnonzero(ep_col == ep)
        first = ds[int(idx[0])]
        images = {}
        for cam in DEMONSTRATION_CAMERAS:
            t = first[f"observation.images.{cam}"]  # (3, H, W) float in [0, 1]
            images[cam] = (np.asarray(t).transpose(1, 2, 0) * 255.0 + 0.5).clip(0, 255).astype(np.uint8)
        demos.append(
            Demonstration(
                episode_index=int(ep),
                instruction=str(first["task"]),
                first_images=images,
                first_state=np.asarray(first["observation.state"], dtype=np.float32),
                actions=actions_all[idx],
                meta=meta.get(int(ep), {}),
            )
        )
    return demos
