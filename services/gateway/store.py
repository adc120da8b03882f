"""The append-only episode store: one small ``.npz`` per ended episode, exported as the detector's dataset.

Each EndEpisode of an acted episode writes one shard (temporary file, fsync, atomic rename, fsync of the
directory), never modified afterwards, so a crash or a power cut can lose at most the episode being written
(whose EndEpisode was not yet acknowledged) and readers never see half a file. Temporary files a crash left
behind are removed when the store opens. A write that fails (disk full, read-only, the directory gone) raises
``StoreWriteError`` and leaves no file: the gateway then answers ``recorded=false`` with the reason.
``export`` gathers the shards into the rollout dataset format of ``detector.dataset`` (via
``save_dataset``), ready for the next calibration. No pickle: string arrays and a JSON string only.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from att_wire.options import add_dataclass_arguments, dataclass_from_args

logger = logging.getLogger(__name__)

SHARD_SUFFIX = ".npz"
STEP_KEYS = ("steps_z_vis", "steps_t", "steps_action_disagreement")
TMP_PREFIX = ".tmp-"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


@dataclass
class EpisodeRecord:
    """One ended episode: its first-timestep embeddings, its outcome and how it was routed."""

    episode_id: str
    z_vis: np.ndarray  # float32 (Dv,)
    z_text: np.ndarray  # float32 (Dt,)
    success: bool
    z_text_think: np.ndarray | None = None  # float32 (Dt,) when Think produced an enriched instruction
    decision: str = ""
    initial_decision: str = ""
    bundle_id: str = ""
    backbone_id: str = ""
    instruction: str = ""
    enriched_instruction: str = ""
    steps: int = 0
    tags: Mapping[str, str] = field(default_factory=dict)
    started_at: float = 0.0
    ended_at: float = 0.0
    frame_encoding: str = ""  # raw, jpeg, png (a JPEG's quality is not in its bytes) or mixed
    # The run-time monitor's trace, when one watched the episode: z_vis (T, Dv) at each chunk boundary (the
    # first frame's included), the env step of each (T,) and the chunk disagreement (T,), NaN where unknown.
    steps_z_vis: np.ndarray | None = None
    steps_t: np.ndarray | None = None
    steps_action_disagreement: np.ndarray | None = None


class StoreWriteError(OSError):
    """A shard could not be written (nothing of it is left in the store)."""


class EpisodeStore:
    """Shards under ``directory``; ``append`` from any thread, ``export`` to a dataset file."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        # Only a writer killed between mkstemp and rename leaves one; no writer of this store runs yet.
        for stale in self.directory.glob(f"{TMP_PREFIX}*"):
            logger.warning("episode store: removing %s, left by an interrupted write", stale)
            stale.unlink(missing_ok=True)

    def append(self, record: EpisodeRecord) -> Path:
        z_vis = np.asarray(record.z_vis, dtype=np.float32).reshape(-1)
        z_text = np.asarray(record.z_text, dtype=np.float32).reshape(-1)
        if record.z_text_think is None:
            z_think = np.full_like(z_text, np.nan)
        else:
            z_think = np.asarray(record.z_text_think, dtype=np.float32).reshape(-1)
            if z_think.shape != z_text.shape:
                raise ValueError(f"z_text_think: shape {z_think.shape} differs from z_text's {z_text.shape}")
        info = {
            "decision": record.decision,
            "initial_decision": record.initial_decision,
            "bundle_id": record.bundle_id,
            "backbone_id": record.backbone_id,
            "instruction": record.instruction,
            "enriched_instruction": record.enriched_instruction,
            "steps": int(record.steps),
            "tags": dict(record.tags),
            "started_at": record.started_at,
            "ended_at": record.ended_at,
            "frame_encoding": record.frame_encoding,
        }
        arrays = {
            "episode_id": np.array(record.episode_id),
            "z_vis": z_vis,
            "z_text": z_text,
            "z_text_think": z_think,
            "outcome": np.array(1 if record.success else 0, dtype=np.int8),
            "info_json": np.array(json.dumps(info, sort_keys=True)),
        }
        if record.steps_z_vis is not None:
            steps_z_vis = np.asarray(record.steps_z_vis, dtype=np.float32).reshape(-1, z_vis.size)
            n = steps_z_vis.shape[0]
            arrays["steps_z_vis"] = steps_z_vis
            arrays["steps_t"] = np.asarray(record.steps_t, dtype=np.int32).reshape(n)
            disagreement = record.steps_action_disagreement
            arrays["steps_action_disagreement"] = (
                np.full(n, np.nan, np.float32)
                if disagreement is None
                else np.asarray(disagreement, dtype=np.float32).reshape(n)
            )
        name = f"{time.time_ns():020d}-{_SAFE.sub('_', record.episode_id)}{SHARD_SUFFIX}"
        try:
            return self._write(name, arrays)
        except OSError as exc:
            raise StoreWriteError(
                exc.errno, f"episode store {self.directory}: shard not written: {exc.strerror or exc}"
            ) from exc

    def _write(self, name: str, arrays: Mapping[str, np.ndarray]) -> Path:
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=TMP_PREFIX, suffix=SHARD_SUFFIX)
        try:
            with os.fdopen(fd, "wb") as handle:
                np.savez(handle, **arrays)  # type: ignore[arg-type]
                handle.flush()
                os.fsync(handle.fileno())
            final = self.directory / name
            os.replace(tmp, final)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        # The rename itself is durable only once the directory is.
        dir_fd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return final

    def shards(self) -> list[Path]:
        return sorted(p for p in self.directory.glob(f"*{SHARD_SUFFIX}") if not p.name.startswith(TMP_PREFIX))

    def records(self) -> Iterator[dict[str, Any]]:
        """Every shard as a dict (arrays plus the decoded info), oldest first."""
        for path in self.shards():
            with np.load(path, allow_pickle=False) as npz:
                row = {key: npz[key] for key in npz.files}
            info = json.loads(str(row.pop("info_json")))
            yield {
                "episode_id": str(row["episode_id"]),
                "z_vis": row["z_vis"],
                "z_text": row["z_text"],
                "z_text_think": row["z_text_think"],
                "outcome": int(row["outcome"]),
                **{key: row[key] for key in STEP_KEYS if key in row},
                **info,
            }

    def __len__(self) -> int:
        return len(self.shards())

    def export(self, path: str | Path, *, backbone_id: str | None = None) -> Path:
        """Writes the detector dataset (``detector.dataset`` format) of all shards of one backbone.

        Shards of several backbones cannot share a dataset: pass ``backbone_id`` to pick one.
        """
        from detector.dataset import save_dataset

        rows = list(self.records())
        if backbone_id is not None:
            rows = [r for r in rows if r["backbone_id"] == backbone_id]
        if not rows:
            raise ValueError(
                f"store: no recorded episodes in {self.directory}"
                + (f" for {backbone_id!r}" if backbone_id else "")
            )
        backbones = sorted({r["backbone_id"] for r in rows})
        if len(backbones) > 1:
            raise ValueError(
                f"backbone_id: the store mixes backbones {backbones}; pass backbone_id to pick one"
            )
        tags = [r.get("tags", {}) for r in rows]
        # What a recalibrated bundle's manifest says it was embedded from: the one kind of every episode, or
        # unknown (older shards, or episodes sent in several encodings).
        kinds = {r.get("frame_encoding") or "" for r in rows}
        frame_encoding = kinds.pop() if len(kinds) == 1 and "" not in kinds and "mixed" not in kinds else ""
        return save_dataset(
            path,
            steps=_step_arrays(rows),
            z_vis=np.stack([r["z_vis"] for r in rows]).astype(np.float32),
            z_text=np.stack([r["z_text"] for r in rows]).astype(np.float32),
            z_text_think=np.stack([r["z_text_think"] for r in rows]).astype(np.float32),
            outcome=np.array([r["outcome"] for r in rows], dtype=np.int8),
            episode_id=np.array([r["episode_id"] for r in rows], dtype=str),
            suite=np.array([t.get("suite", "") for t in tags], dtype=str),
            variant=np.array([t.get("variant", "") for t in tags], dtype=str),
            meta={
                "backbone_id": backbones[0],
                "created_by": "gateway episode store",
                "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "source": str(self.directory),
                "bundle_ids": sorted({r["bundle_id"] for r in rows}),
                **({"frame_encoding": frame_encoding} if frame_encoding else {}),
            },
        )


