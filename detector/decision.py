"""Which rule a bundle decides by: compare the rules on its validation rows, pick one, switch a bundle to it.

The rules themselves are the router MLP's argmax (paper Eq. 6) and the split-conformal thresholds
(detector/conformal.py); their names are detector.constants.RULES. :func:`choose_decision_rule` is
``att calibrate --decision auto`` and the demo's choice; :func:`with_decision_rule` makes the bundle that
decides by the chosen one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from detector.bundle import CalibrationBundle
from detector.constants import DEFAULT_RULE
from detector.dataset import Dataset
from detector.evaluation import evaluation_rows, rules_side_by_side


@dataclass(frozen=True)
class RuleChoice:
    """What :func:`choose_decision_rule` picked, with the figures it compared and a sentence saying why."""

    rule: str
    reason: str
    metrics: dict[str, dict[str, Any]]


def choose_decision_rule(
    bundle: CalibrationBundle, dataset: Dataset, rows: npt.ArrayLike | None = None
) -> RuleChoice:
    """Pick the rule that ``rows`` (default: the bundle's validation episodes) prefer.

    The criterion is the binary balanced accuracy (Table II; Abstain positive, Think as resolved), then the
    false-abstain rate (1 - TNR) on a tie, then ``mlp`` (the paper's rule) on a full tie. Only rules the bundle
    can apply are compared (``conformal`` needs thresholds in the manifest).
    """
    idx = evaluation_rows(bundle, dataset)[0] if rows is None else np.asarray(rows, dtype=np.int64)
    metrics = {
        rule: result
        for rule, result in rules_side_by_side(bundle, dataset, idx).items()
        if "unavailable" not in result
    }

    def key(rule: str) -> tuple[float, float, int]:
        binary = metrics[rule]["binary"]
        bal = binary["balanced_accuracy"]
        tnr = binary["tnr"]
        return (
            -1.0 if bal is None else float(bal),
            -1.0 if tnr is None else float(tnr),
            1 if rule == DEFAULT_RULE else 0,
        )

    best = max(metrics, key=key)
    summary = "; ".join(
        f"{rule}: balanced accuracy {_pct(m['binary']['balanced_accuracy'])}, TNR {_pct(m['binary']['tnr'])}, "
        f"TPR {_pct(m['binary']['tpr'])}"
        for rule, m in metrics.items()
    )
    if len(metrics) == 1:
        why = f"only {best} is available ({bundle.conformal_unavailable or 'no conformal thresholds'})"
    else:
        ranked = sorted(metrics, key=key, reverse=True)
        if key(ranked[0])[:2] == key(ranked[1])[:2]:
            why = f"{best}: the rules tie on balanced accuracy and TNR, so the paper's rule is kept"
        elif key(ranked[0])[0] == key(ranked[1])[0]:
            why = f"{best}: same balanced accuracy, fewer false abstentions"
        else:
            why = f"{best}: higher balanced accuracy"
    return RuleChoice(best, f"{why} on {idx.size} validation rows ({summary})", metrics)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def with_decision_rule(bundle: CalibrationBundle, rule: str) -> CalibrationBundle:
    """The same detectors and MLP deciding by ``rule`` (one of ``bundle.available_rules``); save it to serve it.

    Its id changes on save (the rule is part of what a bundle is); the validation metrics in its manifest are
    those of the rule it was calibrated with, so re-evaluate (``rules_side_by_side``) for the new one's.
    """
    if rule not in bundle.available_rules:
        raise ValueError(
            f"rule: {rule!r} is not available in bundle {bundle.bundle_id} "
            f"({bundle.conformal_unavailable or 'choose from ' + ', '.join(bundle.available_rules)})"
        )
    manifest = {key: value for key, value in bundle.manifest.items() if key not in ("bundle_id", "files")}
    manifest["decision"] = {**manifest.get("decision", {}), "rule": rule}
    return CalibrationBundle(
        config=bundle.config,
        detectors=bundle.detectors,
        router=bundle.router,
        think_router=bundle.think_router,
        backbone_id=bundle.backbone_id,
        manifest=manifest,
    )
