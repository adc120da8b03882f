"""The pieces the sim and robot reports share (clients.report): counting, printing numbers, writing the files."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass

import pytest

from clients import report


@dataclass(frozen=True)
class _Episode:
    group: int
    success: bool | None = False
    errored: bool = False
    decision: str | None = None
    through_think: bool = False
    inference_s: float | None = 1.0
    ttfa_s: float | None = 0.5


def test_count_outcomes_counts_errored_as_failures_and_keeps_the_groups_first_seen_order() -> None:
    episodes = [
        _Episode(2, success=True),
        _Episode(2, success=True, errored=True),  # an errored episode is never a success
        _Episode(0, success=None),
        _Episode(2, success=False),
        _Episode(0, success=True),
    ]
    stats = report.ModeStats()
    rates = report.count_outcomes(stats, episodes, lambda e: e.group)
    assert list(rates) == [2, 0]
    assert rates[2] == pytest.approx(100.0 / 3)
    assert rates[0] == 50.0
    assert (stats.episodes, stats.errored, stats.successes) == (5, 1, 2)


def test_fill_times_leaves_out_errored_episodes_and_missing_times() -> None:
    stats = report.ModeStats()
    report.fill_times(
        stats,
        [
            _Episode(0, inference_s=2.0, ttfa_s=None),
            _Episode(0, inference_s=4.0, ttfa_s=0.25),
            _Episode(0, inference_s=100.0, ttfa_s=100.0, errored=True),
            _Episode(0, inference_s=None, ttfa_s=0.75),
        ],
    )
    assert stats.t_inf_mean_s == 3.0
    assert stats.ttfa_mean_s == 0.5
    empty = report.ModeStats()
    report.fill_times(empty, [_Episode(0, errored=True)])
    assert empty.t_inf_mean_s is None and empty.ttfa_mean_s is None


def test_count_decisions_and_the_baseline_pairs() -> None:
    counts = report.RoutedCounts()
    routed = [
        _Episode(0, decision="act"),
        _Episode(0, decision="act", through_think=True),
        _Episode(0, decision="abstain", through_think=True),
        _Episode(0, decision="abstain"),
        _Episode(0, decision=None),  # no decision (a stream that never started) is neither
    ]
    report.count_decisions(counts, routed)
    assert (counts.act, counts.act_through_think, counts.abstain, counts.abstain_through_think) == (
        2,
        1,
        2,
        1,
    )

    report.count_against_baseline(counts, [])
    assert counts.paired_with_baseline == 0
    assert counts.prevented_failures is None and counts.abstain_on_baseline_success is None
    failed, succeeded = _Episode(0, success=False), _Episode(0, success=True)
    pairs = [(routed[2], failed), (routed[3], succeeded), (routed[0], failed)]
    report.count_against_baseline(counts, pairs)
    assert (counts.paired_with_baseline, counts.prevented_failures, counts.abstain_on_baseline_success) == (
        3,
        1,
        1,
    )


def test_numbers_print_with_their_digits_and_a_dash_when_missing() -> None:
    assert report.fmt(1.23456, 1) == "1.2"
    assert report.fmt(1.23456, 3) == "1.235"
    assert report.fmt(2, 2) == "2.00"
    assert report.fmt(None, 2) == "–"
    assert report.fmt(math.nan, 2) == "–"
    assert report.sr_text(83.333, 15.275, 2) == "83.33 ± 15.28"
    assert report.sr_text(83.333, 15.275, 1) == "83.3 ± 15.3"
    assert report.sr_text(50.0, None, 1) == "50.0 ± –"
    assert report.sr_text(None, 1.0, 1) == "–"
    assert report.mean([]) is None
    assert report.mean([1.0, 2.0]) == 1.5


def test_write_report_files(tmp_path) -> None:
    paths = report.write_report_files(tmp_path / "a", "# title\n", {"b": 1, "a": [1.5]})
    assert set(paths) == {"markdown", "json"}
    assert paths["markdown"].read_text(encoding="utf-8") == "# title\n"
    assert paths["json"].read_text(encoding="utf-8") == json.dumps({"a": [1.5], "b": 1}, indent=2)
    assert not (tmp_path / "a" / "report.csv").exists()

    paths = report.write_report_files(
        tmp_path / "b", "", {}, csv_columns=("x", "y"), csv_rows=[{"x": 1, "y": ""}, {"y": 2, "x": "–"}]
    )
    assert paths["csv"] == tmp_path / "b" / "report.csv"
    with paths["csv"].open(newline="", encoding="utf-8") as handle:
        assert list(csv.reader(handle)) == [["x", "y"], ["1", ""], ["–", "2"]]
