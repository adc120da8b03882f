"""`att recalibrate`: a candidate bundle from the last D plus the outcomes recorded since, promoted only if it is
not worse than the bundle in service on episodes neither was fitted on.

1. D' = the last dataset D (default: the one the bundle in service was calibrated on, as its manifest says) plus
   the gateway's episode store (``services.gateway.store``), deduplicated by episode id: an episode already in D
   is not added again, and an episode recorded twice in the store counts once (its latest record).
2. Held out: the in-service bundle's validation episodes (in its manifest; it was not fitted on them) and a
   seeded, outcome-stratified share (``--holdout-fraction``) of the store's new episodes (no bundle has seen
   them). The candidate is calibrated on the rest of D' with the in-service bundle's configuration.
3. Both bundles are scored on those same held-out episodes (``detector.evaluation.evaluate_rows``): the candidate
   is promoted (``att bundles promote``, to every bundle holder of the running stack) only if its balanced
   accuracy and its ROC-AUC are each at least the in-service bundle's minus its margin (``--margin-*``, default
   0: not worse). An undefined metric (a held-out set with one outcome only) refuses. ``report.json`` and
   ``report.md`` say what was compared and why it was or was not promoted, either way.

``--shadow`` runs a candidate that passed beside the one in service on live traffic first (``att bundles shadow``)
instead of promoting it.

The candidate, D' and the report land in ``--out``; the candidate is registered either way (so that ``att
bundles show`` can tell its story), promoted only when it passed.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from att_wire.options import add_dataclass_arguments, dataclass_from_args
from clients.connection import TOKEN_ENV

logger = logging.getLogger(__name__)

BINARY_METRICS = ("balanced_accuracy", "roc_auc")


@dataclass(frozen=True)
class RecalibrationSettings:
    """How the candidate is fitted and judged."""

    holdout_fraction: float = field(
        default=0.3, metadata={"help": "share of the store's new episodes held out (stratified by outcome)"}
    )
    margin_balanced_accuracy: float = field(
        default=0.0,
        metadata={"help": "the candidate may be this much below the served bundle's balanced accuracy"},
    )
    margin_roc_auc: float = field(
        default=0.0, metadata={"help": "the candidate may be this much below the served bundle's ROC-AUC"}
    )
    seed: int = field(default=0, metadata={"help": "seed of the held-out draw and of the calibration"})

    def __post_init__(self) -> None:
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction: must be in (0, 1), got {self.holdout_fraction}")
        for name in ("margin_balanced_accuracy", "margin_roc_auc"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name}: must be in [0, 1), got {getattr(self, name)}")


def new_store_records(
    records: Iterable[Mapping[str, Any]], known_ids: Iterable[str], backbone_id: str
) -> tuple[list[Mapping[str, Any]], dict[str, int]]:
    """The store's episodes to add to D: one per episode id (the latest), none already in D, this backbone's."""
    known = set(known_ids)
    latest: dict[str, Mapping[str, Any]] = {}
    counts = {"store_records": 0, "duplicates": 0, "already_in_dataset": 0, "other_backbone": 0}
    for record in records:
        counts["store_records"] += 1
        if record.get("backbone_id") and record["backbone_id"] != backbone_id:
            counts["other_backbone"] += 1
            continue
        episode_id = str(record["episode_id"])
        if episode_id in known:
            counts["already_in_dataset"] += 1
            continue
        if episode_id in latest:
            counts["duplicates"] += 1
            if float(record.get("ended_at", 0.0)) < float(latest[episode_id].get("ended_at", 0.0)):
                continue
        latest[episode_id] = record
    counts["added"] = len(latest)
    return list(latest.values()), counts


def merge(last: Any, records: list[Mapping[str, Any]], path: Path, meta: Mapping[str, Any]) -> Any:
    """D' = D's rows, then the new records' (detector dataset format), saved to ``path`` and loaded back."""
    from detector import load_dataset, save_dataset

    n_old, dt = len(last), last.text_dim
    think = np.full((n_old + len(records), dt), np.nan, dtype=np.float32)
    if last.z_text_think is not None:
        think[:n_old] = last.z_text_think
    for i, r in enumerate(records):
        think[n_old + i] = np.asarray(r["z_text_think"], np.float32).reshape(-1)
    tags = [dict(r.get("tags") or {}) for r in records]

    def stacked(name: str) -> np.ndarray:
        new = [np.asarray(r[name], np.float32).reshape(-1) for r in records]
        return np.concatenate([getattr(last, name), np.stack(new)]) if new else getattr(last, name)

    saved = save_dataset(
        path,
        z_vis=stacked("z_vis"),
        z_text=stacked("z_text"),
        z_text_think=think if np.isfinite(think).any() else None,
        outcome=np.concatenate([last.outcome, np.array([int(r["outcome"]) for r in records], np.int8)]),
        episode_id=np.concatenate(
            [last.episode_id.astype(str), np.array([str(r["episode_id"]) for r in records])]
        ),
        suite=np.concatenate(
            [last.suite.astype(str), np.array([t.get("suite", "") for t in tags], dtype=str)]
        ),
        variant=np.concatenate(
            [last.variant.astype(str), np.array([t.get("variant", "") for t in tags], dtype=str)]
        ),
        meta={**dict(last.meta), **dict(meta)},
    )
    return load_dataset(saved)


