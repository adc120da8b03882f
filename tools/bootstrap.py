"""The bootstrap calibration bundle the local stack serves until ``make demo`` has produced a real one.

A real bundle is calibrated on rollout outcomes (paper Sec. IV: success -> Act, failure -> Abstain). On a fresh
machine there are no rollouts yet, so this one is labelled *by source* instead: first frames of LIBERO base
scenes count as successes (Act) and first frames of the LIBERO-PRO position (``_swap``) and task (``_task``)
shifts as failures (Abstain). It is rendered with LIBERO, embedded with the given backbone (the offline tiny
SmolVLA by default), calibrated with the detector library, and its manifest says what it is::

    manifest["calibration"] == "bootstrap: labelled by source, not by outcome"

It is small (40 first frames from 8 scenes: about 3 minutes on 2 idle CPU cores, estimated from per-reset
timings; 12 minutes measured on 2 cores shared with ~8 other jobs), built once, and
cached under ``$ATT_CACHE_DIR/bootstrap/<key>/`` where the key hashes the recipe and the checkpoint, so a
changed recipe or backbone builds a new one. Concurrent builders wait on a lock file instead of racing.

``python -m tools.bootstrap [--checkpoint DIR]`` builds it and prints where it is.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from att_wire.options import OptionParser, add_dataclass_arguments, dataclass_from_args
from services.common.config import cache_dir

logger = logging.getLogger(__name__)

# Bump when the recipe changes in a way the spec does not capture, so caches rebuild.
BOOTSTRAP_VERSION = 1
BOOTSTRAP_NOTE = "bootstrap: labelled by source, not by outcome"
BUNDLE_DIR = "bundle"
DATASET_FILE = "dataset.npz"


@dataclass(frozen=True)
class BootstrapSpec:
    """What the bootstrap is calibrated on. Base scenes are Act (success=1); shift variants are Abstain (0)."""

    suites: tuple[str, ...] = field(
        default=("libero_spatial", "libero_object"), metadata={"help": "LIBERO suites to draw tasks from"}
    )
    shift_variants: tuple[str, ...] = field(
        default=("swap", "task"),
        metadata={"help": "LIBERO-PRO variants labelled Abstain (position, task shifts)"},
    )
    base_tasks: int = field(
        default=2, metadata={"help": "first N tasks of each suite's base variant (Act rows)"}
    )
    shift_tasks: int = field(
        default=1, metadata={"help": "first N tasks of each shift variant (Abstain rows)"}
    )
    base_init_states: int = field(
        default=5, metadata={"help": "init states per base task (Act rows: the GMM is fitted on these)"}
    )
    shift_init_states: int = field(
        default=5, metadata={"help": "init states per shifted task (Abstain rows)"}
    )
    image_size: int = field(
        default=0,
        metadata={
            "help": "rendered camera height = width, pixels; 0 = the backbone's input size (what the stack's "
            "gateway accepts, so live frames and bootstrap frames look alike)"
        },
    )
    settle_steps: int = field(default=10, metadata={"help": "no-op steps after loading an init state"})
    config: str = field(default="gmm_fused", metadata={"help": "detector configuration to calibrate"})
    seed: int = field(default=0, metadata={"help": "seed for the env and the calibration"})

    def __post_init__(self) -> None:
        if not self.suites:
            raise ValueError("suites: need at least one suite")
        if not self.shift_variants:
            raise ValueError("shift_variants: need at least one Abstain variant")
        if "base" in self.shift_variants:
            raise ValueError("shift_variants: 'base' is the Act source and cannot also be an Abstain source")
        for name in ("base_tasks", "shift_tasks", "base_init_states", "shift_init_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.image_size != 0 and not 16 <= self.image_size <= 1024:
            raise ValueError(
                f"image_size: must be 0 (the backbone's) or in [16, 1024], got {self.image_size}"
            )
        if self.settle_steps < 0:
            raise ValueError(f"settle_steps: must be >= 0, got {self.settle_steps}")

    def sources(self) -> list[tuple[str, str, int, int]]:
        """(suite, variant, tasks, init states per task) in build order, base first.

        Building a LIBERO scene costs more than re-initialising it, so rows come from few tasks, several init
        states each; base gets more tasks than each shift (the Act rows are what the GMM is fitted on).
        """
        out = [(suite, "base", self.base_tasks, self.base_init_states) for suite in self.suites]
        out += [
            (suite, variant, self.shift_tasks, self.shift_init_states)
            for suite in self.suites
            for variant in self.shift_variants
        ]
        return out


def label_for_variant(variant: str) -> int:
    """The source label: 1 (success -> Act) for LIBERO base scenes, 0 (failure -> Abstain) for shifts."""
    return 1 if variant == "base" else 0


def _checkpoint_fingerprint(checkpoint: Path) -> str:
    """sha256 over the checkpoint's small config files and the sizes of its weights (fast, content-sensitive)."""
    digest = hashlib.sha256()
    root = checkpoint.resolve()
    # The fixture marker sits one level up for the tiny checkpoints (policy/ + vlm/ + fixture.json).
    roots = [root, root.parent] if (root.parent / "fixture.json").exists() else [root]
    for base in roots:
        for path in sorted(base.rglob("*")):
            if not path.is_file():
                continue
            rel = str(path.relative_to(base))
            digest.update(rel.encode())
            if path.suffix in (".json", ".txt", ".model") and path.stat().st_size < 4 * 1024 * 1024:
                digest.update(path.read_bytes())
            else:
                digest.update(str(path.stat().st_size).encode())
                with path.open("rb") as handle:
                    digest.update(handle.read(1 << 16))
    return digest.hexdigest()