def _step_arrays(rows: list[dict[str, Any]]) -> dict[str, np.ndarray] | None:
    """The dataset's per-step arrays from the shards that have a monitor trace (others: no valid entry)."""
    traced = [r for r in rows if "steps_z_vis" in r]
    if not traced:
        return None
    length = max(int(r["steps_z_vis"].shape[0]) for r in traced)
    dim = int(traced[0]["steps_z_vis"].shape[1])
    z_vis = np.zeros((len(rows), length, dim), np.float32)
    valid = np.zeros((len(rows), length), bool)
    steps_t = np.zeros((len(rows), length), np.int32)
    disagreement = np.full((len(rows), length), np.nan, np.float32)
    for i, r in enumerate(rows):
        if "steps_z_vis" not in r:
            continue
        n = int(r["steps_z_vis"].shape[0])
        z_vis[i, :n], valid[i, :n], steps_t[i, :n] = r["steps_z_vis"], True, r["steps_t"]
        disagreement[i, :n] = r["steps_action_disagreement"]
    return {
        "steps_z_vis": z_vis,
        "steps_valid": valid,
        "steps_t": steps_t,
        "steps_action_disagreement": disagreement,
    }


@dataclass(frozen=True)
class ExportOptions:
    """`att episodes export`: which store, which file, which backbone's episodes."""

    store: str = field(metadata={"help": "the gateway's --episode-store directory"})
    out: str = field(metadata={"help": "dataset file to write"})
    backbone_id: str | None = field(
        default=None,
        metadata={"help": "keep only episodes of this backbone", "default_text": "every backbone's"},
    )


def register(subparsers: Any) -> argparse.ArgumentParser:
    """`att episodes export --store DIR --out FILE [--backbone-id ID]` (tools/cli.py convention)."""
    parser = subparsers.add_parser("episodes", help="the gateway's recorded episodes")
    sub = parser.add_subparsers(dest="episodes_command", required=True)
    export = sub.add_parser("export", help="write the recorded episodes as a detector dataset (.npz)")
    add_dataclass_arguments(export, ExportOptions)
    parser.set_defaults(func=main)
    return parser


add_parser = register


def main(args: argparse.Namespace) -> int:
    options = dataclass_from_args(ExportOptions, args)
    store = EpisodeStore(options.store)
    path = store.export(options.out, backbone_id=options.backbone_id)
    print(f"wrote {path} from {len(store)} recorded episodes")
    return 0
