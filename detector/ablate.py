"""Paper Sec. IV experiments on one dataset: Table I (component analysis over seeds), the data-scaling sweep
(Fig. 2) and the fused-score KDE per regime with the router's decision boundaries (Fig. 3)."""

from __future__ import annotations

import dataclasses
import json
import logging
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm.auto import tqdm

from detector.baselines import BaselineSettings
from detector.bundle import CalibrationBundle
from detector.calibrate import DetectorSettings, calibrate, fit_detectors
from detector.constants import CONFIGS, DEFAULT_NORMALISATION, DETECTOR_BASELINES, NORMALISATIONS, Decision
from detector.dataset import Dataset, split_dataset
from detector.evaluation import VALIDATION_SEED_OFFSET, evaluate_rows
from detector.router import TrainSettings, labelled_samples
from detector.think import resolve_decisions

logger = logging.getLogger(__name__)

METRICS = ("precision", "recall", "macro_f1", "balanced_accuracy", "tpr", "tnr", "roc_auc")
TABLE_NAMES = {
    "mlp_raw": "MLP (Raw features)",
    "mlp_pca": "MLP (PCA-reduced features)",
    "gmm_all": "MLP + GMM (text + vision + fused)",
    "gmm_all_knn": "MLP + GMM (all) + kNN",
    "gmm_text": "MLP + GMM (text)",
    "knn_vision": "MLP + kNN (vision)",
    "gmm_vision": "MLP + GMM (vision)",
    "gmm_fused": "MLP + GMM (fused)",
}
# The smallest training pool the scaling sweep accepts: below this the 50/25 split cannot hold both classes.
MIN_TRAIN_ROWS = 16


def _flat_metrics(result: dict[str, Any]) -> dict[str, float | None]:
    return {**result["three_class"], **result["binary"]}


def _summary(values: list[float | None]) -> dict[str, float | None]:
    finite = [v for v in values if v is not None and np.isfinite(v)]
    if not finite:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(finite)), "std": float(np.std(finite)), "n": len(finite)}


def component_analysis(
    dataset: Dataset,
    seeds: int,
    configs: tuple[str, ...] = CONFIGS,
    detector_settings: DetectorSettings | None = None,
    train_settings: TrainSettings | None = None,
) -> tuple[dict[str, Any], dict[int, dict[str, CalibrationBundle]]]:
    """Table I: every configuration on the same per-seed split and detector fit; mean and std over seeds."""
    per_config: dict[str, list[dict[str, float | None]]] = {c: [] for c in configs}
    bundles: dict[int, dict[str, CalibrationBundle]] = {}
    bar = tqdm(total=seeds * len(configs), desc="component analysis")
    for seed in range(seeds):
        splits = split_dataset(dataset.outcome, seed)
        bank = fit_detectors(dataset, splits.detector, seed, detector_settings or DetectorSettings())
        bundles[seed] = {}
        for config in configs:
            bundle = calibrate(
                dataset,
                config,
                seed,
                splits=splits,
                detectors=bank,
                evaluate=False,
                train_settings=train_settings,
            )
            per_config[config].append(_flat_metrics(evaluate_rows(bundle, dataset, splits.validation, seed)))
            bundles[seed][config] = bundle
            bar.update()
    bar.close()
    report = {
        "seeds": seeds,
        "rows": len(dataset),
        "configs": {c: {m: _summary([r[m] for r in per_config[c]]) for m in METRICS} for c in configs},
    }
    return report, bundles


def normalisation_comparison(
    dataset: Dataset,
    seeds: int,
    configs: tuple[str, ...] = CONFIGS,
    normalisations: tuple[str, ...] = NORMALISATIONS,
    detector_settings: DetectorSettings | None = None,
    train_settings: TrainSettings | None = None,
) -> dict[str, Any]:
    """Table I under each normalisation before PCA (detector.constants.NORMALISATIONS), on the same per-seed
    splits, and the one with the higher mean macro-F1 of the default configuration (gmm_fused) and its mean over
    the configurations. mlp_raw is left out: it sees z_fused, which no normalisation choice changes."""
    compared = tuple(c for c in configs if c != "mlp_raw")
    base = detector_settings or DetectorSettings()
    per: dict[str, dict[str, Any]] = {}
    for normalisation in normalisations:
        settings = dataclasses.replace(base, normalisation=normalisation)
        table, _ = component_analysis(dataset, seeds, compared, settings, train_settings)
        per[normalisation] = table["configs"]

    def mean_f1(normalisation: str, config: str) -> float:
        value = per[normalisation].get(config, {}).get("macro_f1", {}).get("mean")
        return -1.0 if value is None else float(value)

    lead = "gmm_fused" if "gmm_fused" in compared else compared[0]
    overall = {n: float(np.mean([mean_f1(n, c) for c in compared])) for n in normalisations}
    winner = max(normalisations, key=lambda n: (mean_f1(n, lead), overall[n]))
    return {
        "seeds": seeds,
        "rows": len(dataset),
        "default": DEFAULT_NORMALISATION,
        "winner": winner,
        "criterion": f"mean macro-F1 of {lead}, then the mean over the configurations",
        "mean_macro_f1": overall,
        "normalisations": per,
    }


