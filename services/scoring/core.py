"""Scoring against a calibration bundle, with atomic hot reload (no gRPC here).

A request takes one reference to the current bundle and uses it to the end, so a reload never changes the bundle
under a request in flight; reloads are serialised and swap the reference only after the new bundle has loaded and
passed the expectation check (backbone id and embedding sizes), so a bad bundle never replaces a good one.

The bundle loaded at startup is the operator's path; a reload names a bundle under the holder's root
(``services.common.paths.resolve_under``: absolute paths, ".." and symlinks out of the root are refused), and its
errors quote that name, never a path of the server.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.common.bundles import BundleMismatch, BundleMissing, NoBundle
from services.common.paths import resolve_under

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BundleExpectation:
    """What a bundle must match; None = whatever the first bundle loaded says (then pinned for reloads)."""

    backbone_id: str | None = field(
        default=None, metadata={"help": "refuse bundles of another backbone; unset = pin the first bundle's"}
    )
    vision_dim: int | None = field(default=None, metadata={"help": "expected Dv; unset = the first bundle's"})
    text_dim: int | None = field(default=None, metadata={"help": "expected Dt; unset = the first bundle's"})

    def check(self, bundle: Any, path: str) -> None:
        problems = []
        if self.backbone_id is not None and bundle.backbone_id != self.backbone_id:
            problems.append(f"backbone_id {bundle.backbone_id!r} != expected {self.backbone_id!r}")
        if self.vision_dim is not None and int(bundle.vision_dim) != self.vision_dim:
            problems.append(f"vision_dim {bundle.vision_dim} != expected {self.vision_dim}")
        if self.text_dim is not None and int(bundle.text_dim) != self.text_dim:
            problems.append(f"text_dim {bundle.text_dim} != expected {self.text_dim}")
        if problems:
            raise BundleMismatch(f"bundle {path}: " + "; ".join(problems))

    def pinned_to(self, bundle: Any) -> BundleExpectation:
        return BundleExpectation(
            backbone_id=self.backbone_id if self.backbone_id is not None else str(bundle.backbone_id),
            vision_dim=self.vision_dim if self.vision_dim is not None else int(bundle.vision_dim),
            text_dim=self.text_dim if self.text_dim is not None else int(bundle.text_dim),
        )


def load_bundle(path: str | Path, expectation: BundleExpectation, *, name: str | None = None) -> Any:
    """``detector.CalibrationBundle.load`` plus our own expectation check.

    Raises BundleMissing when there is nothing at ``path``, BundleMismatch for anything else that cannot serve
    here (not a bundle, unreadable, corrupt, another backbone). With ``name`` (a client's name under a bundle
    root) the messages say ``name`` where they would say the path.
    """
    from detector import BundleError, CalibrationBundle

    p = Path(path)
    field_name, shown = ("name", repr(name)) if name is not None else ("path", repr(str(path)))
    try:
        exists, has_manifest = p.exists(), (p / "manifest.json").is_file()
    except OSError as exc:  # e.g. a folder this process may not read
        raise BundleMismatch(f"{field_name}: {shown} cannot be read ({type(exc).__name__})") from exc
    if not str(path) or not exists:
        where = " under the bundle root" if name is not None else ""
        raise BundleMissing(f"{field_name}: no bundle {shown}{where}")
    if not has_manifest:
        raise BundleMismatch(f"{field_name}: {shown} is not a bundle (no manifest.json)")
    try:
        bundle = CalibrationBundle.load(
            p,
            backbone_id=expectation.backbone_id,
            vision_dim=expectation.vision_dim,
            text_dim=expectation.text_dim,
        )
    except BundleError as exc:
        # CalibrationBundle.load's errors name the bundle by its path already
        raise BundleMismatch(str(exc) if name is None else str(exc).replace(str(p), shown)) from exc
    except (OSError, TypeError, AttributeError, KeyError, IndexError) as exc:
        # unreadable files, or a manifest of the wrong shape that CalibrationBundle.load does not check
        raise BundleMismatch(f"{field_name}: {shown} cannot be loaded ({type(exc).__name__})") from exc
    expectation.check(bundle, str(p) if name is None else shown)
    return bundle


def bundle_info(bundle: Any, path: str) -> dict[str, Any]:
    """The BundleInfo fields of a loaded bundle."""
    from detector.bundle import manifest_frames

    manifest = getattr(bundle, "manifest", {}) or {}
    frame_encoding, frame_sizes = manifest_frames(manifest)
    return {
        "bundle_id": str(bundle.bundle_id),
        "path": path,
        "config": str(bundle.config),
        "backbone_id": str(bundle.backbone_id),
        "vision_dim": int(bundle.vision_dim),
        "text_dim": int(bundle.text_dim),
        "manifest_json": json.dumps(manifest, sort_keys=True, default=str),
        "frame_encoding": frame_encoding,
        "frame_sizes": frame_sizes,
    }


@dataclass(frozen=True)
class LoadedBundle:
    """A bundle and where it came from; replaced as a whole on reload."""

    bundle: Any
    path: str
    info: dict[str, Any] = field(hash=False)


class BundleHolder:
    """The current bundle behind one reference, swapped atomically by ``reload``.

    ``path`` (the first bundle) is the operator's; ``reload`` takes a name under ``root``. An empty ``path``
    starts in collection mode: ``current`` raises NoBundle until the first reload, whose bundle then pins the
    expectation as a startup bundle would."""

    def __init__(self, path: str | Path, expectation: BundleExpectation, root: str | Path):
        self.root = Path(root)
        self._reload_lock = threading.Lock()
        self._expectation = expectation
        self._current: LoadedBundle | None = None
        if not str(path):
            logger.warning("no bundle: collection mode until a bundle is promoted (ReloadBundle)")
            return
        bundle = load_bundle(path, expectation)
        self._expectation = expectation.pinned_to(bundle)
        self._current = LoadedBundle(bundle, str(path), bundle_info(bundle, str(path)))
        logger.info(
            "bundle %s (%s, %s) loaded from %s", bundle.bundle_id, bundle.config, bundle.backbone_id, path
        )

    @property
    def current(self) -> LoadedBundle:
        """The bundle in service; NoBundle in collection mode."""
        loaded = self._current  # one attribute read: atomic under the GIL
        if loaded is None:
            raise NoBundle()
        return loaded

    @property
    def info(self) -> dict[str, Any]:
        """The BundleInfo fields of the bundle in service; in collection mode only ``collection_mode``."""
        loaded = self._current
        return {"collection_mode": True} if loaded is None else loaded.info

    @property
    def expectation(self) -> BundleExpectation:
        return self._expectation

    def reload(self, name: str, *, validate_only: bool = False) -> LoadedBundle:
        """Loads the bundle ``name`` under ``root`` and swaps it in (``validate_only``: loads and checks it, and
        keeps the current one: phase one of a promotion). UnsafeName (a ValueError) for a name that is not a
        plain relative name or leads out of ``root``, BundleMissing, BundleMismatch. The BundleInfo path of a
        reloaded bundle is its name."""
        path = resolve_under(self.root, name, "name")
        with self._reload_lock:
            bundle = load_bundle(path, self._expectation, name=name)
            loaded = LoadedBundle(bundle, name, bundle_info(bundle, name))
            if validate_only:
                return loaded
            previous = self._current
            if previous is None:
                self._expectation = self._expectation.pinned_to(bundle)
            self._current = loaded
        logger.info(
            "bundle reloaded: %s -> %s (%s)",
            "none" if previous is None else previous.info["bundle_id"],
            loaded.info["bundle_id"],
            path,
        )
        return loaded


@dataclass(frozen=True)
class ScoreResult:
    detector_scores: np.ndarray  # float32 (B, 4), DETECTOR_NAMES order
    detector_names: tuple[str, ...]
    score_vector: np.ndarray  # float32 (B, k)
    score_vector_names: tuple[str, ...]
    bundle_id: str


class Scorer:
    """Scores embedding batches with the holder's current bundle."""

    def __init__(self, holder: BundleHolder, max_batch: int = 1024):
        self.holder = holder
        self.max_batch = max_batch

    def check_batch(self, z_vis: np.ndarray, z_text: np.ndarray) -> None:
        exp = self.holder.expectation
        if z_vis.shape[0] != z_text.shape[0]:
            raise ValueError(f"z_text: {z_text.shape[0]} rows but z_vis has {z_vis.shape[0]}")
        if z_vis.shape[0] == 0:
            raise ValueError("z_vis: empty batch")
        if z_vis.shape[0] > self.max_batch:
            raise ValueError(f"z_vis: batch of {z_vis.shape[0]} exceeds the limit of {self.max_batch}")
        if exp.vision_dim is not None and z_vis.shape[1] != exp.vision_dim:
            raise ValueError(f"z_vis: expected {exp.vision_dim} columns, got {z_vis.shape[1]}")
        if exp.text_dim is not None and z_text.shape[1] != exp.text_dim:
            raise ValueError(f"z_text: expected {exp.text_dim} columns, got {z_text.shape[1]}")

    def score(self, z_vis: np.ndarray, z_text: np.ndarray) -> ScoreResult:
        from detector import DETECTOR_NAMES

        self.check_batch(z_vis, z_text)
        loaded = self.holder.current
        bundle = loaded.bundle
        detector_scores = np.asarray(bundle.detector_scores(z_vis, z_text), dtype=np.float32)
        names = tuple(bundle.score_vector_names)
        if set(names) <= set(DETECTOR_NAMES):
            # A score configuration's u is a subset of the detector scores (Eq. 4): no need to score twice.
            score_vector = detector_scores[:, [DETECTOR_NAMES.index(n) for n in names]]
        else:  # feature baselines feed features; Table II's detector baselines (logpzo, safe_mlp) their own score
            score_vector = np.asarray(bundle.score_vector(z_vis, z_text), dtype=np.float32)
        return ScoreResult(
            detector_scores=detector_scores,
            detector_names=tuple(DETECTOR_NAMES),
            score_vector=score_vector,
            score_vector_names=names,
            bundle_id=str(bundle.bundle_id),
        )
