"""`att calibrate`, `att evaluate`, `att ablate`: registered into the `att` console script by tools/cli.py."""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from att_wire.options import add_dataclass_arguments, comma_list, dataclass_from_args
from detector.baselines import BaselineSettings
from detector.calibrate import DecisionSettings, DetectorSettings, MonitorSettings
from detector.constants import CONFIGS, DECISION_CHOICES, DETECTOR_BASELINES, NORMALISATIONS, canonical_config

logger = logging.getLogger(__name__)


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise ValueError(f"must be >= 1, got {value}")
    return value


def _unit_interval(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"not a number: {text!r}") from None
    if not 0.0 < value < 1.0:
        raise ValueError(f"must be in (0, 1), got {text!r}")
    return value


def _gmm_components(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return _positive(text)
    except ValueError:
        raise ValueError(f"an integer >= 1 or 'auto', got {text!r}") from None


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"not a comma-separated list of numbers: {text!r}") from None
    if not 0.0 < value <= 1.0:
        raise ValueError(f"each value must be in (0, 1], got {text!r}")
    return value


def _distinct(choices: tuple[str, ...], *, none: str | None = None) -> dict[str, object]:
    """A comma-separated list of distinct names from ``choices`` (``none``: the word for the empty list)."""
    listed = comma_list(none=none)

    def parse(text: str) -> tuple[str, ...]:
        names = listed["parse"](text)
        bad = [n for n in names if n not in choices]
        if bad or len(set(names)) != len(names) or (none is None and not names):
            also = f" (or {none!r})" if none else ""
            raise ValueError(f"distinct names from {', '.join(choices)}{also}, comma-separated; got {text!r}")
        return names

    return {"parse": parse, "format": listed["format"]}


_DATASET_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def _named_dataset(text: str) -> tuple[str, Path]:
    """--dataset PATH or NAME=PATH; the name is only a column label (letters, digits, _ . + -)."""
    name, sep, path = text.partition("=")
    if sep and _DATASET_NAME.fullmatch(name):
        return name, Path(path)
    stem = Path(text).stem
    if not _DATASET_NAME.fullmatch(stem):
        raise ValueError(f"{stem!r} cannot name a column; write NAME=PATH (NAME: letters, digits, _ . + -)")
    return stem, Path(text)


_BASELINES = "Table II baselines (logpzo, safe_mlp)"
_MONITOR = "run-time monitor (detector/monitor.py; needs the dataset's per-step arrays)"
# The baselines' settings the commands offer: their conformal alpha.
_BASELINE_FIELDS = {"alpha": {"parse": _unit_interval}}


@dataclass(frozen=True)
class CalibrateOptions:
    """`att calibrate`: the dataset, the bundle to write, and the choices its manifest records."""

    dataset: Path = field(metadata={"help": "rollout dataset .npz (format: docs/formats.md)"})
    out: Path = field(metadata={"help": "bundle directory to write"})
    config: str = field(
        default="gmm_fused",
        metadata={
            "help": f"score configuration: one of {', '.join(CONFIGS)} (Table I), any subset of u as "
            "'u:gmm_vision+knn_vision', or a Table II baseline: logpzo (FAIL-Detect), safe_mlp (SAFE)",
            "parse": canonical_config,
        },
    )
    seed: int = field(default=0, metadata={"help": "seed of the split, EM starts, mixup and MLP"})
    detector: DetectorSettings = field(
        default_factory=DetectorSettings,
        metadata={
            "flatten": True,
            "group": "detector choices (paper Sec. III-B, III-D)",
            "fields": {
                "n_components": {"flag": "gmm-components", "parse": _gmm_components},
                "pca_dim": {"parse": _positive},
                "shrinkage": {},
                "normalisation": {
                    "choices": NORMALISATIONS,
                    "help": "before PCA: 'l2' (rows L2-normalised, PCA centres; the paper's) or 'standardise' (raw "
                    "rows, every feature standardised; docs/calibration.md)",
                },
            },
        },
    )
    decision: DecisionSettings = field(
        default_factory=DecisionSettings,
        metadata={
            "flatten": True,
            "group": "decision rule (detector/decision.py)",
            "fields": {
                "rule": {
                    "flag": "decision",
                    "choices": DECISION_CHOICES,
                    "help": "'mlp': the router MLP's argmax (paper Eq. 6); 'conformal': thresholds on the fused GMM "
                    "score from held-out successes, with a stated false-abstain rate; 'auto': the one the "
                    "validation split prefers (the manifest's decision.chosen says why)",
                },
                "alpha": {"parse": _unit_interval},
                "abstain_alpha": {"parse": _unit_interval, "default_text": None},
            },
        },
    )
    baseline: BaselineSettings = field(
        default_factory=BaselineSettings, metadata={"group": _BASELINES, "fields": _BASELINE_FIELDS}
    )
    monitor: bool = field(
        default=False,
        metadata={
            "help": "also fit the per-chunk monitor and its conformal alarm band into the bundle",
            "group": _MONITOR,
        },
    )
    monitor_settings: MonitorSettings = field(
        default_factory=MonitorSettings,
        metadata={
            "prefix": "monitor",
            "group": _MONITOR,
            "fields": {
                "alpha": {"parse": _unit_interval, "default_text": "--alpha"},
                "progress_bins": {"parse": _positive},
                "probe": {},
            },
        },
    )