def normalisation_markdown(report: dict[str, Any]) -> str:
    """The comparison as a section under Table I: one row per (configuration, normalisation)."""
    lines = [
        "",
        f"## Normalisation before PCA ({report['seeds']} seeds, {report['rows']} rollouts)",
        "",
        "`l2`: every modality's rows L2-normalised, PCA centres only (the paper's Sec. III-A); `standardise`: "
        "raw vision / text rows, every feature standardised before PCA. z_fused is the concatenation of the "
        f"L2-normalised parts either way. Winner ({report['criterion']}): **{report['winner']}**; the "
        f"default is {report['default']}.",
        "",
        "| Method | normalisation | P | R | F1 | Bal-Acc | ROC-AUC |",
        "|---|---|---|---|---|---|---|",
    ]
    configs = next(iter(report["normalisations"].values())).keys()
    for config in configs:
        for normalisation, table in report["normalisations"].items():
            metrics = table[config]
            row = [TABLE_NAMES.get(config, config), normalisation]
            row += [
                _cell(metrics[m]) for m in ("precision", "recall", "macro_f1", "balanced_accuracy", "roc_auc")
            ]
            lines.append("| " + " | ".join(row) + " |")
    means = ", ".join(f"{n} {100 * v:.2f}" for n, v in report["mean_macro_f1"].items())
    lines += ["", f"Mean macro-F1 over these configurations: {means}."]
    return "\n".join(lines) + "\n"


def _cell(stats: dict[str, float | None]) -> str:
    if stats["mean"] is None:
        return "n/a"
    return f"{100 * stats['mean']:.2f} ± {100 * (stats['std'] or 0.0):.2f}"


def data_scaling(
    dataset: Dataset,
    seeds: int,
    fractions: tuple[float, ...],
    configs: tuple[str, ...] = CONFIGS,
    detector_settings: DetectorSettings | None = None,
    train_settings: TrainSettings | None = None,
) -> dict[str, Any]:
    """Macro-F1 against the fraction of D used for training.

    Per seed the validation split stays fixed (25% of D); the detector and MLP splits are subsampled, stratified,
    to ``fraction * N`` rows in all (at least MIN_TRAIN_ROWS), keeping their 2:1 ratio.
    """
    results: dict[str, dict[str, list[float]]] = {c: {str(f): [] for f in fractions} for c in configs}
    train_rows: dict[str, int] = {}
    bar = tqdm(total=seeds * len(fractions) * len(configs), desc="data scaling")
    for seed in range(seeds):
        splits = split_dataset(dataset.outcome, seed)
        rng = np.random.default_rng(seed + 7)
        for fraction in fractions:
            n_train = max(MIN_TRAIN_ROWS, int(round(fraction * len(dataset))))
            detector_rows = _stratified_take(
                dataset.outcome, splits.detector, int(round(n_train * 2 / 3)), rng
            )
            mlp_rows = _stratified_take(dataset.outcome, splits.mlp, n_train - detector_rows.size, rng)
            train_rows[str(fraction)] = int(detector_rows.size + mlp_rows.size)
            sub_splits = type(splits)(detector=detector_rows, mlp=mlp_rows, validation=splits.validation)
            try:
                bank = fit_detectors(dataset, detector_rows, seed, detector_settings or DetectorSettings())
            except ValueError as exc:
                logger.warning("fraction %s seed %d: detectors cannot be fitted (%s)", fraction, seed, exc)
                bar.update(len(configs))
                continue
            for config in configs:
                try:
                    bundle = calibrate(
                        dataset,
                        config,
                        seed,
                        splits=sub_splits,
                        detectors=bank,
                        evaluate=False,
                        train_settings=train_settings,
                    )
                    f1 = evaluate_rows(bundle, dataset, splits.validation, seed)["three_class"]["macro_f1"]
                    results[config][str(fraction)].append(float(f1))
                except ValueError as exc:
                    logger.warning("fraction %s seed %d %s: skipped (%s)", fraction, seed, config, exc)
                bar.update()
    bar.close()
    return {
        "seeds": seeds,
        "fractions": list(fractions),
        "train_rows": train_rows,
        "configs": {c: {f: _summary(list(v)) for f, v in per.items()} for c, per in results.items()},
    }


