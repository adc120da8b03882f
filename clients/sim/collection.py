"""Rollout collection: the episodes' stored first-timestep embeddings as the detector's dataset file
(``detector.save_dataset``)."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from att_wire.frames import UNKNOWN
from clients.sim.records import EpisodeRecord, RunnerError

logger = logging.getLogger(__name__)


@dataclass
class CollectionSummary:
    path: Path | None
    rows: int
    skipped_errored: int
    skipped_abstained: int
    skipped_missing: int
    think_rows: int = 0  # rows with z_text_think (Think parsed, offline or in the routed run)
    think_unparsed: int = 0  # rows whose offline Think ran and did not parse (no z_text_think)


STEP_FILES = ("steps_z_vis", "steps_t", "steps_action_disagreement")


class StepTrace:
    """One episode's per-step arrays for D (the monitor's, detector/dataset.py): z_vis at each chunk boundary,
    its env step and the chunk disagreement (detector.monitor.chunk_disagreement), NaN where unknown.

    The first boundary is the first frame (its z_vis from the first-timestep Embed); later ones are Embed
    calls on the frame each new chunk was asked for: a vision pass per chunk, in collection only (a serving
    gateway's monitor takes z_vis from the policy's own pass). ``seconds`` is their time, kept out of T_inf.
    """

    def __init__(self, first_z_vis: np.ndarray) -> None:
        self.z_vis = [np.asarray(first_z_vis, np.float32).reshape(-1)]
        self.t = [0]
        self.disagreement = [float("nan")]
        self.seconds = 0.0

    def add(self, z_vis: np.ndarray, t: int, previous: np.ndarray, executed: int, new: np.ndarray) -> None:
        from detector.monitor import chunk_disagreement

        self.z_vis.append(np.asarray(z_vis, np.float32).reshape(-1))
        self.t.append(int(t))
        self.disagreement.append(chunk_disagreement(previous, executed, new))

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "steps_z_vis": np.stack(self.z_vis).astype(np.float32),
            "steps_t": np.asarray(self.t, np.int32),
            "steps_action_disagreement": np.asarray(self.disagreement, np.float32),
        }


def _step_arrays(traces: list[dict[str, np.ndarray] | None], dim: int) -> dict[str, np.ndarray] | None:
    """The dataset's steps_* arrays, padded to the longest trace (rows without one: no valid entry)."""
    if not any(t is not None for t in traces):
        return None
    length = max(int(t["steps_t"].shape[0]) for t in traces if t is not None)
    out = {
        "steps_z_vis": np.zeros((len(traces), length, dim), np.float32),
        "steps_valid": np.zeros((len(traces), length), bool),
        "steps_t": np.zeros((len(traces), length), np.int32),
        "steps_action_disagreement": np.full((len(traces), length), np.nan, np.float32),
    }
    for i, trace in enumerate(traces):
        if trace is None:
            continue
        n = int(trace["steps_t"].shape[0])
        out["steps_z_vis"][i, :n] = trace["steps_z_vis"]
        out["steps_valid"][i, :n] = True
        out["steps_t"][i, :n] = trace["steps_t"]
        out["steps_action_disagreement"][i, :n] = trace["steps_action_disagreement"]
    return out


