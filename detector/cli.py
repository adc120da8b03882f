"""`att calibrate`, `att evaluate`, `att ablate`: registered into the `att` console script by tools/cli.py."""

from __future__ import annotations

import argparse
import json
import logging
import re
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from detector.baselines import BaselineSettings

logger = logging.getLogger(__name__)


def _fractions(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"--fractions: not a comma-separated list of numbers: {text!r}"
        ) from exc
    if not values or any(not 0.0 < v <= 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"--fractions: each value must be in (0, 1], got {text!r}")
    return values


def _config(text: str) -> str:
    from detector.constants import canonical_config

    try:
        return canonical_config(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


COMMAND_NAMES = ("calibrate", "evaluate", "ablate")


def register(subparsers: argparse._SubParsersAction, names: tuple[str, ...] | None = None) -> None:  # type: ignore[type-arg]
    """Add the detector sub-commands ``names`` (default: all three, skipping any already registered)."""
    from detector.constants import CONFIGS

    if names is None:
        names = tuple(n for n in COMMAND_NAMES if n not in subparsers.choices)
    if "calibrate" in names:
        _add_calibrate(subparsers, CONFIGS)
    if "evaluate" in names:
        _add_evaluate(subparsers)
    if "ablate" in names:
        _add_ablate(subparsers)


def _add_calibrate(subparsers: argparse._SubParsersAction, configs: tuple[str, ...]) -> None:  # type: ignore[type-arg]
    cal = subparsers.add_parser(
        "calibrate", help="fit a calibration bundle (PCA + GMM/kNN + router MLP) on a dataset D"
    )
    cal.add_argument(
        "--dataset", required=True, type=Path, help="rollout dataset .npz (format: docs/formats.md)"
    )
    cal.add_argument("--out", required=True, type=Path, help="bundle directory to write")
    cal.add_argument(
        "--config",
        default="gmm_fused",
        type=_config,
        help=f"score configuration: one of {', '.join(configs)} (Table I), any subset of u as "
        "'u:gmm_vision+knn_vision', or a Table II baseline: logpzo (FAIL-Detect), safe_mlp (SAFE)",
    )
    cal.add_argument("--seed", default=0, type=int, help="seed of the split, EM starts, mixup and MLP")
    _add_baseline_arguments(cal)
    cal.set_defaults(func=calibrate_main)


def _alpha(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value}")
    return value


def _baselines(text: str) -> tuple[str, ...]:
    from detector.constants import DETECTOR_BASELINES

    names = tuple(n.strip() for n in text.split(",") if n.strip() and n.strip() != "none")
    unknown = [n for n in names if n not in DETECTOR_BASELINES]
    if unknown or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"--baselines: a comma-separated list of {', '.join(DETECTOR_BASELINES)} (or 'none'), got {text!r}"
        )
    return names


def _add_baseline_arguments(parser: argparse.ArgumentParser) -> None:
    """Table II's detector baselines (--config logpzo / safe_mlp, detector/baselines.py)."""
    from detector.baselines import BaselineSettings

    group = parser.add_argument_group("Table II baselines (logpzo, safe_mlp)")
    group.add_argument(
        "--baseline-alpha",
        default=BaselineSettings.alpha,
        type=_alpha,
        help=str(BaselineSettings.__dataclass_fields__["alpha"].metadata["help"]),
    )


def _baseline_settings(args: argparse.Namespace) -> BaselineSettings:
    from detector.baselines import BaselineSettings

    return BaselineSettings(alpha=args.baseline_alpha)


def _add_evaluate(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]

    ev = subparsers.add_parser("evaluate", help="three-class and binary metrics of a bundle on a dataset")
    ev.add_argument("--bundle", required=True, type=Path, help="bundle directory from `att calibrate`")
    ev.add_argument(
        "--dataset",
        required=True,
        action="append",
        type=_named_dataset,
        help="rollout dataset .npz, as PATH (named by its file stem) or NAME=PATH; repeat for one Table II "
        "column per dataset, e.g. --dataset LIBERO=D.npz --dataset LIBERO-PRO=pro_test.npz",
    )
    ev.add_argument("--report", required=True, type=Path, help="directory for report.json and report.md")
    ev.set_defaults(func=evaluate_main)