def held_out_rows(
    dataset: Any, served_validation: Iterable[str], new_ids: Iterable[str], settings: RecalibrationSettings
) -> np.ndarray:
    """Rows neither bundle is fitted on: the served bundle's validation episodes and a stratified share of the new."""
    ids = dataset.episode_id.astype(str)
    old = np.flatnonzero(np.isin(ids, list(served_validation)))
    new = np.flatnonzero(np.isin(ids, list(new_ids)))
    rng = np.random.default_rng(settings.seed)
    picked = []
    for value in (0, 1):
        rows = new[dataset.outcome[new] == value]
        rng.shuffle(rows)
        picked.append(rows[: int(math.ceil(settings.holdout_fraction * rows.size))])
    return np.unique(np.concatenate([old, *picked])).astype(np.int64)


def judge(
    served: Mapping[str, Any], candidate: Mapping[str, Any], settings: RecalibrationSettings
) -> tuple[bool, list[str]]:
    """Whether the candidate is not worse on each binary metric (within its margin), and why."""
    margins = {"balanced_accuracy": settings.margin_balanced_accuracy, "roc_auc": settings.margin_roc_auc}
    ok, reasons = True, []
    for name in BINARY_METRICS:
        old, new = served.get(name), candidate.get(name)
        if old is None or new is None:
            ok = False
            reasons.append(
                f"{name} undefined on the held-out episodes (one outcome only): cannot show not worse"
            )
            continue
        passed = new >= old - margins[name]
        ok &= passed
        reasons.append(
            f"{name} {new:.4f} vs {old:.4f} in service (margin {margins[name]:g}): {'not worse' if passed else 'WORSE'}"
        )
    return ok, reasons