@dataclass(frozen=True)
class EvaluateOptions:
    """`att evaluate`: the bundle, the test datasets (a Table II column each), where the report goes."""

    bundle: Path = field(metadata={"help": "bundle directory from `att calibrate`"})
    dataset: tuple[tuple[str, Path], ...] = field(
        metadata={
            "help": "rollout dataset .npz, as PATH (named by its file stem) or NAME=PATH; repeat for one Table II "
            "column per dataset, e.g. --dataset LIBERO=D.npz --dataset LIBERO-PRO=pro_test.npz",
            "append": True,
            "parse": _named_dataset,
            "format": lambda named: f"{named[0]}={named[1]}",
        }
    )
    report: Path = field(metadata={"help": "directory for report.json and report.md"})
    monitor: bool = field(
        default=False,
        metadata={
            "help": "also evaluate the bundle's run-time monitor on the datasets' per-step arrays (report.json's "
            "monitor object, monitor_auc[_NAME].png)"
        },
    )


@dataclass(frozen=True)
class AblateOptions:
    """`att ablate`: the dataset, where the tables and figures go, and what the sweeps cover."""

    dataset: Path = field(metadata={"help": "rollout dataset .npz"})
    report: Path = field(metadata={"help": "directory for the tables and figures"})
    seeds: int = field(default=3, metadata={"help": "number of seeds (0..seeds-1)", "parse": _positive})
    fractions: tuple[float, ...] = field(
        default=(0.001, 0.01, 0.05, 0.1, 0.25),
        metadata={"help": "training-data fractions, comma-separated", **comma_list(_fraction)},
    )
    baselines: tuple[str, ...] = field(
        default=("logpzo", "safe_mlp"),
        metadata={
            "help": "Table II baselines beside ours in baseline_comparison.{json,md}: comma-separated, or 'none'",
            **_distinct(DETECTOR_BASELINES, none="none"),
        },
    )
    baseline: BaselineSettings = field(
        default_factory=BaselineSettings, metadata={"group": _BASELINES, "fields": _BASELINE_FIELDS}
    )
    normalisations: tuple[str, ...] = field(
        default=NORMALISATIONS,
        metadata={
            "help": "normalisations before PCA compared under Table I (one: no comparison)",
            **_distinct(NORMALISATIONS),
        },
    )


COMMAND_NAMES = ("calibrate", "evaluate", "ablate")


def register(subparsers: argparse._SubParsersAction, names: tuple[str, ...] | None = None) -> None:  # type: ignore[type-arg]
    """Add the detector sub-commands ``names`` (default: all three, skipping any already registered)."""
    if names is None:
        names = tuple(n for n in COMMAND_NAMES if n not in subparsers.choices)
    commands = {
        "calibrate": (
            CalibrateOptions,
            calibrate_main,
            "fit a calibration bundle (PCA + GMM/kNN + router MLP) on a dataset D",
        ),
        "evaluate": (
            EvaluateOptions,
            evaluate_main,
            "three-class and binary metrics of a bundle on a dataset",
        ),
        "ablate": (
            AblateOptions,
            ablate_main,
            "Table I component analysis, data-scaling sweep, score KDE plot, Table II baselines",
        ),
    }
    for name in names:
        cls, main, help_text = commands[name]
        parser = subparsers.add_parser(name, help=help_text)
        add_dataclass_arguments(parser, cls)
        parser.set_defaults(func=main)


