"""Split-conformal maths: the one quantile every threshold in the detector uses, and the conformal decision rule.

With n calibration scores of successful episodes and k(a) = ceil((n + 1)(1 - a)), the k(a)-th smallest score
q(a) satisfies P(S <= q(a)) >= 1 - a for a fresh success of the same distribution (exchangeability; the
finite-sample correction is the +1). :func:`conformal_quantile` computes q(a); the run-time monitor's alarm band
(detector/monitor.py) and the Table II baselines' threshold (detector/baselines.py) call it too.

The conformal rule (``--decision conformal``) thresholds the fused GMM score S_GMM^F (Eq. 2) of successful
episodes held out from the detector fit (the MLP split's successes):

    S <= q(alpha)                       -> Act
    q(alpha) < S <= q(abstain_alpha)    -> Think   (the band; abstain_alpha < alpha, default alpha / 2)
    S > q(abstain_alpha)                -> Abstain

so a success is sent anywhere but Act with probability at most alpha, and straight to Abstain (without Think)
with probability at most abstain_alpha. Think re-scores with the enriched instruction and resolves to Act only
if the new fused score is at most q(alpha): the final false-abstain rate is at most alpha too. When
k(abstain_alpha) > n there is no finite upper edge (``abstain_threshold`` None): every score above q(alpha)
goes to Think. When k(alpha) > n there is no rule at all: alpha needs at least ``minimum_rows(alpha)``
successes. The paper names continuous routing as future work; this is the simplest rule with a stated rate.

Which rule a bundle decides by, and how to choose between them, is detector/decision.py's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, overload

import numpy as np
import numpy.typing as npt

from detector.constants import Decision

CONFORMAL_SCORE = "gmm_fused"
DEFAULT_ALPHA = 0.1


def conformal_rank(n: int, alpha: float) -> int:
    """k = ceil((n + 1)(1 - alpha)): the rank of the conformal quantile among n scores (may exceed n)."""
    # round() guards ceil against float noise such as 150 * (1 - 0.18) = 123.00000000000001.
    return math.ceil(round((n + 1) * (1.0 - alpha), 9))


def minimum_rows(alpha: float) -> int:
    """The fewest calibration scores for which q(alpha) is finite: ceil((n + 1)(1 - alpha)) <= n."""
    _check_level("alpha", alpha)
    n = 1
    while conformal_rank(n, alpha) > n:
        n += 1
    return n


def _check_level(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and 0.0 < float(value) < 1.0):
        raise ValueError(f"{name}: must be in (0, 1), got {value!r}")


@overload
def conformal_quantile(
    scores: npt.ArrayLike, alpha: float, *, clip_to_largest: Literal[False] = False
) -> float | None: ...


@overload
def conformal_quantile(scores: npt.ArrayLike, alpha: float, *, clip_to_largest: Literal[True]) -> float: ...


def conformal_quantile(scores: npt.ArrayLike, alpha: float, *, clip_to_largest: bool = False) -> float | None:
    """The k-th smallest of ``scores`` with k = :func:`conformal_rank`; when k > n there is no finite quantile.

    Then it is None, or with ``clip_to_largest`` the largest score (FAIL-Detect's and SAFE's convention, which
    the Table II baselines keep: the bound P(S <= q) >= 1 - alpha then no longer holds at this n).
    """
    _check_level("alpha", alpha)
    values = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    if values.size == 0:
        raise ValueError("scores: need at least one calibration score")
    if not np.isfinite(values).all():
        raise ValueError("scores: calibration scores contain NaN or Inf")
    k = conformal_rank(values.size, alpha)
    if k > values.size:
        return float(values[-1]) if clip_to_largest else None
    return float(values[k - 1])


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