def recalibrate(
    served_path: Path,
    store_records: Iterable[Mapping[str, Any]],
    out: Path,
    settings: RecalibrationSettings = RecalibrationSettings(),
    *,
    dataset_path: str | Path | None = None,
    calibrate_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Fits and judges a candidate (module docstring); writes out/{D.npz, candidate/, report.json, report.md}."""
    from detector import CalibrationBundle, calibrate, load_dataset
    from detector.evaluation import evaluate_rows

    served = CalibrationBundle.load(served_path)
    manifest = served.manifest
    dataset_path = dataset_path or (manifest.get("dataset") or {}).get("path")
    if not dataset_path or not Path(dataset_path).is_file():
        raise ValueError(
            f"dataset: the last D {dataset_path!r} is not a file (the served bundle's manifest names it); pass --dataset"
        )
    last = load_dataset(dataset_path)
    if last.backbone_id and last.backbone_id != served.backbone_id:
        raise ValueError(
            f"dataset: D is of backbone {last.backbone_id!r}, the served bundle of {served.backbone_id!r}"
        )
    records, counts = new_store_records(store_records, last.episode_id.astype(str), served.backbone_id)
    out.mkdir(parents=True, exist_ok=True)
    merged = merge(
        last,
        records,
        out / "D.npz",
        {"recalibrated_from": str(dataset_path), "parent_bundle_id": served.bundle_id},
    )
    new_ids = [str(r["episode_id"]) for r in records]
    held = held_out_rows(merged, manifest.get("validation_episode_ids") or [], new_ids, settings)
    train = np.setdiff1d(np.arange(len(merged)), held)
    candidate = calibrate(
        merged.subset(train),
        served.config,
        settings.seed,
        dataset_path=str(out / "D.npz"),
        **dict(calibrate_options or {}),
    )
    candidate.manifest["parent"] = served.bundle_id
    candidate.manifest["recalibration"] = {
        "held_out_episode_ids": [str(e) for e in merged.episode_id[held]],
        **counts,
    }
    candidate.save(out / "candidate")
    scores = {
        "served": evaluate_rows(served, merged, held, settings.seed)["binary"],
        "candidate": evaluate_rows(candidate, merged, held, settings.seed)["binary"],
    }
    promote, reasons = judge(scores["served"], scores["candidate"], settings)
    report = {
        "served_bundle_id": served.bundle_id,
        "candidate_bundle_id": candidate.bundle_id,
        "candidate_path": str(out / "candidate"),
        "dataset": {"last": str(dataset_path), "last_rows": len(last), "merged_rows": len(merged), **counts},
        "held_out": {
            "rows": int(held.size),
            "failures": int((merged.outcome[held] == 0).sum()),
            "from_served_validation": int(
                np.isin(
                    merged.episode_id[held].astype(str), manifest.get("validation_episode_ids") or []
                ).sum()
            ),
        },
        "candidate_training_rows": int(train.size),
        "metrics": scores,
        "settings": {
            "holdout_fraction": settings.holdout_fraction,
            "margin_balanced_accuracy": settings.margin_balanced_accuracy,
            "margin_roc_auc": settings.margin_roc_auc,
            "seed": settings.seed,
        },
        "promote": promote,
        "reasons": reasons,
    }
    write_report(out, report)
    return report


def write_report(out: Path, report: Mapping[str, Any]) -> None:
    (out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")

    def num(v: Any) -> str:
        return "–" if v is None else f"{v:.4f}"

    m = report["metrics"]
    lines = [
        f"# Recalibration: {report['candidate_bundle_id']} vs {report['served_bundle_id']} (in service)",
        "",
        f"D: {report['dataset']['last_rows']} rows from {report['dataset']['last']}, plus {report['dataset']['added']} "
        f"new episodes from the store ({report['dataset']['duplicates']} duplicate records and "
        f"{report['dataset']['already_in_dataset']} already in D not counted again).",
        f"Held out (neither bundle fitted on them): {report['held_out']['rows']} episodes, "
        f"{report['held_out']['failures']} failures, {report['held_out']['from_served_validation']} of them the "
        "served bundle's validation episodes.",
        "",
        "| bundle | balanced accuracy | ROC-AUC | TPR | TNR |",
        "|---|---|---|---|---|",
    ]
    for name in ("served", "candidate"):
        r = m[name]
        lines.append(
            f"| {name} | {num(r['balanced_accuracy'])} | {num(r['roc_auc'])} | {num(r['tpr'])} | {num(r['tnr'])} |"
        )
    lines += [
        "",
        f"**{'PROMOTE' if report['promote'] else 'KEEP the bundle in service'}**: "
        + "; ".join(report["reasons"]),
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------------------------
# The command line


@dataclass(frozen=True)
class RecalibrateOptions:
    """`att recalibrate`: where the candidate goes, what it is fitted on, how it is judged and promoted."""

    out: str = field(metadata={"help": "folder for D', the candidate bundle and report.json / report.md"})
    dataset: str | None = field(
        default=None,
        metadata={"help": "the last D", "default_text": "the served bundle's, from its manifest"},
    )
    store: str = field(
        default="",
        metadata={"help": "the gateway's episode store", "default_text": "the stack's RUN_DIR/episodes"},
    )
    run_dir: str = field(
        default="", metadata={"help": "the running stack's run dir", "default_text": "$ATT_CACHE_DIR/stack"}
    )
    root: str = field(default="", metadata={"help": "the bundle registry", "default_text": "the stack's"})
    promote: bool = field(
        default=True,
        metadata={"help": "promote a candidate that passed (--no-promote: judge and register it only)"},
    )
    shadow: bool = field(
        default=False,
        metadata={
            "help": "a candidate that passed is not promoted but shadowed: the gateway scores with it beside the "
            "bundle in service on live traffic and counts disagreements (`att bundles promote` it after)"
        },
    )
    token: str | None = field(
        default=None,
        repr=False,
        metadata={
            "help": "admin token when the stack requires tokens",
            "env": TOKEN_ENV,
            "default_text": f"env {TOKEN_ENV}",
        },
    )
    settings: RecalibrationSettings = field(default_factory=RecalibrationSettings, metadata={"flatten": True})


def main(args: argparse.Namespace) -> int:
    from services.gateway.store import EpisodeStore
    from tools.bundles import (
        RegistryError,
        StackBundles,
        add_bundle,
        in_service,
        promote,
        read_registry,
        read_stack,
        registry_root,
        shadow,
    )
    from tools.stack.config import default_run_dir

    try:
        options = dataclass_from_args(RecalibrateOptions, args)
        run_dir = Path(options.run_dir) if options.run_dir else default_run_dir()
        root = registry_root(options.root, str(run_dir))
        served_id = in_service(read_registry(root))
        if served_id is None:
            raise RegistryError(
                f"no bundle in service in {root}: calibrate one (`att calibrate`) and `att bundles promote` it first"
            )
        store_dir = Path(options.store) if options.store else run_dir / "episodes"
        if not store_dir.is_dir():
            raise ValueError(f"store: {store_dir} is not a directory (the gateway's --episode-store)")
        out = Path(options.out)
        report = recalibrate(
            root / served_id,
            EpisodeStore(store_dir).records(),
            out,
            options.settings,
            dataset_path=options.dataset,
        )
        print((out / "report.md").read_text())
        add_bundle(root, report["candidate_path"], parent=served_id)
        if not report["promote"]:
            print(
                f"kept {served_id}: the candidate {report['candidate_bundle_id']} is registered, not promoted"
            )
            return 3
        if options.shadow:
            stack = read_stack(run_dir, options.token)
            shadowed = shadow(
                StackBundles(stack.holders, root, stack.security, stack.gateway),
                report["candidate_bundle_id"],
            )
            print(
                f"shadow: the gateway now scores with {shadowed} beside {served_id} and counts disagreements "
                f"(att_shadow_disagreements_total); promote with `att bundles promote {shadowed}`"
            )
            return 0
        if not options.promote:
            print(f"not promoted (--no-promote): `att bundles promote {report['candidate_bundle_id']}`")
            return 0
        stack = read_stack(run_dir, options.token)
        bundle_id, served = promote(
            StackBundles(stack.holders, root, stack.security), report["candidate_path"]
        )
        print(f"promoted {bundle_id} to {', '.join(served)}")
    except (RegistryError, ValueError) as exc:
        print(f"att recalibrate: {exc}", file=sys.stderr)
        return 1
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "recalibrate",
        help="candidate bundle from D plus the recorded outcomes; promoted only if not worse",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_arguments(p, RecalibrateOptions)
    p.set_defaults(func=main)