def write_collection(
    records: Iterable[EpisodeRecord],
    cache_path: str | Path,
    out_path: str | Path,
    *,
    include_abstained: bool = False,
    meta: dict[str, Any] | None = None,
) -> CollectionSummary:
    """The detector's dataset D from the episodes' stored embeddings (``detector.save_dataset``).

    One row per executed rollout with its real outcome. Abstained routed episodes never ran, so their outcome
    is unknown: they are left out unless ``include_abstained`` (then as failures). Errored episodes are left out.
    """
    from detector.dataset import save_dataset

    base = Path(cache_path).parent
    rows: dict[str, list[Any]] = {
        k: []
        for k in ("z_vis", "z_text", "z_text_think", "outcome", "episode_id", "suite", "variant", "steps")
    }
    skipped = {"errored": 0, "abstained": 0, "missing": 0}
    think_unparsed = 0
    any_think = False
    backbones: set[str] = set()
    frames: set[tuple[str, tuple[tuple[str, str], ...]]] = set()
    for rec in records:
        if rec.errored:
            skipped["errored"] += 1
            continue
        if rec.decision == "abstain" and not include_abstained:
            skipped["abstained"] += 1
            continue
        if not rec.embedding_file or not (base / rec.embedding_file).is_file():
            skipped["missing"] += 1
            continue
        with np.load(base / rec.embedding_file, allow_pickle=False) as npz:
            z_vis = np.asarray(npz["z_vis"], np.float32).reshape(-1)
            z_text = np.asarray(npz["z_text"], np.float32).reshape(-1)
            z_think = (
                np.asarray(npz["z_text_think"], np.float32).reshape(-1) if "z_text_think" in npz else None
            )
            steps = {k: np.asarray(npz[k]) for k in STEP_FILES} if "steps_z_vis" in npz else None
        rows["steps"].append(steps)
        any_think |= z_think is not None
        think_unparsed += int(z_think is None and bool(rec.think_offline))
        backbones.add(rec.backbone_id)
        frames.add((rec.frame_encoding or UNKNOWN, tuple(sorted(rec.frame_sizes.items()))))
        rows["z_vis"].append(z_vis)
        rows["z_text"].append(z_text)
        rows["z_text_think"].append(z_think)
        rows["outcome"].append(1 if rec.success else 0)
        rows["episode_id"].append(rec.key)
        rows["suite"].append(rec.suite)
        rows["variant"].append(rec.variant)
    n = len(rows["outcome"])
    summary = CollectionSummary(
        None,
        n,
        skipped["errored"],
        skipped["abstained"],
        skipped["missing"],
        think_rows=sum(z is not None for z in rows["z_text_think"]),
        think_unparsed=think_unparsed,
    )
    if n == 0:
        logger.warning("no rollout with embeddings to collect; %s not written", out_path)
        return summary
    dt = rows["z_text"][0].shape[0]
    think = None
    if any_think:
        think = np.full((n, dt), np.nan, dtype=np.float32)
        for i, z in enumerate(rows["z_text_think"]):
            if z is not None:
                think[i] = z
    if len(backbones - {""}) > 1:
        raise RunnerError(
            f"backbone_id: the episodes were embedded by different backbones {sorted(backbones)}"
        )
    backbone = next(iter(backbones - {""}), "")
    if len(frames) > 1:  # a bundle is calibrated on one kind of frame: the one its manifest says it serves
        raise RunnerError(
            "frame_encoding: the episodes were embedded from different frames "
            f"{[(label, dict(sizes)) for label, sizes in sorted(frames)]}; collect into a fresh --report"
        )
    encoding, sizes = next(iter(frames))
    full_meta = {
        "created_by": "clients.sim",
        "backbone_id": backbone,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "embedding_source": "Embedding.Embed on the first observation",
        "frame_encoding": encoding,
        "frame_sizes": dict(sizes) if encoding != UNKNOWN else UNKNOWN,
        **(meta or {}),
    }
    summary.path = save_dataset(
        out_path,
        z_vis=np.stack(rows["z_vis"]).astype(np.float32),
        z_text=np.stack(rows["z_text"]).astype(np.float32),
        z_text_think=think,
        outcome=np.asarray(rows["outcome"], dtype=np.int8),
        episode_id=np.asarray(rows["episode_id"], dtype=np.str_),
        suite=np.asarray(rows["suite"], dtype=np.str_),
        variant=np.asarray(rows["variant"], dtype=np.str_),
        meta=full_meta,
        steps=_step_arrays(rows["steps"], rows["z_vis"][0].shape[0]),
    )
    return summary
