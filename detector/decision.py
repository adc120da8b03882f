"""Decision rules: how a bundle turns its scores into Act / Think / Abstain.

- ``mlp`` (paper Eq. 6): the argmax of the router MLP's softmax.
- ``conformal``: split conformal on the fused GMM score S_GMM^F (Eq. 2) of successful episodes held out from the
  detector fit (the MLP split's successes). With n such scores and k(a) = ceil((n + 1)(1 - a)), the k(a)-th
  smallest score q(a) satisfies P(S <= q(a)) >= 1 - a for a fresh success of the same distribution
  (exchangeability; the finite-sample correction is the +1). The rule is

      S <= q(alpha)                       -> Act
      q(alpha) < S <= q(abstain_alpha)    -> Think   (the band; abstain_alpha < alpha, default alpha / 2)
      S > q(abstain_alpha)                -> Abstain

  so a success is sent anywhere but Act with probability at most alpha, and straight to Abstain (without Think)
  with probability at most abstain_alpha. Think re-scores with the enriched instruction and resolves to Act only
  if the new fused score is at most q(alpha): the final false-abstain rate is at most alpha too. When
  k(abstain_alpha) > n there is no finite upper edge (``abstain_threshold`` None): every score above q(alpha)
  goes to Think. When k(alpha) > n there is no rule at all: alpha needs at least ``minimum_rows(alpha)``
  successes. The paper names continuous routing as future work; this is the simplest rule with a stated rate.

:func:`choose_decision_rule` compares the two rules on a bundle's validation rows (the demo's choice).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from detector.constants import Decision

if TYPE_CHECKING:
    from detector.bundle import CalibrationBundle
    from detector.dataset import Dataset

RULES = ("mlp", "conformal")
# What `att calibrate --decision` takes: a rule, or "auto" (the one the validation split prefers: choose_decision_rule).
AUTO_RULE = "auto"
DECISION_CHOICES = (*RULES, AUTO_RULE)
DEFAULT_RULE = "mlp"
CONFORMAL_SCORE = "gmm_fused"
DEFAULT_ALPHA = 0.1


def minimum_rows(alpha: float) -> int:
    """The fewest calibration scores for which q(alpha) is finite: ceil((n + 1)(1 - alpha)) <= n."""
    _check_level("alpha", alpha)
    n = 1
    while _rank(n, alpha) > n:
        n += 1
    return n


def _rank(n: int, alpha: float) -> int:
    # round() guards ceil against float noise such as (9 + 1) * 0.9 = 9.000000000000002.
    return math.ceil(round((n + 1) * (1.0 - alpha), 9))


def _check_level(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and 0.0 < float(value) < 1.0):
        raise ValueError(f"{name}: must be in (0, 1), got {value!r}")


def conformal_quantile(scores: npt.ArrayLike, alpha: float) -> float | None:
    """The k-th smallest of ``scores`` with k = ceil((n + 1)(1 - alpha)); None when k > n (no finite one)."""
    _check_level("alpha", alpha)
    values = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    if values.size == 0 or not np.isfinite(values).all():
        raise ValueError("scores: need at least one score, all finite")
    k = _rank(values.size, alpha)
    return None if k > values.size else float(values[k - 1])


@dataclass(frozen=True)
class ConformalRule:
    """Thresholds on S_GMM^F from held-out successes (see the module docstring)."""

    alpha: float
    abstain_alpha: float
    act_threshold: float
    abstain_threshold: float | None  # None: no finite upper edge at this n; everything above Act thinks
    calibration_rows: int
    score: str = CONFORMAL_SCORE

    def __post_init__(self) -> None:
        _check_level("alpha", self.alpha)
        _check_level("abstain_alpha", self.abstain_alpha)
        if self.abstain_alpha >= self.alpha:
            raise ValueError(f"abstain_alpha: must be below alpha ({self.alpha}), got {self.abstain_alpha}")
        if not math.isfinite(self.act_threshold):
            raise ValueError(f"act_threshold: must be finite, got {self.act_threshold}")
        if self.abstain_threshold is not None and not (
            math.isfinite(self.abstain_threshold) and self.abstain_threshold >= self.act_threshold
        ):
            raise ValueError(
                f"abstain_threshold: must be finite and >= act_threshold {self.act_threshold}, "
                f"got {self.abstain_threshold}"
            )
        if self.calibration_rows < minimum_rows(self.alpha):
            raise ValueError(
                f"calibration_rows: alpha={self.alpha} needs at least {minimum_rows(self.alpha)}, "
                f"got {self.calibration_rows}"
            )
        if self.score != CONFORMAL_SCORE:
            raise ValueError(f"score: the conformal rule thresholds {CONFORMAL_SCORE!r}, got {self.score!r}")

    def decide(self, scores: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Decision per fused score (B,): Act / Think / Abstain; a non-finite score is never Act."""
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        upper = np.inf if self.abstain_threshold is None else self.abstain_threshold
        out = np.full(s.shape, int(Decision.ABSTAIN), dtype=np.int64)
        finite = np.isfinite(s)
        out[finite & (s <= upper)] = int(Decision.THINK)
        out[finite & (s <= self.act_threshold)] = int(Decision.ACT)
        return out

    def to_manifest(self) -> dict[str, Any]:
        return {
            "score": self.score,
            "alpha": self.alpha,
            "abstain_alpha": self.abstain_alpha,
            "act_threshold": self.act_threshold,
            "abstain_threshold": self.abstain_threshold,
            "calibration_rows": self.calibration_rows,
            "calibration": "successes of the MLP split (held out from the detector fit)",
        }

    @classmethod
    def from_manifest(cls, entry: Any) -> ConformalRule:
        """ValueError naming the field when the manifest entry is malformed."""
        if not isinstance(entry, dict):
            raise ValueError(f"conformal: must be an object, got {type(entry).__name__}")
        for key in ("alpha", "abstain_alpha", "act_threshold", "calibration_rows"):
            if not isinstance(entry.get(key), int | float) or isinstance(entry.get(key), bool):
                raise ValueError(f"conformal.{key}: must be a number, got {entry.get(key)!r}")
        upper = entry.get("abstain_threshold")
        if upper is not None and (not isinstance(upper, int | float) or isinstance(upper, bool)):
            raise ValueError(f"conformal.abstain_threshold: must be a number or null, got {upper!r}")
        try:
            return cls(
                alpha=float(entry["alpha"]),
                abstain_alpha=float(entry["abstain_alpha"]),
                act_threshold=float(entry["act_threshold"]),
                abstain_threshold=None if upper is None else float(upper),
                calibration_rows=int(entry["calibration_rows"]),
                score=str(entry.get("score", CONFORMAL_SCORE)),
            )
        except ValueError as exc:
            raise ValueError(f"conformal.{exc}") from exc

    def describe(self) -> str:
        upper = (
            "none (every score above it thinks)"
            if self.abstain_threshold is None
            else f"{self.abstain_threshold:.4g}"
        )
        return (
            f"conformal on {self.score} from {self.calibration_rows} held-out successes: Act <= "
            f"{self.act_threshold:.4g} (alpha={self.alpha:g}), Abstain above {upper} "
            f"(abstain_alpha={self.abstain_alpha:g})"
        )


