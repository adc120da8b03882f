"""Offline random-weight checkpoints, built once into a cache: tiny SmolVLA and pi0 for tests, full-size SmolVLA.

Each kind is built by its module (testing/checkpoints/smolvla.py, testing/checkpoints/pi0.py) into
``<cache>/<kind>-v<FIXTURE_VERSION>/`` with a ``fixture.json`` marker next to ``policy/``; the backbone reads the
marker for a backbone id that does not depend on where the cache lives. ``att fixtures`` and
scripts/make_tiny_checkpoints.py call :func:`main`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from att_wire.options import add_dataclass_arguments, dataclass_from_args
from services.common.config import cache_dir
from testing.checkpoints.pi0 import build_tiny_pi0
from testing.checkpoints.smolvla import build_full_smolvla, build_tiny_smolvla

logger = logging.getLogger(__name__)

# Bump when the fixture layout or architecture changes so cached copies are rebuilt.
FIXTURE_VERSION = 1

_BUILDERS = {
    "tiny_smolvla": build_tiny_smolvla,
    "full_smolvla": build_full_smolvla,
    "tiny_pi0": build_tiny_pi0,
}


def cached_checkpoint(kind: str, cache_dir: Path | str) -> Path:
    """Builds checkpoint ``kind`` once into ``cache_dir`` and returns its policy directory.

    Safe against concurrent builders: each builds into a private temporary directory, then renames it in.
    """
    from backbone.base import FIXTURE_MARKER

    if kind not in _BUILDERS:
        raise ValueError(f"kind must be one of {sorted(_BUILDERS)}, got {kind!r}")
    root = Path(cache_dir) / f"{kind}-v{FIXTURE_VERSION}"
    if (root / FIXTURE_MARKER).is_file():
        return root / "policy"
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{kind}-", dir=cache_dir))
    try:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        _BUILDERS[kind](tmp)
        (tmp / FIXTURE_MARKER).write_text(json.dumps({"kind": kind, "version": FIXTURE_VERSION}))
        # The policy config stores the absolute vlm path; rewrite it for the final location.
        _relocate(tmp, root)
        try:
            os.rename(tmp, root)
        except OSError:
            if not (root / FIXTURE_MARKER).is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root / "policy"


def _relocate(tmp: Path, root: Path) -> None:
    """Rewrites absolute paths to ``tmp`` inside the JSON configs so they point at ``root``."""
    old, new = str(tmp.resolve()), str(root.resolve())
    for path in (tmp / "policy").glob("*.json"):
        text = path.read_text()
        if old in text:
            path.write_text(text.replace(old, new))


def tiny_smolvla_checkpoint(cache_dir: Path | str) -> Path:
    """The cached tiny SmolVLA policy directory (built on first use). Used by tests and the local stack."""
    return cached_checkpoint("tiny_smolvla", cache_dir)


def tiny_pi0_checkpoint(cache_dir: Path | str) -> Path:
    return cached_checkpoint("tiny_pi0", cache_dir)


def default_cache_dir() -> Path:
    return cache_dir() / "checkpoints"


@dataclass(frozen=True)
class FixturesOptions:
    """`att fixtures`: which checkpoints to build, and where."""

    kinds: tuple[str, ...] = field(
        default=("tiny_smolvla",),
        metadata={"help": "which checkpoints to build", "positional": True, "choices": sorted(_BUILDERS)},
    )
    out: str = field(
        default="", metadata={"help": "cache directory", "default_text": "$ATT_CACHE_DIR/checkpoints"}
    )


def main(args: argparse.Namespace) -> int:
    options = dataclass_from_args(FixturesOptions, args)
    out = Path(options.out) if options.out else default_cache_dir()
    for kind in options.kinds:
        policy_dir = cached_checkpoint(kind, out)
        print(f"{kind}: {policy_dir}")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, FixturesOptions)


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Adds `att fixtures`."""
    parser = subparsers.add_parser("fixtures", help="build offline random-weight SmolVLA / pi0 checkpoints")
    add_arguments(parser)
    parser.set_defaults(func=main)
