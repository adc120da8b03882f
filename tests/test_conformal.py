"""The split-conformal maths (detector/conformal.py): the rank and its float guard, the quantile every threshold
uses (the conformal rule's, the monitor band's, the Table II baselines'), and its errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from detector.baselines import conformal_threshold
from detector.conformal import conformal_quantile, conformal_rank, minimum_rows


def test_the_rank_is_exact_where_float_arithmetic_is_not() -> None:
    # 150 * (1 - 0.18) is 123 exactly, but 123.00000000000001 in floats: a bare ceil would take rank 124.
    assert math.ceil(150 * (1 - 0.18)) == 124
    assert conformal_rank(149, 0.18) == 123
    assert conformal_rank(9, 0.1) == 9  # ceil(10 * 0.9)
    assert conformal_rank(10, 0.05) == 11  # beyond n: no finite quantile
    scores = np.arange(1.0, 150.0)
    assert conformal_quantile(scores, 0.18) == 123.0


def test_beyond_the_largest_score_there_is_none_unless_clipping_is_asked_for() -> None:
    scores = np.arange(1.0, 11.0)
    assert conformal_quantile(scores, 0.05) is None
    assert conformal_quantile(scores, 0.05, clip_to_largest=True) == 10.0
    assert conformal_quantile(scores, 0.2, clip_to_largest=True) == conformal_quantile(scores, 0.2) == 9.0
    assert minimum_rows(0.05) == 19 and conformal_quantile(np.arange(19.0), 0.05) == 18.0


def test_the_baselines_threshold_is_the_same_quantile_clipped() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 3, 10, 47, 149):
        for alpha in (0.05, 0.1, 0.18, 0.2, 0.5):
            scores = rng.gamma(2.0, 3.0, size=n)
            assert conformal_threshold(scores, alpha) == conformal_quantile(
                scores, alpha, clip_to_largest=True
            )


@pytest.mark.parametrize(
    ("scores", "alpha", "message"),
    [
        ([], 0.1, "scores: need at least one calibration score"),
        ([1.0, np.nan], 0.1, "scores: calibration scores contain NaN or Inf"),
        ([1.0, np.inf], 0.1, "scores: calibration scores contain NaN or Inf"),
        ([1.0], 0.0, r"alpha: must be in \(0, 1\)"),
        ([1.0], 1.0, r"alpha: must be in \(0, 1\)"),
        ([1.0], "0.1", r"alpha: must be in \(0, 1\)"),
    ],
)
def test_bad_input_names_the_argument(scores: list[float], alpha: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        conformal_quantile(scores, alpha)
    with pytest.raises(ValueError, match=message):
        conformal_quantile(scores, alpha, clip_to_largest=True)