def _stratified_take(
    outcome: npt.NDArray[np.int8], rows: npt.NDArray[np.int64], n: int, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    """``n`` of ``rows`` keeping the success/failure ratio, with at least two of each class when available."""
    if n >= rows.size:
        return rows
    chosen = []
    for value in (0, 1):
        pool = rows[outcome[rows] == value]
        share = int(round(n * pool.size / rows.size))
        chosen.append(rng.permutation(pool)[: min(pool.size, max(share, 2))])
    return np.sort(np.concatenate(chosen)).astype(np.int64)


def component_markdown(report: dict[str, Any]) -> str:
    lines = [
        f"# Component analysis ({report['seeds']} seeds, {report['rows']} rollouts)",
        "",
        "| Method | P | R | F1 | Bal-Acc | ROC-AUC |",
        "|---|---|---|---|---|---|",
    ]

    for config, metrics in report["configs"].items():
        row = [TABLE_NAMES.get(config, config)]
        row += [
            _cell(metrics[m]) for m in ("precision", "recall", "macro_f1", "balanced_accuracy", "roc_auc")
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


# Table II: the detector baselines beside our configuration, binary metrics with Abstain positive.
BINARY_METRICS = ("balanced_accuracy", "tpr", "tnr", "roc_auc")
BASELINE_TABLE_NAMES = {"logpzo": "logpZO (FAIL-Detect)", "safe_mlp": "SAFE-MLP"}
COST_CALLS = 64  # one-sample decisions timed per method and seed (the median is reported)


def decision_cost_us(bundle: CalibrationBundle, dataset: Dataset, rows: npt.NDArray[np.int64]) -> float:
    """Median wall microseconds of one episode's decision (score vector + classify of one row), over
    COST_CALLS calls cycling through ``rows``: what the scoring and router services spend per Route."""
    picks = rows[np.arange(COST_CALLS) % rows.size]
    times = []
    for row in picks:
        z_vis, z_text = dataset.z_vis[row : row + 1], dataset.z_text[row : row + 1]
        start = time.perf_counter()
        bundle.classify(bundle.score_vector(z_vis, z_text))
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e6


def baseline_comparison(
    dataset: Dataset,
    seeds: int,
    baselines: tuple[str, ...] = DETECTOR_BASELINES,
    ours: str = "gmm_fused",
    reuse: dict[int, dict[str, CalibrationBundle]] | None = None,
    baseline_settings: BaselineSettings | None = None,
    detector_settings: DetectorSettings | None = None,
    train_settings: TrainSettings | None = None,
) -> dict[str, Any]:
    """Table II: each baseline and ``ours`` on the same per-seed split and detector fit, validation rows, with
    the binary metrics of ``att evaluate`` (a Think counts as its resolution) and the cost of one decision.

    ``reuse`` holds the component analysis' bundles by seed, so ours is not fitted twice.
    """
    methods = (*baselines, ours)
    per_method: dict[str, list[dict[str, float | None]]] = {m: [] for m in methods}
    bar = tqdm(total=seeds * len(methods), desc="baseline comparison")
    for seed in range(seeds):
        splits = split_dataset(dataset.outcome, seed)
        known = (reuse or {}).get(seed, {})
        bank = known[ours].detectors if ours in known else None
        if bank is None:
            bank = fit_detectors(dataset, splits.detector, seed, detector_settings or DetectorSettings())
        for method in methods:
            try:
                bundle = known.get(method) or calibrate(
                    dataset,
                    method,
                    seed,
                    splits=splits,
                    detectors=bank,
                    evaluate=False,
                    train_settings=train_settings,
                    baseline_settings=baseline_settings,
                )
            except (
                ValueError
            ) as exc:  # e.g. no successful rollout in this seed's MLP split to set a threshold
                logger.warning("baseline comparison seed %d %s: skipped (%s)", seed, method, exc)
                bar.update()
                continue
            result = evaluate_rows(bundle, dataset, splits.validation, seed)
            row: dict[str, float | None] = dict(result["binary"])
            row["abstain_rate"] = result["counts"]["final"]["abstain"] / result["counts"]["rows"]
            row["cost_us"] = decision_cost_us(bundle, dataset, splits.validation)
            per_method[method].append(row)
            bar.update()
    bar.close()
    metrics = (*BINARY_METRICS, "abstain_rate", "cost_us")
    for method, rows in per_method.items():
        if not rows:
            logger.warning("baseline comparison: %s could not be fitted on any seed", method)
    return {
        "seeds": seeds,
        "rows": len(dataset),
        "ours": ours,
        "alpha": (baseline_settings or BaselineSettings()).alpha,
        "methods": {m: {k: _summary([r[k] for r in per_method[m]]) for k in metrics} for m in methods},
    }


def baseline_markdown(report: dict[str, Any]) -> str:
    lines = [
        f"# Failure detection baselines ({report['seeds']} seeds, {report['rows']} rollouts)",
        "",
        "Binary execute / abstain decision on each seed's validation rows; Abstain is the positive class; a Think "
        f"counts as its resolution. Baselines: conformal threshold at alpha = {report['alpha']} on the successful "
        "rollouts of the MLP split. Cost: median wall time of one episode's decision (scores + rule), one core.",
        "",
        "| Method | Bal-Acc | TPR | TNR | ROC-AUC | Abstain (%) | µs / decision |",
        "|---|---|---|---|---|---|---|",
    ]

    def cell(stats: dict[str, float | None], scale: float = 100.0, digits: int = 2) -> str:
        if stats["mean"] is None:
            return "n/a"
        return f"{scale * stats['mean']:.{digits}f} ± {scale * (stats['std'] or 0.0):.{digits}f}"

    for method, stats in report["methods"].items():
        name = BASELINE_TABLE_NAMES.get(method, f"Ours ({TABLE_NAMES.get(method, method)})")
        row = [
            name,
            *(cell(stats[m]) for m in (*BINARY_METRICS, "abstain_rate")),
            cell(stats["cost_us"], 1.0, 0),
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def plot_data_scaling(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    fractions = report["fractions"]
    for config, per in report["configs"].items():
        means = [per[str(f)]["mean"] for f in fractions]
        stds = [per[str(f)]["std"] for f in fractions]
        xs = [f for f, m in zip(fractions, means, strict=True) if m is not None]
        ys = [m for m in means if m is not None]
        es = [s for s, m in zip(stds, means, strict=True) if m is not None]
        if xs:
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=TABLE_NAMES.get(config, config))
    ax.set_xscale("log")
    ax.set_xlabel("training data fraction of D")
    ax.set_ylabel("macro F1")
    ax.set_title("Data scaling")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_fused_kde(
    bundle: CalibrationBundle, dataset: Dataset, rows: npt.NDArray[np.int64], seed: int, path: Path
) -> None:
    """Fig. 3: unit-area KDEs of S_GMM(fused) for ID (Act), partially OOD (Think) and OOD (Abstain) validation
    samples, the router's decision boundaries (dashed), and post-Think transitions (hollow -> filled markers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import gaussian_kde

    samples = labelled_samples(dataset, rows, np.random.default_rng(seed + VALIDATION_SEED_OFFSET))
    scores = bundle.detectors.scores(samples.z_vis, samples.z_text, ("gmm_fused",))[:, 0]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    upper = float(np.quantile(scores, 0.99)) * 1.1 + 1e-6
    grid = np.linspace(0.0, upper, 400)
    colours = {Decision.ACT: "tab:green", Decision.THINK: "tab:orange", Decision.ABSTAIN: "tab:red"}
    labels = {
        Decision.ACT: "ID (Act)",
        Decision.THINK: "partially OOD (Think)",
        Decision.ABSTAIN: "OOD (Abstain)",
    }
    for decision in Decision:
        values = scores[samples.labels == int(decision)]
        if values.size >= 2 and np.ptp(values) > 0:
            ax.fill_between(
                grid, gaussian_kde(values)(grid), alpha=0.3, color=colours[decision], label=labels[decision]
            )
    if bundle.score_vector_names == ("gmm_fused",):
        grid_u = grid[:, None].astype(np.float32)
        top = bundle.decide(grid_u, bundle.classify(grid_u))
        for x in grid[1:][np.diff(top) != 0]:
            ax.axvline(float(x), linestyle="--", color="black", linewidth=1)
        real_u = scores[: rows.size, None]
        think = np.flatnonzero(bundle.decide(real_u, bundle.classify(real_u)) == int(Decision.THINK))
        think = think[dataset.has_think[rows[think]]]
        if think.size and dataset.z_text_think is not None:
            before = scores[think]
            u_after = bundle.think_score_vector(dataset.z_vis[rows[think]], dataset.z_text_think[rows[think]])
            after = u_after[:, 0]
            final = resolve_decisions(bundle.decide_think(u_after, bundle.classify_think(u_after)))
            ymax = ax.get_ylim()[1]
            for b, a, d in zip(before, after, final, strict=True):
                colour = colours[Decision(int(d))]
                ax.annotate(
                    "",
                    xy=(a, 0.05 * ymax),
                    xytext=(b, 0.12 * ymax),
                    arrowprops={"arrowstyle": "->", "color": colour},
                )
                ax.plot(b, 0.12 * ymax, "o", mfc="none", color=colour)
                ax.plot(a, 0.05 * ymax, "o", color=colour)
    ax.set_xlabel("S_GMM (fused)")
    ax.set_ylabel("density")
    ax.set_title("Fused GMM scores and routing decisions")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_ablation(
    dataset: Dataset,
    report_dir: str | Path,
    seeds: int = 3,
    fractions: tuple[float, ...] = (0.001, 0.01, 0.05, 0.1, 0.25),
    configs: tuple[str, ...] = CONFIGS,
    train_settings: TrainSettings | None = None,
    baselines: tuple[str, ...] = DETECTOR_BASELINES,
    baseline_settings: BaselineSettings | None = None,
    normalisations: tuple[str, ...] = NORMALISATIONS,
) -> dict[str, Path]:
    """Write component_analysis.{json,md}, data_scaling.{json,png} and fused_scores_kde.png into ``report_dir``,
    and, with ``baselines``, baseline_comparison.{json,md} (Table II).

    With more than one of ``normalisations``, component_analysis.{json,md} also hold their comparison
    (``normalisation_comparison``) under the key / section "normalisation"."""
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    table, bundles = component_analysis(dataset, seeds, configs, train_settings=train_settings)
    paths = {
        "component_analysis.json": out / "component_analysis.json",
        "component_analysis.md": out / "component_analysis.md",
        "data_scaling.json": out / "data_scaling.json",
        "data_scaling.png": out / "data_scaling.png",
        "fused_scores_kde.png": out / "fused_scores_kde.png",
    }
    markdown = component_markdown(table)
    if len(normalisations) > 1:
        table["normalisation"] = normalisation_comparison(
            dataset, seeds, configs, normalisations, train_settings=train_settings
        )
        markdown += normalisation_markdown(table["normalisation"])
    paths["component_analysis.json"].write_text(json.dumps(table, indent=2) + "\n")
    paths["component_analysis.md"].write_text(markdown)
    scaling = data_scaling(dataset, seeds, fractions, configs, train_settings=train_settings)
    paths["data_scaling.json"].write_text(json.dumps(scaling, indent=2) + "\n")
    plot_data_scaling(scaling, paths["data_scaling.png"])
    fused = bundles[0].get("gmm_fused")
    if fused is None:
        fused = calibrate(dataset, "gmm_fused", 0, evaluate=False, train_settings=train_settings)
    plot_fused_kde(
        fused, dataset, split_dataset(dataset.outcome, 0).validation, 0, paths["fused_scores_kde.png"]
    )
    if baselines:
        paths.update(
            _write_baseline_comparison(
                dataset, out, seeds, baselines, bundles, baseline_settings, train_settings
            )
        )
    return paths


def _write_baseline_comparison(
    dataset: Dataset,
    out: Path,
    seeds: int,
    baselines: tuple[str, ...],
    bundles: dict[int, dict[str, CalibrationBundle]],
    baseline_settings: BaselineSettings | None,
    train_settings: TrainSettings | None,
) -> dict[str, Path]:
    report = baseline_comparison(
        dataset,
        seeds,
        baselines,
        reuse=bundles,
        baseline_settings=baseline_settings,
        train_settings=train_settings,
    )
    paths = {
        "baseline_comparison.json": out / "baseline_comparison.json",
        "baseline_comparison.md": out / "baseline_comparison.md",
    }
    paths["baseline_comparison.json"].write_text(json.dumps(report, indent=2) + "\n")
    paths["baseline_comparison.md"].write_text(baseline_markdown(report))
    return paths
