"""`att calibrate`, `att evaluate`, `att ablate`: registered into the `att` console script by tools/cli.py."""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
    _add_choice_arguments(cal)
    _add_baseline_arguments(cal)
    _add_monitor_arguments(cal)
    cal.set_defaults(func=calibrate_main)


def _add_monitor_arguments(cal: argparse.ArgumentParser) -> None:
    from detector.calibrate import MonitorSettings

    default = MonitorSettings()
    group = cal.add_argument_group(
        "run-time monitor (detector/monitor.py; needs the dataset's per-step arrays)"
    )
    group.add_argument(
        "--monitor",
        action="store_true",
        help="also fit the per-chunk monitor and its conformal alarm band into the bundle",
    )
    group.add_argument(
        "--monitor-alpha",
        default=None,
        type=_unit_interval,
        help="at most this share of successful episodes alarms, in expectation (default: --alpha)",
    )
    group.add_argument(
        "--monitor-progress-bins",
        default=default.progress_bins,
        type=_positive,
        help=f"reference GMM / kNN per bin of normalised progress (default {default.progress_bins})",
    )
    group.add_argument(
        "--no-monitor-probe", action="store_true", help="skip SAFE's per-step MLP probe (the baseline)"
    )


def _gmm_components(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return _positive(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"--gmm-components: an integer >= 1 or 'auto', got {text!r}"
        ) from exc


def _unit_interval(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text!r}")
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
        type=_unit_interval,
        help=str(BaselineSettings.__dataclass_fields__["alpha"].metadata["help"]),
    )


def _baseline_settings(args: argparse.Namespace) -> BaselineSettings:
    from detector.baselines import BaselineSettings

    return BaselineSettings(alpha=args.baseline_alpha)


def _add_choice_arguments(cal: argparse.ArgumentParser) -> None:
    """The paper's choices (Sec. III-B, III-D) and the decision rule, recorded in the bundle's manifest."""
    from detector.calibrate import DecisionSettings, DetectorSettings
    from detector.constants import DECISION_CHOICES, NORMALISATIONS

    default = DetectorSettings()
    choices = cal.add_argument_group("detector choices (paper Sec. III-B, III-D)")
    choices.add_argument(
        "--gmm-components",
        default=default.n_components,
        type=_gmm_components,
        help=f"GMM components K, or 'auto': K in 1..5 by validation macro-F1 (default {default.n_components})",
    )
    choices.add_argument(
        "--pca-dim",
        default=default.pca_dim,
        type=_positive,
        help=f"PCA dimension D' (default {default.pca_dim})",
    )
    choices.add_argument(
        "--shrinkage",
        default=default.shrinkage,
        type=float,
        help=f"covariance shrinkage rho in [0, 1] (default {default.shrinkage})",
    )
    choices.add_argument(
        "--normalisation",
        default=default.normalisation,
        choices=NORMALISATIONS,
        help="before PCA: 'l2' (rows L2-normalised, PCA centres; the paper's) or 'standardise' (raw rows, every "
        f"feature standardised); default {default.normalisation} (docs/calibration.md)",
    )
    decision = DecisionSettings()
    rule = cal.add_argument_group("decision rule (detector/decision.py)")
    rule.add_argument(
        "--decision",
        default=decision.rule,
        choices=DECISION_CHOICES,
        help="'mlp': the router MLP's argmax (paper Eq. 6); 'conformal': thresholds on the fused GMM score from "
        "held-out successes, with a stated false-abstain rate; 'auto': the one the validation split prefers "
        "(the manifest's decision.chosen says why)",
    )
    rule.add_argument(
        "--alpha",
        default=decision.alpha,
        type=_unit_interval,
        help=f"conformal: at most this share of successes is not sent to Act (default {decision.alpha})",
    )
    rule.add_argument(
        "--abstain-alpha",
        default=None,
        type=_unit_interval,
        help="conformal: at most this share of successes abstains without Think (default alpha / 2)",
    )


