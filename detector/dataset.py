"""The rollout dataset D (one ``.npz`` file, one row per rollout) and its episode-level splits.

Format (read with ``numpy.load(path, allow_pickle=False)``):

- ``z_vis`` float32 (N, Dv), ``z_text`` float32 (N, Dt): first-timestep vision / text embeddings.
- ``z_text_think`` float32 (N, Dt), optional: embedding of the Think-enriched instruction, NaN rows where none.
- ``outcome`` int8 (N,): 1 success, 0 failure.
- ``episode_id``, ``suite``, ``variant``: unicode string arrays (N,).
- ``meta_json``: 0-d unicode array holding a JSON object (backbone_id, vision_dim, text_dim, created_by, created_at).
- Per-step arrays (optional, all three or none; the monitor's, detector/monitor.py): ``steps_z_vis`` float32
  (N, T, Dv), the vision embedding at each chunk boundary; ``steps_valid`` bool (N, T), True on a prefix of each
  row (False past the episode's last entry); ``steps_t`` int32 (N, T), the env step of each entry (increasing
  over the valid prefix). ``steps_action_disagreement`` float32 (N, T), optional with them: the chunk
  disagreement at each entry, NaN where unknown. Entries past the valid prefix are ignored (write zeros).

``z_fused`` is never stored: it is always derived by :func:`fuse`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]

REQUIRED_ARRAYS = ("z_vis", "z_text", "outcome", "episode_id", "suite", "variant", "meta_json")
STEP_ARRAYS = ("steps_z_vis", "steps_valid", "steps_t")
OPTIONAL_ARRAYS = ("z_text_think", *STEP_ARRAYS, "steps_action_disagreement")


class DatasetError(ValueError):
    """A dataset file or array breaks the format; ``array`` names the offending array."""

    def __init__(self, array: str, problem: str) -> None:
        self.array = array
        self.problem = problem
        super().__init__(f"{array}: {problem}")


def unit_rows(z: npt.ArrayLike) -> F32:
    """Each row divided by its L2 norm, float32; a zero row stays zero instead of becoming NaN."""
    rows = np.asarray(z, dtype=np.float32)
    return (rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), np.float32(1e-12))).astype(
        np.float32, copy=False
    )


def fuse(z_vis: npt.ArrayLike, z_text: npt.ArrayLike) -> F32:
    """Late fusion z_fused = [z_vis / |z_vis| || z_text / |z_text|] (paper Sec. III-A), float32 (B, Dv + Dt)."""
    vis = np.asarray(z_vis, dtype=np.float32)
    text = np.asarray(z_text, dtype=np.float32)
    if vis.ndim != 2 or text.ndim != 2 or vis.shape[0] != text.shape[0]:
        raise ValueError(f"fuse: need (B, Dv) and (B, Dt) with the same B, got {vis.shape} and {text.shape}")
    return np.concatenate([unit_rows(vis), unit_rows(text)], axis=1)


@dataclass
class Dataset:
    """Rollouts of D in memory; arrays are validated by :func:`validate_dataset`."""

    z_vis: F32
    z_text: F32
    outcome: npt.NDArray[np.int8]
    episode_id: npt.NDArray[np.str_]
    suite: npt.NDArray[np.str_]
    variant: npt.NDArray[np.str_]
    meta: dict[str, Any] = field(default_factory=dict)
    z_text_think: F32 | None = None
    source_hash: str = ""
    steps_z_vis: F32 | None = None
    steps_valid: npt.NDArray[np.bool_] | None = None
    steps_t: npt.NDArray[np.int32] | None = None
    steps_action_disagreement: F32 | None = None

    def __len__(self) -> int:
        return int(self.z_vis.shape[0])

    @property
    def vision_dim(self) -> int:
        return int(self.z_vis.shape[1])

    @property
    def text_dim(self) -> int:
        return int(self.z_text.shape[1])

    @property
    def backbone_id(self) -> str:
        return str(self.meta.get("backbone_id", ""))

    @property
    def z_fused(self) -> F32:
        return fuse(self.z_vis, self.z_text)

    @property
    def has_think(self) -> npt.NDArray[np.bool_]:
        """Rows with a Think-enriched text embedding."""
        if self.z_text_think is None:
            return np.zeros(len(self), dtype=bool)
        return np.all(np.isfinite(self.z_text_think), axis=1)

    @property
    def has_steps(self) -> bool:
        """Whether the per-step arrays (the monitor's) are present."""
        return self.steps_z_vis is not None

    def step_arrays(self) -> dict[str, np.ndarray]:
        """The per-step arrays present, by file name."""
        names = (*STEP_ARRAYS, "steps_action_disagreement")
        return {name: getattr(self, name) for name in names if getattr(self, name) is not None}

    def subset(self, rows: npt.ArrayLike) -> Dataset:
        idx = np.asarray(rows)
        return Dataset(
            z_vis=self.z_vis[idx],
            z_text=self.z_text[idx],
            outcome=self.outcome[idx],
            episode_id=self.episode_id[idx],
            suite=self.suite[idx],
            variant=self.variant[idx],
            meta=dict(self.meta),
            z_text_think=None if self.z_text_think is None else self.z_text_think[idx],
            source_hash=self.source_hash,
            **{name: array[idx] for name, array in self.step_arrays().items()},
        )

    def content_hash(self) -> str:
        """sha256 over the arrays (the file hash when loaded from disk)."""
        if self.source_hash:
            return self.source_hash
        digest = hashlib.sha256()
        for array in (self.z_vis, self.z_text, self.outcome, self.episode_id, self.suite, self.variant):
            digest.update(np.ascontiguousarray(array).tobytes())
        if self.z_text_think is not None:
            digest.update(np.ascontiguousarray(self.z_text_think).tobytes())
        for array in self.step_arrays().values():
            digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()


def _check_float_matrix(
    name: str, array: np.ndarray, n_rows: int | None, allow_nan_rows: bool = False
) -> None:
    if array.dtype != np.float32:
        raise DatasetError(name, f"dtype must be float32, got {array.dtype}")
    if array.ndim != 2:
        raise DatasetError(name, f"must be 2-D (N, D), got shape {array.shape}")
    if array.shape[1] == 0:
        raise DatasetError(name, "has zero feature columns")
    if n_rows is not None and array.shape[0] != n_rows:
        raise DatasetError(name, f"has {array.shape[0]} rows but z_vis has {n_rows}")
    finite = np.isfinite(array)
    if allow_nan_rows:
        # A row is either fully finite (Think ran) or fully NaN (no Think); Inf and partial rows are errors.
        nan_rows = np.all(np.isnan(array), axis=1)
        bad = ~(np.all(finite, axis=1) | nan_rows)
        if bad.any():
            raise DatasetError(
                name,
                f"row {int(np.flatnonzero(bad)[0])} mixes NaN/Inf with values (rows must be all-finite or all-NaN)",
            )
    elif not finite.all():
        row = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise DatasetError(name, f"contains NaN or Inf (first at row {row})")


def _check_strings(name: str, array: np.ndarray, n_rows: int) -> None:
    if array.dtype.kind != "U":
        raise DatasetError(name, f"must be a unicode string array, got dtype {array.dtype}")
    if array.shape != (n_rows,):
        raise DatasetError(name, f"must have shape ({n_rows},), got {array.shape}")


def _validate_steps(ds: Dataset, n_rows: int) -> None:
    """The per-step arrays: all three core ones or none, consistent shapes, a valid prefix per row."""
    present = [name for name in STEP_ARRAYS if getattr(ds, name) is not None]
    if not present:
        if ds.steps_action_disagreement is not None:
            raise DatasetError(
                "steps_action_disagreement", f"needs the per-step arrays {', '.join(STEP_ARRAYS)}"
            )
        return
    if len(present) != len(STEP_ARRAYS):
        missing = next(name for name in STEP_ARRAYS if name not in present)
        raise DatasetError(
            missing, f"missing while {', '.join(present)} present (the per-step arrays go together)"
        )
    vis, valid, steps = ds.steps_z_vis, ds.steps_valid, ds.steps_t
    if vis is None or valid is None or steps is None:  # all present (checked above); narrows for mypy
        return
    if valid.dtype != np.bool_ or valid.ndim != 2 or valid.shape[0] != n_rows:
        raise DatasetError("steps_valid", f"must be bool (N={n_rows}, T), got {valid.dtype} {valid.shape}")
    shape = valid.shape
    if vis.dtype != np.float32 or vis.shape != (*shape, ds.vision_dim):
        raise DatasetError(
            "steps_z_vis",
            f"must be float32 {(*shape, ds.vision_dim)} (Dv as z_vis), got {vis.dtype} {vis.shape}",
        )
    if steps.dtype != np.int32 or steps.shape != shape:
        raise DatasetError("steps_t", f"must be int32 {shape}, got {steps.dtype} {steps.shape}")
    # A prefix: once False, False to the end of the row.
    if (valid[:, 1:] & ~valid[:, :-1]).any():
        row = int(np.flatnonzero((valid[:, 1:] & ~valid[:, :-1]).any(axis=1))[0])
        raise DatasetError(
            "steps_valid", f"row {row} has a valid entry after an invalid one (must be a prefix)"
        )
    if not np.isfinite(vis[valid]).all():
        raise DatasetError("steps_z_vis", "contains NaN or Inf at a valid entry")
    if (steps[valid] < 0).any():
        raise DatasetError("steps_t", "has a negative env step at a valid entry")
    rising = np.diff(steps, axis=1) > 0
    if (valid[:, 1:] & ~rising).any():
        row = int(np.flatnonzero((valid[:, 1:] & ~rising).any(axis=1))[0])
        raise DatasetError("steps_t", f"row {row} does not increase over its valid entries")
    disagreement = ds.steps_action_disagreement
    if disagreement is not None:
        if disagreement.dtype != np.float32 or disagreement.shape != shape:
            raise DatasetError(
                "steps_action_disagreement",
                f"must be float32 {shape}, got {disagreement.dtype} {disagreement.shape}",
            )
        known = disagreement[valid]
        if np.isinf(known).any() or (known[np.isfinite(known)] < 0).any():
            raise DatasetError("steps_action_disagreement", "must be >= 0 or NaN (unknown) at valid entries")


def validate_dataset(ds: Dataset) -> None:
    """Raise :class:`DatasetError` naming the first array that breaks the format."""
    _check_float_matrix("z_vis", ds.z_vis, None)
    n_rows = int(ds.z_vis.shape[0])
    if n_rows == 0:
        raise DatasetError("z_vis", "has no rows")
    _check_float_matrix("z_text", ds.z_text, n_rows)
    if ds.z_text_think is not None:
        _check_float_matrix("z_text_think", ds.z_text_think, n_rows, allow_nan_rows=True)
        if ds.z_text_think.shape[1] != ds.z_text.shape[1]:
            raise DatasetError(
                "z_text_think", f"has {ds.z_text_think.shape[1]} columns but z_text has {ds.z_text.shape[1]}"
            )
    if ds.outcome.dtype != np.int8:
        raise DatasetError("outcome", f"dtype must be int8, got {ds.outcome.dtype}")
    if ds.outcome.shape != (n_rows,):
        raise DatasetError("outcome", f"must have shape ({n_rows},), got {ds.outcome.shape}")
    if not np.isin(ds.outcome, (0, 1)).all():
        raise DatasetError(
            "outcome", f"values must be 0 or 1, got {sorted(set(np.unique(ds.outcome).tolist()))}"
        )
    for name in ("episode_id", "suite", "variant"):
        _check_strings(name, getattr(ds, name), n_rows)
    if len(np.unique(ds.episode_id)) != n_rows:
        raise DatasetError("episode_id", "values must be unique (one row per rollout)")
    for key, dim in (("vision_dim", ds.vision_dim), ("text_dim", ds.text_dim)):
        if key in ds.meta and int(ds.meta[key]) != dim:
            raise DatasetError("meta_json", f"{key}={ds.meta[key]} but the embeddings have {dim} columns")
    _validate_steps(ds, n_rows)


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_dataset(path: str | Path) -> Dataset:
    """Read and validate a dataset ``.npz``; any format violation raises :class:`DatasetError` naming the array."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("file", f"{path} does not exist")
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DatasetError("file", f"{path} is not a readable .npz: {exc}") from exc
    with npz:
        names = set(npz.files)
        for name in REQUIRED_ARRAYS:
            if name not in names:
                raise DatasetError(
                    name, f"missing from {path.name} (has: {', '.join(sorted(names)) or 'nothing'})"
                )
        arrays: dict[str, np.ndarray] = {}
        for name in (*REQUIRED_ARRAYS, *OPTIONAL_ARRAYS):
            if name not in names:
                continue
            try:
                arrays[name] = npz[name]
            except ValueError as exc:  # object arrays refuse to load without pickle
                raise DatasetError(name, f"cannot be read without pickle (object array?): {exc}") from exc
    meta_array = arrays["meta_json"]
    if meta_array.dtype.kind != "U" or meta_array.shape != ():
        raise DatasetError(
            "meta_json", f"must be a 0-d unicode array, got dtype {meta_array.dtype} shape {meta_array.shape}"
        )
    try:
        meta = json.loads(str(meta_array))
    except json.JSONDecodeError as exc:
        raise DatasetError("meta_json", f"is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise DatasetError("meta_json", f"must hold a JSON object, got {type(meta).__name__}")
    ds = Dataset(
        z_vis=arrays["z_vis"],
        z_text=arrays["z_text"],
        outcome=arrays["outcome"],
        episode_id=arrays["episode_id"],
        suite=arrays["suite"],
        variant=arrays["variant"],
        meta=meta,
        z_text_think=arrays.get("z_text_think"),
        source_hash=_file_sha256(path),
        **{name: arrays[name] for name in OPTIONAL_ARRAYS[1:] if name in arrays},
    )
    validate_dataset(ds)
    logger.info("loaded %s: %d rollouts, Dv=%d, Dt=%d", path, len(ds), ds.vision_dim, ds.text_dim)
    return ds


def save_dataset(
    path: str | Path,
    *,
    z_vis: npt.ArrayLike,
    z_text: npt.ArrayLike,
    outcome: npt.ArrayLike,
    episode_id: npt.ArrayLike,
    suite: npt.ArrayLike,
    variant: npt.ArrayLike,
    meta: Mapping[str, Any] | None = None,
    z_text_think: npt.ArrayLike | None = None,
    steps: Mapping[str, npt.ArrayLike] | None = None,
) -> Path:
    """Validate and write a dataset ``.npz`` (compressed); ``meta`` gets vision_dim / text_dim filled in.

    ``steps`` holds the optional per-step arrays by name (``steps_z_vis``, ``steps_valid``, ``steps_t`` and
    optionally ``steps_action_disagreement``).
    """
    step_arrays = {name: np.asarray(value) for name, value in dict(steps or {}).items()}
    unknown = sorted(set(step_arrays) - set(OPTIONAL_ARRAYS[1:]))
    if unknown:
        raise DatasetError(unknown[0], f"is not a per-step array ({', '.join(OPTIONAL_ARRAYS[1:])})")
    vis = np.asarray(z_vis)
    text = np.asarray(z_text)
    meta_full = {"vision_dim": int(vis.shape[-1]), "text_dim": int(text.shape[-1]), **dict(meta or {})}
    ds = Dataset(
        z_vis=vis,
        z_text=text,
        outcome=np.asarray(outcome),
        episode_id=np.asarray(episode_id),
        suite=np.asarray(suite),
        variant=np.asarray(variant),
        meta=meta_full,
        z_text_think=None if z_text_think is None else np.asarray(z_text_think),
        steps_z_vis=step_arrays.get("steps_z_vis"),
        steps_valid=step_arrays.get("steps_valid"),
        steps_t=step_arrays.get("steps_t"),
        steps_action_disagreement=step_arrays.get("steps_action_disagreement"),
    )
    validate_dataset(ds)
    arrays: dict[str, np.ndarray] = {
        "z_vis": ds.z_vis,
        "z_text": ds.z_text,
        "outcome": ds.outcome,
        "episode_id": ds.episode_id,
        "suite": ds.suite,
        "variant": ds.variant,
        "meta_json": np.array(json.dumps(meta_full, sort_keys=True)),
    }
    if ds.z_text_think is not None:
        arrays["z_text_think"] = ds.z_text_think
    arrays.update(ds.step_arrays())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
    return path


@dataclass(frozen=True)
class Splits:
    """Row indices of the detector / MLP / validation partitions (disjoint, one row per episode)."""

    detector: npt.NDArray[np.int64]
    mlp: npt.NDArray[np.int64]
    validation: npt.NDArray[np.int64]


def split_dataset(
    outcome: npt.ArrayLike, seed: int, fractions: tuple[float, float, float] = (0.5, 0.25, 0.25)
) -> Splits:
    """Seeded 50/25/25 split stratified by outcome (each row is one episode, so this is episode-level)."""
    labels = np.asarray(outcome)
    if abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) <= 0:
        raise ValueError(f"fractions must be positive and sum to 1, got {fractions}")
    rng = np.random.default_rng(seed)
    parts: list[list[np.ndarray]] = [[], [], []]
    for value in (0, 1):
        rows = np.flatnonzero(labels == value)
        rng.shuffle(rows)
        n_det = int(round(fractions[0] * len(rows)))
        n_mlp = int(round(fractions[1] * len(rows)))
        parts[0].append(rows[:n_det])
        parts[1].append(rows[n_det : n_det + n_mlp])
        parts[2].append(rows[n_det + n_mlp :])
    detector, mlp, validation = (np.sort(np.concatenate(p)).astype(np.int64) for p in parts)
    return Splits(detector=detector, mlp=mlp, validation=validation)