def cache_key(spec: BootstrapSpec, checkpoint: Path) -> str:
    recipe = {
        "version": BOOTSTRAP_VERSION,
        "spec": dataclasses.asdict(spec),
        "checkpoint": _checkpoint_fingerprint(checkpoint),
    }
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


# ---------------------------------------------------------------------------------------------------------------
# Steps


@dataclass
class FirstFrames:
    """Rendered first observations with their source."""

    observations: list[dict[str, Any]]
    suite: list[str]
    variant: list[str]
    episode_id: list[str]


def render_first_frames(spec: BootstrapSpec, image_size: int, *, progress: bool = True) -> FirstFrames:
    """First observation after reset of each (task, init state) of the spec's sources, via LiberoEpisodeEnv."""
    from tqdm import tqdm

    from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks

    os.environ.setdefault("MUJOCO_GL", "egl")
    jobs = []
    for suite, variant, n_tasks, n_init in spec.sources():
        tasks = list_tasks(suite, variant)[:n_tasks]
        if not tasks:
            raise ValueError(f"suites: {suite} ({variant}) has no tasks")
        for task in tasks:
            jobs.append((task, min(n_init, task.n_init_states)))
    frames = FirstFrames([], [], [], [])
    bar = tqdm(
        total=sum(n for _, n in jobs),
        desc="bootstrap: LIBERO first frames",
        unit="frame",
        disable=not progress,
    )
    try:
        for task, n_init in jobs:
            # No hard reset: the scene is rebuilt once per task, then only re-initialised (a few x faster).
            with LiberoEpisodeEnv(
                task,
                render=True,
                image_size=image_size,
                seed=spec.seed,
                settle_steps=spec.settle_steps,
                hard_reset=False,
            ) as env:
                for index in range(n_init):
                    frames.observations.append(env.reset(index))
                    frames.suite.append(task.suite)
                    frames.variant.append(task.variant)
                    frames.episode_id.append(f"bootstrap/{task.benchmark}/task{task.task_id}/init{index}")
                    bar.update(1)
    finally:
        bar.close()
    return frames