def _choice_settings(args: argparse.Namespace) -> dict[str, Any]:
    """calibrate()'s detector_settings and decision_settings from the flags of _add_choice_arguments."""
    from detector.calibrate import DecisionSettings, DetectorSettings

    return {
        "detector_settings": DetectorSettings(
            pca_dim=args.pca_dim,
            n_components=args.gmm_components,
            shrinkage=args.shrinkage,
            normalisation=args.normalisation,
        ),
        "decision_settings": DecisionSettings(
            rule=args.decision, alpha=args.alpha, abstain_alpha=args.abstain_alpha
        ),
    }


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
    ev.add_argument(
        "--monitor",
        action="store_true",
        help="also evaluate the bundle's run-time monitor on the datasets' per-step arrays (report.json's "
        "monitor object, monitor_auc[_NAME].png)",
    )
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
    _add_normalisation_argument(ab)
    ab.set_defaults(func=ablate_main)


def _normalisations(text: str) -> tuple[str, ...]:
    from detector.constants import NORMALISATIONS

    values = tuple(part.strip() for part in text.split(",") if part.strip())
    bad = [v for v in values if v not in NORMALISATIONS]
    if not values or bad or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(
            f"--normalisations: distinct names from {', '.join(NORMALISATIONS)}, comma-separated; got {text!r}"
        )
    return values


def _add_normalisation_argument(ab: argparse.ArgumentParser) -> None:
    from detector.constants import NORMALISATIONS

    ab.add_argument(
        "--normalisations",
        default=NORMALISATIONS,
        type=_normalisations,
        help="normalisations before PCA compared under Table I (one: no comparison); default all: "
        + ",".join(NORMALISATIONS),
    )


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
            **_choice_settings(args),
        )
        if args.monitor:
            from detector.calibrate import MonitorSettings, attach_monitor
            from detector.dataset import split_dataset

            settings = MonitorSettings(
                alpha=args.alpha if args.monitor_alpha is None else args.monitor_alpha,
                progress_bins=args.monitor_progress_bins,
                probe=not args.no_monitor_probe,
            )
            # calibrate() splits with the same seed: the monitor's band uses the MLP split's successes.
            bundle = attach_monitor(
                bundle, dataset, split_dataset(dataset.outcome, args.seed), args.seed, settings
            )
    except (DatasetError, ValueError) as exc:
        logger.error("calibrate: %s", exc)
        return 2
    bundle.save(args.out)
    metrics = bundle.manifest.get("metrics", {})
    for warning in bundle.manifest.get("warnings", []):
        print(f"att calibrate: warning: {warning}", file=sys.stderr)
    summary = {
        "bundle": str(args.out),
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

    names = [name for name, _ in args.dataset]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        logger.error("evaluate: --dataset names %s given twice; write NAME=PATH to tell them apart", repeated)
        return 2
    try:
        columns = [evaluate_dataset(args.bundle, name, path, args.monitor) for name, path in args.dataset]
    except (BundleError, DatasetError, ValueError) as exc:
        logger.error("evaluate: %s", exc)
        return 2
    report = evaluation_report(columns)
    args.report.mkdir(parents=True, exist_ok=True)
    (args.report / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    markdown = table2_markdown(report) + ("\n" + routing_markdown(report) if args.monitor else "")
    (args.report / "report.md").write_text(markdown)
    for column in columns if args.monitor else []:
        suffix = "" if len(columns) == 1 else f"_{column['name']}"
        title = f"{column['name']}: {column['monitor']['successes']} successes, {column['monitor']['failures']} failures"
        monitor_plot(column["monitor"], args.report / f"monitor_auc{suffix}.png", title)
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
            normalisations=args.normalisations,
        )
    except (DatasetError, ValueError) as exc:
        logger.error("ablate: %s", exc)
        return 2
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0
