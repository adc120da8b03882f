"""The checkpoint and bundle the stack serves: the configured ones, else the offline defaults (built once, cached).

With no checkpoint configured, embedding and policy run the offline tiny SmolVLA (``testing.checkpoints``); with
no bundle configured, scoring and router use the outcome-labelled bundle of ``make demo`` when it exists and
otherwise the bootstrap bundle of :mod:`tools.bootstrap` (labelled by source, and saying so in its manifest).
"""

from __future__ import annotations

import json
from pathlib import Path

from services.common.config import cache_dir
from tools.stack.config import Artifacts, StackConfig


def demo_bundle_path() -> Path:
    """Where ``make demo`` leaves its outcome-labelled bundle (preferred over the bootstrap when present)."""
    return cache_dir() / "demo" / "bundle"


def resolve_checkpoint(config: StackConfig) -> str:
    """The configured checkpoint, or the offline tiny SmolVLA (built once into $ATT_CACHE_DIR/checkpoints)."""
    if config.checkpoint:
        return config.checkpoint
    from testing.checkpoints import tiny_smolvla_checkpoint

    return str(tiny_smolvla_checkpoint(cache_dir() / "checkpoints"))


def resolve_bundle(config: StackConfig, checkpoint: str, *, progress: bool = True) -> tuple[str, str]:
    """(bundle path, kind): the configured one, else demo's outcome-labelled one, else the cached bootstrap.

    A checkpoint of the user's with no bundle: the bootstrap built for it with ``config.bootstrap``, otherwise
    no bundle at all ("collection": the stack serves embedding and policy, and the gateway refuses StartEpisode
    naming the next command, until ``att bundles promote``)."""
    if config.bundle:
        return config.bundle, "configured"
    demo = demo_bundle_path()
    if not config.checkpoint and (demo / "manifest.json").exists():
        return str(demo), "demo"
    if config.checkpoint and not config.bootstrap:
        return "", "collection"
    from tools.bootstrap import bootstrap_bundle

    return str(
        bootstrap_bundle(Path(checkpoint), cache_dir(), device=config.device, progress=progress)
    ), "bootstrap"


def resolve_artifacts(config: StackConfig, *, progress: bool = True) -> Artifacts:
    """The configured checkpoint and bundle, or the offline defaults (built once and cached)."""
    checkpoint = resolve_checkpoint(config)
    bundle, kind = resolve_bundle(config, checkpoint, progress=progress)
    return Artifacts(checkpoint, bundle, kind)


def bundle_is_bootstrap(bundle: str) -> bool:
    """Whether a bundle's manifest marks it as the source-labelled bootstrap (see tools.bootstrap)."""
    from tools.bootstrap import is_bootstrap_manifest

    try:
        manifest = json.loads((Path(bundle) / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and is_bootstrap_manifest(manifest)
