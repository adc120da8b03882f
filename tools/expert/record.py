"""Record scripted-expert demonstrations on LIBERO as a LeRobotDataset (offline, local root).

Each demonstration is solved first in a camera-less env (fast, ~8 ms per step); only successful ones are
replayed action by action in a rendered env (same physics, same initial state, same settle steps) to capture
the upright ``image`` / ``wrist_image`` frames, the 8-dim state and the instruction. The replay must reach
success too, or the demonstration is dropped (it would teach a failure).

Layout of ``root``: a lerobot v3 dataset (``meta/info.json``, ``data/...parquet``, images as PNG inside the
parquet files when ``use_videos=False``) plus ``meta/att_demonstrations.json`` with, per episode index, the
suite, variant, task id, init-state index and step count (the retrieval policy and the bench read it).

    python -m tools.expert.record --root .cache/demos --suites libero_spatial,libero_object --init-states 0-4
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from att_wire.options import OptionParser, add_dataclass_arguments, comma_list, dataclass_from_args
from clients.sim.libero_env import LiberoEpisodeEnv, TaskSpec, list_tasks
from services.policy.demonstrations import META_FILE, REPO_ID
from tools.expert.expert import ExpertConfig, UnsupportedTask, parse_goals, run_expert

logger = logging.getLogger(__name__)

FPS = 20  # LIBERO control frequency


def int_ranges(text: str) -> tuple[int, ...]:
    """Parses "0-4" / "0,3,7" / "0-2,5" into the listed integers, in order."""
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return tuple(out)


def ranges_text(values: Sequence[int] | None) -> str:
    """The inverse of :func:`int_ranges`: runs of consecutive integers as "a-b" ("0-4", "0,3,7")."""
    runs: list[list[int]] = []
    for v in values or ():
        if runs and runs[-1][-1] == v - 1:
            runs[-1].append(v)
        else:
            runs.append([v])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


_RANGES = {"parse": int_ranges, "format": ranges_text}


@dataclass
class RecordConfig:
    root: str = field(metadata={"help": "local directory of the LeRobotDataset (created; must not exist)"})
    suites: tuple[str, ...] = field(
        default=("libero_spatial", "libero_object"),
        metadata={"help": "suites, comma-separated", **comma_list()},
    )
    variant: str = field(default="base", metadata={"help": "LIBERO-PRO variant of the recorded scenes"})
    task_ids: tuple[int, ...] | None = field(
        default=None,
        metadata={
            "help": "task ids, e.g. 0-9 or 0,3",
            "flag": "tasks",
            "parse": lambda text: int_ranges(text) or None,
            "format": ranges_text,
            "default_text": "all",
        },
    )
    init_states: tuple[int, ...] = field(
        default=(0, 1, 2, 3, 4), metadata={"help": "official init-state indices, e.g. 0-4", **_RANGES}
    )
    image_size: int = field(default=128, metadata={"help": "square camera resolution of the recorded frames"})
    seed: int = field(default=0, metadata={"help": "env seed"})
    use_videos: bool = field(default=False, metadata={"help": "store frames as MP4 (needs a codec)"})
    repo_id: str = field(default=REPO_ID, metadata={"help": "dataset repo id stored in the metadata"})

    def __post_init__(self) -> None:
        if not self.suites:
            raise ValueError("suites: at least one suite")
        if not self.init_states or min(self.init_states) < 0:
            raise ValueError("init_states: non-empty, non-negative")
        if not 16 <= self.image_size <= 512:
            raise ValueError(f"image_size: {self.image_size} outside [16, 512]")


@dataclass
class DemoRecord:
    episode_index: int
    suite: str
    variant: str
    task_id: int
    task_name: str
    instruction: str
    init_state_index: int
    steps: int


@dataclass
class RecordSummary:
    root: str
    episodes: list[DemoRecord]
    skipped: list[dict[str, Any]]  # {suite, task_id, init_state_index?, reason}

    def to_json(self) -> dict[str, Any]:
        return {"root": self.root, "episodes": [asdict(e) for e in self.episodes], "skipped": self.skipped}


def dataset_features(image_size: int, use_videos: bool) -> dict[str, dict[str, Any]]:
    img = {
        "dtype": "video" if use_videos else "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channels"],
    }
    return {
        "observation.images.image": dict(img),
        "observation.images.wrist_image": dict(img),
        "observation.state": {
            "dtype": "float32",
            "shape": (8,),
            "names": ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_l", "gripper_r"],
        },
        "action": {
            "dtype": "float32",
            "shape": (7,),
            "names": ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"],
        },
    }


def replay(
    env: LiberoEpisodeEnv, init_state_index: int, actions: np.ndarray
) -> tuple[list[dict[str, Any]], bool]:
    """Replay ``actions`` from an init state; the observations each action was taken on, and success."""
    obs = env.reset(init_state_index)
    frames: list[dict[str, Any]] = []
    success = False
    for a in actions:
        frames.append(obs)
        obs, success, done = env.step(a)
        if done:
            break
    return frames, success


def record_demonstrations(config: RecordConfig, *, progress: bool = True) -> RecordSummary:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    root = Path(config.root)
    if root.exists():
        raise FileExistsError(f"root: {root} exists; remove it or choose another directory")
    dataset = LeRobotDataset.create(
        repo_id=config.repo_id,
        fps=FPS,
        features=dataset_features(config.image_size, config.use_videos),
        root=root,
        robot_type="panda",
        use_videos=config.use_videos,
    )
    episodes: list[DemoRecord] = []
    skipped: list[dict[str, Any]] = []
    jobs: list[tuple[TaskSpec, int]] = []
    for suite in config.suites:
        for task in list_tasks(suite, config.variant):
            if config.task_ids is not None and task.task_id not in config.task_ids:
                continue
            jobs.extend((task, i) for i in config.init_states if i < task.n_init_states)
    bar = tqdm(total=len(jobs), desc="expert demos", disable=not progress)
    try:
        by_task: dict[tuple[str, int], list[int]] = {}
        tasks: dict[tuple[str, int], TaskSpec] = {}
        for task, i in jobs:
            by_task.setdefault((task.suite, task.task_id), []).append(i)
            tasks[(task.suite, task.task_id)] = task
        for key, inits in by_task.items():
            task = tasks[key]
            fast = LiberoEpisodeEnv(task, render=False, seed=config.seed)
            try:
                parse_goals(fast.raw_env)
            except UnsupportedTask as exc:
                skipped.append({"suite": task.suite, "task_id": task.task_id, "reason": str(exc)})
                fast.close()
                bar.update(len(inits))
                continue
            rendered = LiberoEpisodeEnv(task, render=True, image_size=config.image_size, seed=config.seed)
            try:
                for i in inits:
                    result = run_expert(fast, i, config=ExpertConfig())
                    if not result.success:
                        skipped.append(
                            {
                                "suite": task.suite,
                                "task_id": task.task_id,
                                "init_state_index": i,
                                "reason": f"expert failed: {result.failure}",
                            }
                        )
                        bar.update(1)
                        continue
                    frames, ok = replay(rendered, i, result.actions)
                    if not ok:
                        skipped.append(
                            {
                                "suite": task.suite,
                                "task_id": task.task_id,
                                "init_state_index": i,
                                "reason": "rendered replay did not reach success",
                            }
                        )
                        bar.update(1)
                        continue
                    for obs, a in zip(frames, result.actions[: len(frames)], strict=True):
                        dataset.add_frame(
                            {
                                "observation.images.image": obs["images"]["image"],
                                "observation.images.wrist_image": obs["images"]["wrist_image"],
                                "observation.state": obs["state"],
                                "action": np.asarray(a, dtype=np.float32),
                                "task": task.language,
                            }
                        )
                    dataset.save_episode()
                    episodes.append(
                        DemoRecord(
                            len(episodes),
                            task.suite,
                            task.variant,
                            task.task_id,
                            task.name,
                            task.language,
                            i,
                            len(frames),
                        )
                    )
                    bar.update(1)
            finally:
                fast.close()
                rendered.close()
    finally:
        bar.close()
        dataset.finalize()
    summary = RecordSummary(str(root), episodes, skipped)
    meta = root / "meta" / META_FILE
    meta.write_text(json.dumps(summary.to_json(), indent=1))
    return summary


@dataclass(frozen=True)
class DemosOptions:
    """`att demos`: what to record (RecordConfig), and whether an existing dataset may go."""

    record: RecordConfig = field(
        metadata={
            "flatten": True,
            "fields": {
                "root": {"help": "dataset directory (must not exist; --overwrite removes it)"},
                "suites": {},
                "variant": {},
                "task_ids": {},
                "init_states": {},
                "image_size": {},
                "seed": {},
            },
        }
    )
    overwrite: bool = field(default=False, metadata={"help": "remove the dataset directory first"})


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("demos", help="record scripted-expert LIBERO demonstrations (LeRobotDataset)")
    add_dataclass_arguments(p, DemosOptions)
    p.set_defaults(func=main)
    return p


def register(subparsers: Any) -> None:
    """Adds `att demos` (the `att` dispatcher's entry point)."""
    add_parser(subparsers)


def main(args: argparse.Namespace) -> int:
    options = dataclass_from_args(DemosOptions, args)
    if options.overwrite and os.path.isdir(options.record.root):
        shutil.rmtree(options.record.root)
    summary = record_demonstrations(options.record)
    print(
        f"recorded {len(summary.episodes)} demonstrations into {summary.root}; skipped {len(summary.skipped)}"
    )
    for s in summary.skipped:
        print("  skipped:", s)
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    parser = OptionParser(prog="python -m tools.expert.record", description=__doc__)
    add_dataclass_arguments(parser, DemosOptions)
    return main(parser.parse_args(argv))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    raise SystemExit(cli())
