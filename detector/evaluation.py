"""Metrics of paper Sec. IV: three-class P/R/macro-F1 (Table I) and binary execute/abstain (Table II)."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from sklearn.metrics import precision_recall_fscore_support, roc_auc_score

from detector.bundle import CalibrationBundle
from detector.conformal import CONFORMAL_SCORE
from detector.constants import Decision
from detector.dataset import Dataset, DatasetError, load_dataset
from detector.monitor import PROBE, Rollouts
from detector.router import labelled_samples
from detector.think import resolve_decisions

logger = logging.getLogger(__name__)

# Validation Think samples use their own stream so they never coincide with the MLP split's.
VALIDATION_SEED_OFFSET = 1000


def three_class_metrics(labels: npt.ArrayLike, predictions: npt.ArrayLike) -> dict[str, float]:
    """Macro precision / recall / F1 over the classes present in labels or predictions."""
    precision, recall, f1, _ = precision_recall_fscore_support(
        labels, predictions, average="macro", zero_division=0
    )
    return {"precision": float(precision), "recall": float(recall), "macro_f1": float(f1)}


def binary_metrics(
    failed: npt.ArrayLike, abstained: npt.ArrayLike, abstain_probability: npt.ArrayLike
) -> dict[str, float | None]:
    """Abstain is the positive class. TPR = abstentions among failures, TNR = executions among successes."""
    y = np.asarray(failed, dtype=bool)
    pred = np.asarray(abstained, dtype=bool)
    positives, negatives = int(y.sum()), int((~y).sum())
    tpr = float((pred & y).sum() / positives) if positives else math.nan
    tnr = float((~pred & ~y).sum() / negatives) if negatives else math.nan
    auc = float(roc_auc_score(y, abstain_probability)) if positives and negatives else math.nan
    values = {"balanced_accuracy": (tpr + tnr) / 2, "tpr": tpr, "tnr": tnr, "roc_auc": auc}
    # JSON has no NaN: an undefined metric (one class absent) is reported as null.
    return {key: (None if math.isnan(value) else value) for key, value in values.items()}


def evaluate_rows(
    bundle: CalibrationBundle,
    dataset: Dataset,
    rows: npt.ArrayLike,
    seed: int,
    think_ratio: float = 0.5,
    rule: str | None = None,
) -> dict[str, Any]:
    """Evaluate ``bundle`` on ``rows`` of ``dataset``.

    three_class: the real rows (success -> Act, failure -> Abstain) plus Think samples synthesised by mixup,
    seeded with ``seed + 1000``. binary: the real rows only; a Think decision counts as its resolution, which
    uses ``z_text_think`` where the row has it and is Abstain where it does not (no evidence, no Act).
    ``rule`` is the decision rule (default: the bundle's; see detector.constants.RULES); ROC-AUC ranks by the
    MLP's abstain probability under the MLP rule and by the fused GMM score under the conformal rule.
    """

    idx = np.asarray(rows, dtype=np.int64)
    if idx.size == 0:
        raise ValueError("rows: nothing to evaluate")
    samples = labelled_samples(
        dataset, idx, np.random.default_rng(seed + VALIDATION_SEED_OFFSET), think_ratio
    )
    score_vectors = bundle.score_vector(samples.z_vis, samples.z_text)
    probabilities = bundle.classify(score_vectors)
    predictions = bundle.decide(score_vectors, probabilities, rule)
    three = three_class_metrics(samples.labels, predictions)

    real = slice(0, idx.size)
    real_prob = probabilities[real]
    decisions, resolvable = resolve_think_rows(bundle, dataset, idx, predictions[real], rule)
    failed = dataset.outcome[idx] == 0
    if (rule or bundle.decision_rule) == "conformal":
        ranking = score_vectors[real, bundle.score_vector_names.index(CONFORMAL_SCORE)]
    else:
        ranking = real_prob[:, int(Decision.ABSTAIN)]
    binary = binary_metrics(failed, decisions == int(Decision.ABSTAIN), ranking)
    counts = {
        "rows": int(idx.size),
        "think_samples": int((samples.labels == int(Decision.THINK)).sum()),
        "initial": {d.label: int((predictions[real] == int(d)).sum()) for d in Decision},
        "final": {d.label: int((decisions == int(d)).sum()) for d in (Decision.ACT, Decision.ABSTAIN)},
        "think_resolved_with_embedding": int(resolvable.size),
    }
    return {"three_class": three, "binary": binary, "counts": counts, "rule": rule or bundle.decision_rule}


def rules_side_by_side(
    bundle: CalibrationBundle, dataset: Dataset, rows: npt.ArrayLike
) -> dict[str, dict[str, Any]]:
    """Every rule the bundle can apply, evaluated on the same ``rows`` (Table II's binary metrics per rule)."""
    idx = np.asarray(rows, dtype=np.int64)
    seed = int(bundle.manifest.get("seed", 0))
    out: dict[str, dict[str, Any]] = {}
    for rule in bundle.available_rules:
        result = evaluate_rows(bundle, dataset, idx, seed, rule=rule)
        result["description"] = (
            "router MLP argmax (paper Eq. 6)" if rule == "mlp" else bundle.conformal.describe()  # type: ignore[union-attr]
        )
        out[rule] = result
    if bundle.conformal is None:
        out["conformal"] = {"unavailable": bundle.conformal_unavailable}
    return out


def resolve_think_rows(
    bundle: CalibrationBundle,
    dataset: Dataset,
    idx: npt.NDArray[np.int64],
    predictions: npt.ArrayLike,
    rule: str | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Each row's final decision from its first one: a Think row is re-scored with its ``z_text_think`` (the
    enriched instruction) and resolved to Act or Abstain; without one it is Abstain (no evidence, no Act).
    Returns the decisions and the positions of the Think rows resolved with an embedding."""
    decisions = np.asarray(predictions, dtype=np.int64).copy()
    think_rows = np.flatnonzero(decisions == int(Decision.THINK))
    resolvable = think_rows[dataset.has_think[idx][think_rows]]
    if resolvable.size and dataset.z_text_think is not None:
        think_vectors = bundle.think_score_vector(
            dataset.z_vis[idx[resolvable]], dataset.z_text_think[idx[resolvable]]
        )
        decisions[resolvable] = resolve_decisions(
            bundle.decide_think(think_vectors, bundle.classify_think(think_vectors), rule)
        )
    decisions[np.setdiff1d(think_rows, resolvable)] = int(Decision.ABSTAIN)
    return decisions, resolvable


def evaluation_rows(bundle: CalibrationBundle, dataset: Dataset) -> tuple[npt.NDArray[np.int64], str]:
    """Validation episodes on the bundle's own dataset, every row on any other; with a description."""
    own_hash = bundle.manifest.get("dataset", {}).get("sha256")
    if own_hash and own_hash == dataset.content_hash():
        wanted = set(bundle.manifest.get("validation_episode_ids", []))
        rows = np.flatnonzero(np.isin(dataset.episode_id, list(wanted))).astype(np.int64)
        return rows, f"the bundle's own dataset: {rows.size} validation episodes"
    return np.arange(len(dataset), dtype=np.int64), f"a new dataset: all {len(dataset)} rows"


# Table II: one column per test dataset. The metrics a column shows, in the paper's order.
TABLE2_METRICS = ("balanced_accuracy", "tpr", "tnr", "roc_auc")


# Normalised times (first alarm's env step over the episode's length, as SAFE reports it) of the monitor's
# ROC-AUC-against-time curve.
MONITOR_TIMES = tuple(round(0.1 * i, 1) for i in range(1, 11))


def _running_max_auc(
    values: npt.NDArray[np.floating], elapsed: npt.NDArray[np.float64], failed: npt.NDArray[np.bool_]
) -> list[float | None]:
    """ROC-AUC (failure positive) of each episode's running max of ``values`` up to each of MONITOR_TIMES."""
    out: list[float | None] = []
    for tau in MONITOR_TIMES:
        seen = np.where(elapsed <= tau + 1e-9, values, np.nan)
        known = np.isfinite(seen)
        running = np.where(known, seen, -np.inf).max(axis=1)
        has = known.any(axis=1)
        if not has.any() or failed.all() or not failed.any():
            out.append(None)
            continue
        # An episode with nothing seen yet ranks below every other (it has shown no evidence).
        floor = float(running[has].min()) - 1.0
        ranked = np.where(has, running, floor)
        out.append(float(roc_auc_score(failed, ranked)))
    return out


def monitor_metrics(bundle: CalibrationBundle, dataset: Dataset, rows: npt.ArrayLike) -> dict[str, Any]:
    """report.json's ``monitor`` object: the alarm's coverage check and detection, and its signals' ROC-AUC.

    false_alarm_rate: share of successful episodes (with at least one step) that alarm, against ``alpha``;
    failures_caught: share of failed episodes that alarm before they end; detection_time: median over caught
    failures of the first alarm's env step over the episode's length. ``roc_auc_by_time``: for every signal,
    the alarm's standardised statistic and the probe, the ROC-AUC of the running maximum at MONITOR_TIMES.
    ``probe_baseline``: the same three rates for SAFE's probe alone under its own band. ``routing``: start-only
    vs monitor-only vs both on the episodes with a recorded step (:func:`routing_comparison`).
    """
    monitor = bundle.monitor
    if monitor is None:
        raise ValueError(f"monitor: bundle {bundle.bundle_id} has none (calibrate with --monitor)")
    rollouts = Rollouts.from_dataset(dataset, rows)
    has_steps = rollouts.valid.any(axis=1)
    failed = rollouts.outcome == 0
    lengths = np.maximum(rollouts.lengths(), 1.0)
    elapsed = np.where(rollouts.valid, rollouts.t / lengths[:, None], np.inf)
    scores = monitor.score_trajectories(rollouts)

    def rates(statistic: npt.NDArray[np.floating], quantile: float) -> dict[str, Any]:
        alarmed, first_t = first_alarms(statistic, quantile, rollouts.t)
        caught = alarmed & failed & has_steps
        detection = first_t[caught] / lengths[caught]
        ok, bad = ~failed & has_steps, failed & has_steps
        return {
            "false_alarm_rate": float(alarmed[ok].mean()) if ok.any() else None,
            "failures_caught": float(alarmed[bad].mean()) if bad.any() else None,
            "detection_time": float(np.median(detection)) if detection.size else None,
            "episodes_alarmed": int(alarmed.sum()),
        }

    statistic = monitor.alarm_statistic(rollouts, scores)
    alarmed, first_t = first_alarms(statistic, monitor.band_.quantile_, rollouts.t)
    first_alarm = first_t / lengths

    def share_by_time(rows: npt.NDArray[np.bool_]) -> list[float | None]:
        return [
            float((first_alarm[rows] <= tau + 1e-9).mean()) if rows.any() else None for tau in MONITOR_TIMES
        ]

    curves = {"alarm": _running_max_auc(np.where(np.isfinite(statistic), statistic, np.nan), elapsed, failed)}
    for name, values in scores.items():
        if np.isfinite(values).any():
            curves[name] = _running_max_auc(values, elapsed, failed)
    report: dict[str, Any] = {
        "alpha": float(monitor.alpha),
        **rates(statistic, monitor.band_.quantile_),
        "alarm_signals": list(monitor.alarm_signals_),
        "successes": int((~failed & has_steps).sum()),
        "failures": int((failed & has_steps).sum()),
        "roc_auc_times": list(MONITOR_TIMES),
        "roc_auc_by_time": curves,
        # Share of failures (successes) that alarmed by each normalised time: detection (false alarms) over time.
        "alarmed_by_time": {
            "failures": share_by_time(failed & has_steps),
            "successes": share_by_time(~failed & has_steps),
        },
    }
    if monitor.probe_band_ is not None:
        probe = monitor._running(monitor.probe_band_, scores[PROBE][..., None], rollouts)
        report["probe_baseline"] = rates(probe, monitor.probe_band_.quantile_)
    keep = np.flatnonzero(has_steps)  # an episode with no recorded step cannot be watched: left out
    report["routing"] = routing_comparison(
        bundle,
        dataset,
        np.asarray(rows, dtype=np.int64)[keep],
        rollouts.subset(keep),
        alarmed[keep],
        first_t[keep],
    )
    return report


def first_alarms(
    statistic: npt.NDArray[np.floating], quantile: float, t: npt.NDArray[np.integer]
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    """Per episode: whether the alarm statistic (N, T) ever exceeds ``quantile``, and the env step of the first
    step that does (inf where none)."""
    fired = np.asarray(statistic > quantile, dtype=bool)
    alarmed = np.asarray(fired.any(axis=1), dtype=bool)
    first = t[np.arange(t.shape[0]), np.argmax(fired, axis=1)].astype(np.float64)
    return alarmed, np.where(alarmed, first, np.inf)


# The three ways of routing one episode that routing_comparison puts side by side, in its table's order.
ROUTINGS = {
    "start_only": "start-only (the paper: Act / Think / Abstain on the first frame)",
    "monitor_only": "monitor-only (always Act, stop at the first alarm)",
    "both": "both (start routing, then the monitor on acted episodes)",
}


def routing_comparison(
    bundle: CalibrationBundle,
    dataset: Dataset,
    idx: npt.NDArray[np.int64],
    rollouts: Rollouts,
    alarmed: npt.NDArray[np.bool_],
    first_alarm_t: npt.NDArray[np.float64],
) -> dict[str, Any]:
    """Start-only routing, the run-time monitor alone and both, on the same recorded episodes: rows
    ``idx`` of ``dataset``, their ``rollouts`` (each with a recorded step) and the monitor's first alarms on
    them (:func:`first_alarms`).

    Replayed on each episode's recording, never re-run: a start decision is the bundle's on the first frame (a
    Think resolved as in Table II, on the row's ``z_text_think``), and a stop at the monitor's first alarm
    ends the episode at that chunk boundary; the policy and the simulator are deterministic, so the episode
    up to there is the recorded one, and what the stop saves is the rest of the recording. Per routing:
    ``failures_averted`` (share of failures abstained at the start or stopped), ``successes_kept`` (share of
    successes run to their end), their mean ``balanced_accuracy``, ``success_rate_completed`` (successes among
    the episodes run to their end), ``failure_steps_executed`` (share of the failures' recorded env steps that
    still run) and ``steps_saved`` (env steps not run, of all episodes), with the counts behind them.
    Lengths are counted to an episode's last chunk boundary (``Rollouts.lengths``).
    """
    failed = rollouts.outcome == 0
    lengths = rollouts.lengths()

    score_vectors = bundle.score_vector(dataset.z_vis[idx], dataset.z_text[idx])
    first = bundle.decide(score_vectors, bundle.classify(score_vectors))
    start_act = resolve_think_rows(bundle, dataset, idx, first)[0] == int(Decision.ACT)
    alarm_t = np.where(alarmed, first_alarm_t, lengths)

    def outcome(acted: npt.NDArray[np.bool_], watched: bool) -> dict[str, Any]:
        stopped = acted & alarmed if watched else np.zeros_like(acted)
        completed = acted & ~stopped
        executed = np.where(acted, np.where(stopped, alarm_t, lengths), 0.0)
        n_fail, n_ok = int(failed.sum()), int((~failed).sum())
        averted = float((failed & ~completed).sum() / n_fail) if n_fail else None
        kept = float((~failed & completed).sum() / n_ok) if n_ok else None
        failure_steps = float(lengths[failed].sum())
        stopped_failures = np.flatnonzero(stopped & failed)
        return {
            "episodes": int(idx.size),
            "acted": int(acted.sum()),
            "abstained_at_start": int((~acted).sum()),
            "stopped": int(stopped.sum()),
            "failures_stopped": int(stopped_failures.size),
            "successes_stopped": int((stopped & ~failed).sum()),
            "failures_averted": averted,
            "successes_kept": kept,
            "balanced_accuracy": None if averted is None or kept is None else (averted + kept) / 2,
            "success_rate_completed": float((completed & ~failed).sum() / completed.sum())
            if completed.any()
            else None,
            "failure_steps_executed": float(executed[failed].sum() / failure_steps)
            if failure_steps
            else None,
            "steps_saved": int(round(float((lengths - executed).sum()))),
            "detection_time": float(
                np.median(alarm_t[stopped_failures] / np.maximum(lengths[stopped_failures], 1))
            )
            if stopped_failures.size
            else None,
        }

    everyone = np.ones(idx.size, dtype=bool)
    return {
        "episodes": int(idx.size),
        "successes": int((~failed).sum()),
        "failures": int(failed.sum()),
        "routings": {
            "start_only": outcome(start_act, watched=False),
            "monitor_only": outcome(everyone, watched=True),
            "both": outcome(start_act, watched=True),
        },
    }


def routing_markdown(report: dict[str, Any]) -> str:
    """report.md's section for `att evaluate --monitor`: the monitor's coverage check, then start-only,
    monitor-only and both on each dataset's episodes (:func:`routing_comparison`)."""
    columns = [c for c in report_columns(report) if isinstance(c.get("monitor"), dict)]
    if not columns:
        return ""

    def pct(value: Any) -> str:
        return "–" if value is None else f"{100.0 * float(value):.1f}"

    lines = [
        "## Run-time monitor",
        "",
        "| Dataset | alpha | false alarms on successes (%) | failures caught (%) | detection time (median) |",
        "|---|---|---|---|---|",
    ]
    for c in columns:
        m = c["monitor"]
        time = "–" if m.get("detection_time") is None else f"{float(m['detection_time']):.2f}"
        lines.append(
            f"| {c['name']} | {float(m['alpha']):g} | {pct(m.get('false_alarm_rate'))} "
            f"| {pct(m.get('failures_caught'))} | {time} |"
        )
    lines += [
        "",
        "## Start-only vs monitor-only vs both",
        "",
        "| Dataset | routing | failures averted (%) | successes kept (%) | Bal-Acc (%) | SR of completed (%) "
        "| failure steps run (%) | stopped (failures / successes) | abstained at start |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in columns:
        comparison = c["monitor"].get("routing") or {}
        for name, r in (comparison.get("routings") or {}).items():
            stopped = f"{r['failures_stopped']} / {r['successes_stopped']}" if name != "start_only" else "–"
            lines.append(
                f"| {c['name']} ({comparison['successes']} S / {comparison['failures']} F) | {name.replace('_', '-')} "
                f"| {pct(r['failures_averted'])} | {pct(r['successes_kept'])} | {pct(r['balanced_accuracy'])} "
                f"| {pct(r['success_rate_completed'])} | {pct(r['failure_steps_executed'])} | {stopped} "
                f"| {r['abstained_at_start']} |"
            )
    lines += [
        "",
        "Replayed on each episode's recording (detector.evaluation.routing_comparison): a stop ends the episode at "
        "the monitor's first alarm; a start decision is the bundle's on the first frame, a Think resolved on its "
        "enriched instruction as in Table II. Failures averted: abstained at the start or stopped; successes "
        "kept: run to their end.",
    ]
    return "\n".join(lines) + "\n"


def monitor_plot(report: dict[str, Any], path: Path, title: str = "") -> Path:
    """ROC-AUC of each signal's running max against normalised time (SAFE's accuracy-vs-time figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = report["roc_auc_times"]
    figure, (auc_axis, alarm_axis) = plt.subplots(1, 2, figsize=(9, 3.5))
    plotted = False
    for name, curve in report["roc_auc_by_time"].items():
        points = [(t, v) for t, v in zip(times, curve, strict=True) if v is not None]
        if points:
            auc_axis.plot(*zip(*points, strict=True), marker="o", label=name)
            plotted = True
    if plotted:
        auc_axis.legend(fontsize=8)
    else:  # one class only: nothing to rank
        auc_axis.text(
            0.5, 0.5, "ROC-AUC needs successes and failures", ha="center", transform=auc_axis.transAxes
        )
    auc_axis.set_ylabel("ROC-AUC of the running max")
    for name, share in (report.get("alarmed_by_time") or {}).items():
        points = [(t, v) for t, v in zip(times, share, strict=True) if v is not None]
        if points:
            alarm_axis.plot(*zip(*points, strict=True), marker="o", label=f"{name} alarmed")
    alarm_axis.axhline(float(report["alpha"]), color="grey", linestyle="--", linewidth=1, label="alpha")
    alarm_axis.set_ylabel("share of episodes alarmed by then")
    alarm_axis.legend(fontsize=8)
    for axis in (auc_axis, alarm_axis):
        axis.set_xlabel("normalised time (env step / episode length)")
        axis.set_ylim(0.0, 1.02)
        axis.set_xlim(0.0, 1.02)
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def evaluate_dataset(
    bundle_path: str | Path, name: str, dataset_path: str | Path, monitor: bool = False
) -> dict[str, Any]:
    """One column of Table II: the bundle on one dataset (its validation episodes when it is the bundle's own);
    with ``monitor``, also the run-time monitor's ``monitor`` object (:func:`monitor_metrics`)."""
    dataset = load_dataset(dataset_path)
    bundle = CalibrationBundle.load(
        bundle_path,
        backbone_id=dataset.backbone_id or None,
        vision_dim=dataset.vision_dim,
        text_dim=dataset.text_dim,
    )
    rows, scope = evaluation_rows(bundle, dataset)
    if rows.size == 0:
        raise DatasetError(
            "episode_id", f"{name}: none of the bundle's validation episodes are in this dataset"
        )
    result = evaluate_rows(bundle, dataset, rows, int(bundle.manifest.get("seed", 0)))
    if bundle.baseline is None:  # a baseline has its one binary rule; ours can also apply the conformal one
        result["rules"] = rules_side_by_side(bundle, dataset, rows)
    if monitor:
        if not dataset.has_steps:
            raise DatasetError("steps_z_vis", f"{name}: --monitor needs the dataset's per-step arrays")
        result["monitor"] = monitor_metrics(bundle, dataset, rows)
    return {
        "name": name,
        "bundle_id": bundle.bundle_id,
        "config": bundle.config,
        "dataset": str(dataset_path),
        "scope": scope,
        **result,
    }


def evaluation_report(columns: list[dict[str, Any]]) -> dict[str, Any]:
    """report.json of `att evaluate`: one dataset keeps the single-column layout (bundle_id, config, dataset,
    scope, three_class, binary, counts); several give {bundle_id, config, datasets: [column, ...]}."""
    if not columns:
        raise ValueError("datasets: at least one is needed")
    if len(columns) == 1:
        return {k: v for k, v in columns[0].items() if k != "name"}
    first = columns[0]
    return {"bundle_id": first["bundle_id"], "config": first["config"], "datasets": columns}


def report_columns(report: dict[str, Any]) -> list[dict[str, Any]]:
    """The columns of either report.json layout, each with its name (a single dataset: its file stem)."""
    if isinstance(report.get("datasets"), list):
        return [c for c in report["datasets"] if isinstance(c, dict)]
    if "binary" in report:
        return [{"name": Path(str(report.get("dataset", "dataset"))).stem, **report}]
    return []


def table2_markdown(report: dict[str, Any]) -> str:
    """Table II's layout: a row for the bundle, Bal-Acc / TPR / TNR / ROC-AUC (%) under each dataset."""
    columns = report_columns(report)
    head = ["Method", *(f"{c['name']} {m}" for c in columns for m in ("Bal-Acc", "TPR", "TNR", "ROC-AUC"))]

    def pct(value: Any) -> str:
        return "–" if value is None else f"{100.0 * float(value):.2f}"

    cells = [
        str(report.get("config", "?")),
        *(pct(c["binary"].get(m)) for c in columns for m in TABLE2_METRICS),
    ]
    lines = [
        "## Failure detection (Table II layout)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
        "| " + " | ".join(cells) + " |",
        "",
        "Abstain is the positive class; a Think decision counts as its resolution. Rows per dataset: "
        + "; ".join(f"{c['name']}: {c['scope']}" for c in columns)
        + ".",
    ]
    return "\n".join(lines) + "\n"