def embed_frames(backbone: Any, frames: FirstFrames, batch_size: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(z_vis, z_text) float32 of every frame, through the backbone's own embedding path."""
    from att_wire.observation import DecodedObservation

    vis, text = [], []
    for start in range(0, len(frames.observations), batch_size):
        batch = [
            DecodedObservation(images=dict(o["images"]), state=o["state"], instruction=o["instruction"])
            for o in frames.observations[start : start + batch_size]
        ]
        z_vis, z_text = backbone.embed(batch)
        vis.append(np.asarray(z_vis, dtype=np.float32))
        text.append(np.asarray(z_text, dtype=np.float32))
    return np.concatenate(vis), np.concatenate(text)


def _backbone_info(backbone: Any) -> dict[str, Any]:
    info = backbone.info
    if dataclasses.is_dataclass(info):
        return dataclasses.asdict(info)  # type: ignore[arg-type]
    return dict(info)


def _backbone_image_size(info: dict[str, Any]) -> int:
    """The square frame size the backbone takes (LIBERO renders square cameras); 256 when it takes any size."""
    height, width = int(info.get("image_height") or 0), int(info.get("image_width") or 0)
    if not height or not width:
        return 256
    if height != width:
        raise ValueError(f"image_size: the backbone takes {height}x{width} frames; give a square image_size")
    return height


def check_libero_cameras(info: dict[str, Any], checkpoint: Path) -> None:
    """The bootstrap renders LIBERO's cameras: refuses (before minutes of rendering) a backbone taking others."""
    from clients.sim.libero_env import CAMERAS

    missing = [c for c in info.get("cameras") or () if c not in CAMERAS]
    if missing:
        raise ValueError(
            f"checkpoint: {checkpoint} takes cameras {list(info['cameras'])} but LIBERO renders {list(CAMERAS)}; "
            "the bootstrap bundle needs a checkpoint with LIBERO's cameras (collect rollouts of your own instead: "
            "`att stack up --checkpoint` without --bootstrap starts in collection mode)"
        )


def build_bootstrap(
    checkpoint: Path,
    out_dir: Path,
    spec: BootstrapSpec = BootstrapSpec(),
    *,
    device: str = "cpu",
    progress: bool = True,
) -> Path:
    """Renders, embeds, calibrates and saves the bundle into ``out_dir/bundle`` (dataset in ``out_dir``)."""
    from backbone import BackboneConfig, load_backbone
    from detector import calibrate, save_dataset

    started = time.monotonic()
    backbone = load_backbone(BackboneConfig(checkpoint=str(checkpoint), device=device))
    info = _backbone_info(backbone)
    check_libero_cameras(info, checkpoint)
    image_size = spec.image_size or _backbone_image_size(info)
    frames = render_first_frames(spec, image_size, progress=progress)
    logger.info(
        "bootstrap: %d first frames (%dx%d) rendered in %.0f s",
        len(frames.observations),
        image_size,
        image_size,
        time.monotonic() - started,
    )
    z_vis, z_text = embed_frames(backbone, frames)
    outcome = np.array([label_for_variant(v) for v in frames.variant], dtype=np.int8)
    meta = {
        "backbone_id": str(info["backbone_id"]),
        "created_by": "tools.bootstrap",
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "calibration": BOOTSTRAP_NOTE,
        "labels": "LIBERO base first frames = success (Act); LIBERO-PRO "
        + ", ".join(spec.shift_variants)
        + " first frames = failure (Abstain)",
    }
    dataset_path = save_dataset(
        out_dir / DATASET_FILE,
        z_vis=z_vis,
        z_text=z_text,
        outcome=outcome,
        episode_id=np.array(frames.episode_id),
        suite=np.array(frames.suite),
        variant=np.array(frames.variant),
        meta=meta,
    )
    from detector import load_dataset

    dataset = load_dataset(dataset_path)
    bundle = calibrate(dataset, config=spec.config, seed=spec.seed)
    bundle.manifest["calibration"] = BOOTSTRAP_NOTE
    bundle.manifest["bootstrap"] = {
        "version": BOOTSTRAP_VERSION,
        "spec": dataclasses.asdict(spec),
        "image_size": image_size,
        "rows": int(len(outcome)),
        "act_rows": int(outcome.sum()),
        "abstain_rows": int(len(outcome) - outcome.sum()),
        "checkpoint": str(checkpoint),
        "note": "replace with an outcome-labelled bundle (`make demo`) before trusting its decisions",
    }
    bundle_path = out_dir / BUNDLE_DIR
    bundle.save(bundle_path)
    logger.info(
        "bootstrap bundle %s: %d rows (%d Act, %d Abstain) in %.0f s",
        bundle_path,
        len(outcome),
        int(outcome.sum()),
        int(len(outcome) - outcome.sum()),
        time.monotonic() - started,
    )
    return bundle_path


def bootstrap_dir(checkpoint: Path, cache_dir: Path, spec: BootstrapSpec = BootstrapSpec()) -> Path:
    return Path(cache_dir) / "bootstrap" / cache_key(spec, Path(checkpoint))


def is_bootstrap_manifest(manifest: dict[str, Any]) -> bool:
    return str(manifest.get("calibration", "")).startswith("bootstrap")


def bootstrap_bundle(
    checkpoint: Path,
    cache_dir: Path,
    spec: BootstrapSpec = BootstrapSpec(),
    *,
    device: str = "cpu",
    progress: bool = True,
) -> Path:
    """The cached bootstrap bundle for ``checkpoint`` (built on first use, under a lock). Returns its path."""
    root = bootstrap_dir(checkpoint, cache_dir, spec)
    done = root / "DONE"
    if done.is_file():
        return root / BUNDLE_DIR
    with _file_lock(root.parent / f"{root.name}.lock"):
        if done.is_file():  # another builder finished while we waited
            return root / BUNDLE_DIR
        logger.info("building the bootstrap bundle into %s (once; a few minutes)", root)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}-", dir=root.parent))
        try:
            build_bootstrap(checkpoint, tmp, spec, device=device, progress=progress)
            (tmp / "DONE").write_text(json.dumps({"key": root.name, "spec": dataclasses.asdict(spec)}) + "\n")
            if root.exists():
                shutil.rmtree(root)
            os.rename(tmp, root)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return root / BUNDLE_DIR