def fit_conformal(scores: npt.ArrayLike, alpha: float, abstain_alpha: float | None = None) -> ConformalRule:
    """The rule from held-out success scores; ValueError saying how many rows alpha needs when too few."""
    values = np.asarray(scores, dtype=np.float64).reshape(-1)
    abstain_alpha = alpha / 2 if abstain_alpha is None else abstain_alpha
    act = conformal_quantile(values, alpha) if values.size else None
    if act is None:
        raise ValueError(
            f"alpha: {alpha:g} needs at least {minimum_rows(alpha)} held-out successful episodes, have "
            f"{values.size} (the MLP split's successes); raise alpha to at least "
            f"{1.0 / (values.size + 1):.3g} or collect more rollouts"
        )
    return ConformalRule(
        alpha=float(alpha),
        abstain_alpha=float(abstain_alpha),
        act_threshold=act,
        abstain_threshold=conformal_quantile(values, abstain_alpha),
        calibration_rows=int(values.size),
    )


@dataclass(frozen=True)
class RuleChoice:
    """What :func:`choose_decision_rule` picked, with the figures it compared and a sentence saying why."""

    rule: str
    reason: str
    metrics: dict[str, dict[str, Any]]


def rules_side_by_side(
    bundle: CalibrationBundle, dataset: Dataset, rows: npt.ArrayLike
) -> dict[str, dict[str, Any]]:
    """Every rule the bundle can apply, evaluated on the same ``rows`` (Table II's binary metrics per rule)."""
    from detector.evaluation import evaluate_rows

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


def choose_decision_rule(
    bundle: CalibrationBundle, dataset: Dataset, rows: npt.ArrayLike | None = None
) -> RuleChoice:
    """Pick the rule that ``rows`` (default: the bundle's validation episodes) prefer.

    The criterion is the binary balanced accuracy (Table II; Abstain positive, Think as resolved), then the
    false-abstain rate (1 - TNR) on a tie, then ``mlp`` (the paper's rule) on a full tie. Only rules the bundle
    can apply are compared (``conformal`` needs thresholds in the manifest).
    """
    from detector.evaluation import evaluation_rows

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
    from detector.bundle import CalibrationBundle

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