def calibrate_options(args: argparse.Namespace) -> CalibrateOptions:
    """The options of `att calibrate`; the monitor's alpha is the decision rule's unless given."""
    options = dataclass_from_args(CalibrateOptions, args)
    monitor = {"alpha": options.decision.alpha}
    return dataclass_from_args(CalibrateOptions, args, values={"monitor_settings": monitor})


def _limit_threads() -> None:
    import torch

    torch.set_num_threads(1)


def calibrate_main(args: argparse.Namespace) -> int:
    from detector.calibrate import attach_monitor, calibrate
    from detector.dataset import DatasetError, load_dataset, split_dataset

    _limit_threads()
    try:
        options = calibrate_options(args)
        dataset = load_dataset(options.dataset)
        bundle = calibrate(
            dataset,
            options.config,
            options.seed,
            dataset_path=str(options.dataset),
            progress=True,
            baseline_settings=options.baseline,
            detector_settings=options.detector,
            decision_settings=options.decision,
        )
        if options.monitor:
            # calibrate() splits with the same seed: the monitor's band uses the MLP split's successes.
            splits = split_dataset(dataset.outcome, options.seed)
            bundle = attach_monitor(bundle, dataset, splits, options.seed, options.monitor_settings)
    except (DatasetError, ValueError) as exc:
        logger.error("calibrate: %s", exc)
        return 2
    bundle.save(options.out)
    metrics = bundle.manifest.get("metrics", {})
    for warning in bundle.manifest.get("warnings", []):
        print(f"att calibrate: warning: {warning}", file=sys.stderr)
    summary = {
        "bundle": str(options.out),
        "bundle_id": bundle.bundle_id,
        **{
            key: bundle.manifest[key]
            for key in (
                "decision",
                "gmm_components",
                "pca_explained_variance",
                "warnings",
                "baseline",
                "monitor",
            )
            if key in bundle.manifest
        },
        **metrics,
    }
    print(json.dumps(summary, indent=2))
    return 0


def evaluate_main(args: argparse.Namespace) -> int:
    """report.json (one column per --dataset; detector.evaluation.evaluation_report) and report.md (Table II)."""
    from detector.bundle import BundleError
    from detector.dataset import DatasetError
    from detector.evaluation import (
        evaluate_dataset,
        evaluation_report,
        monitor_plot,
        routing_markdown,
        table2_markdown,
    )

    options = dataclass_from_args(EvaluateOptions, args)
    names = [name for name, _ in options.dataset]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        logger.error("evaluate: --dataset names %s given twice; write NAME=PATH to tell them apart", repeated)
        return 2
    try:
        columns = [
            evaluate_dataset(options.bundle, name, path, options.monitor) for name, path in options.dataset
        ]
    except (BundleError, DatasetError, ValueError) as exc:
        logger.error("evaluate: %s", exc)
        return 2
    report = evaluation_report(columns)
    options.report.mkdir(parents=True, exist_ok=True)
    (options.report / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    markdown = table2_markdown(report) + ("\n" + routing_markdown(report) if options.monitor else "")
    (options.report / "report.md").write_text(markdown)
    for column in columns if options.monitor else []:
        suffix = "" if len(columns) == 1 else f"_{column['name']}"
        title = f"{column['name']}: {column['monitor']['successes']} successes, {column['monitor']['failures']} failures"
        monitor_plot(column["monitor"], options.report / f"monitor_auc{suffix}.png", title)
    print(json.dumps(report, indent=2))
    return 0


def ablate_main(args: argparse.Namespace) -> int:
    from detector.ablate import run_ablation
    from detector.dataset import DatasetError, load_dataset

    _limit_threads()
    try:
        options = dataclass_from_args(AblateOptions, args)
        dataset = load_dataset(options.dataset)
        paths = run_ablation(
            dataset,
            options.report,
            seeds=options.seeds,
            fractions=options.fractions,
            baselines=options.baselines,
            baseline_settings=options.baseline,
            normalisations=options.normalisations,
        )
    except (DatasetError, ValueError) as exc:
        logger.error("ablate: %s", exc)
        return 2
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0