@dataclass(frozen=True)
class BootstrapOptions:
    """`python -m tools.bootstrap`: which checkpoint, which cache, on what device."""

    checkpoint: str = field(
        default="", metadata={"help": "backbone checkpoint", "default_text": "the offline tiny SmolVLA"}
    )
    cache_dir: str = field(
        default="", metadata={"help": "cache folder", "default_text": "$ATT_CACHE_DIR or ./.cache"}
    )
    device: str = field(default="cpu", metadata={"help": "torch device of the backbone"})
    unless_configured: bool = field(
        default=False,
        metadata={
            "help": "do nothing when ATT_BUNDLE names a bundle (docker-compose's one-shot bootstrap service)"
        },
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = OptionParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, BootstrapOptions)
    options = dataclass_from_args(BootstrapOptions, parser.parse_args(argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if options.unless_configured and os.environ.get("ATT_BUNDLE"):
        print(f"ATT_BUNDLE={os.environ['ATT_BUNDLE']}: no bootstrap needed")
        return 0
    cache = Path(options.cache_dir) if options.cache_dir else cache_dir()
    if options.checkpoint:
        checkpoint = Path(options.checkpoint)
    else:
        from testing.checkpoints import tiny_smolvla_checkpoint

        checkpoint = tiny_smolvla_checkpoint(cache / "checkpoints")
    print(bootstrap_bundle(checkpoint, cache, device=options.device))
    return 0


if __name__ == "__main__":
    sys.exit(main())