_DATASET_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def _named_dataset(text: str) -> tuple[str, Path]:
    """--dataset PATH or NAME=PATH; the name is only a column label (letters, digits, _ . + -)."""
    name, sep, path = text.partition("=")
    if sep and _DATASET_NAME.fullmatch(name):
        return name, Path(path)
    stem = Path(text).stem
    if not _DATASET_NAME.fullmatch(stem):
        raise argparse.ArgumentTypeError(
            f"{stem!r} cannot name a column; write NAME=PATH (NAME: letters, digits, _ . + -)"
        )
    return stem, Path(text)


def _add_ablate(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]

    ab = subparsers.add_parser(
        "ablate", help="Table I component analysis, data-scaling sweep, score KDE plot, Table II baselines"
    )
    ab.add_argument("--dataset", required=True, type=Path, help="rollout dataset .npz")
    ab.add_argument("--report", required=True, type=Path, help="directory for the tables and figures")
    ab.add_argument("--seeds", default=3, type=_positive, help="number of seeds (0..seeds-1)")
    ab.add_argument(
        "--fractions",
        default=(0.001, 0.01, 0.05, 0.1, 0.25),
        type=_fractions,
        help="training-data fractions, comma-separated",
    )
    ab.add_argument(
        "--baselines",
        default=("logpzo", "safe_mlp"),
        type=_baselines,
        help="Table II baselines beside ours in baseline_comparison.{json,md}: comma-separated, or 'none'",
    )
    _add_baseline_arguments(ab)
    ab.set_defaults(func=ablate_main)


def _limit_threads() -> None:
    import torch

    torch.set_num_threads(1)


def calibrate_main(args: argparse.Namespace) -> int:
    from detector.calibrate import calibrate
    from detector.dataset import DatasetError, load_dataset

    _limit_threads()
    try:
        dataset = load_dataset(args.dataset)
        bundle = calibrate(
            dataset,
            args.config,
            args.seed,
            dataset_path=str(args.dataset),
            progress=True,
            baseline_settings=_baseline_settings(args),
        )
    except (DatasetError, ValueError) as exc:
        logger.error("calibrate: %s", exc)
        return 2
    bundle.save(args.out)
    metrics = bundle.manifest.get("metrics", {})
    print(json.dumps({"bundle": str(args.out), "bundle_id": bundle.bundle_id, **metrics}, indent=2))
    return 0


def evaluate_main(args: argparse.Namespace) -> int:
    """report.json (one column per --dataset; detector.evaluation.evaluation_report) and report.md (Table II)."""
    from detector.bundle import BundleError
    from detector.dataset import DatasetError
    from detector.evaluation import evaluate_dataset, evaluation_report, table2_markdown

    names = [name for name, _ in args.dataset]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        logger.error("evaluate: --dataset names %s given twice; write NAME=PATH to tell them apart", repeated)
        return 2
    try:
        columns = [evaluate_dataset(args.bundle, name, path) for name, path in args.dataset]
    except (BundleError, DatasetError, ValueError) as exc:
        logger.error("evaluate: %s", exc)
        return 2
    report = evaluation_report(columns)
    args.report.mkdir(parents=True, exist_ok=True)
    (args.report / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.report / "report.md").write_text(table2_markdown(report))
    print(json.dumps(report, indent=2))
    return 0


def ablate_main(args: argparse.Namespace) -> int:
    from detector.ablate import run_ablation
    from detector.dataset import DatasetError, load_dataset

    _limit_threads()
    try:
        dataset = load_dataset(args.dataset)
        paths = run_ablation(
            dataset,
            args.report,
            seeds=args.seeds,
            fractions=args.fractions,
            baselines=args.baselines,
            baseline_settings=_baseline_settings(args),
        )
    except (DatasetError, ValueError) as exc:
        logger.error("ablate: %s", exc)
        return 2
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0
