"""What the simulation and the real-robot reports share: the figures of one mode, how episodes are counted into
them, how a number is printed, and how the report files are written.

Each report (clients.sim.report: paper Table III; clients.robot.report: Table IV) adds its own grouping (seeds or
trials), its own figures and its own tables. It reads its own episode type; this module needs only what
:class:`Episode` names.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np


class Episode(Protocol):
    """An ended episode as a report reads it."""

    @property
    def errored(self) -> bool:
        """Ended on a failure of the system (gateway, policy, robot), not of the task."""
        ...

    @property
    def success(self) -> bool | None: ...

    @property
    def decision(self) -> str | None:
        """Routed only: the final decision ("act" or "abstain")."""
        ...

    @property
    def through_think(self) -> bool:
        """Routed only: the first decision was Think."""
        ...

    @property
    def inference_s(self) -> float | None: ...

    @property
    def ttfa_s(self) -> float | None: ...


@dataclass
class ModeStats:
    """One mode's episodes (baseline or routed) in one row of a report."""

    episodes: int = 0
    errored: int = 0
    successes: int = 0
    sr_mean: float | None = None  # %
    sr_std: float | None = None  # %
    t_inf_mean_s: float | None = None
    ttfa_mean_s: float | None = None


@dataclass
class RoutedCounts:
    """The routed mode's final decisions, and what its abstentions did against the baseline run of the same
    episode (None where no baseline was paired)."""

    act: int = 0
    act_through_think: int = 0
    abstain: int = 0
    abstain_through_think: int = 0
    prevented_failures: int | None = None
    abstain_on_baseline_success: int | None = None  # unnecessary abstentions
    paired_with_baseline: int = 0


def mean(values: Sequence[float]) -> float | None:
    """The mean, None for no values."""
    return float(np.mean(values)) if len(values) else None


def count_outcomes[E: Episode](
    stats: ModeStats, episodes: Sequence[E], group: Callable[[E], int]
) -> dict[int, float]:
    """Counts ``episodes`` into ``stats`` (episodes, errored, successes) and returns the success rate in % of each
    group (seed or trial), in the order the groups first appear. Errored episodes are never successes."""
    stats.episodes = len(episodes)
    stats.errored = sum(e.errored for e in episodes)
    stats.successes = sum(bool(e.success) and not e.errored for e in episodes)
    by_group: dict[int, list[E]] = {}
    for e in episodes:
        by_group.setdefault(group(e), []).append(e)
    return {
        g: 100.0 * sum(bool(e.success) and not e.errored for e in es) / len(es) for g, es in by_group.items()
    }


def fill_times(stats: ModeStats, episodes: Sequence[Episode]) -> None:
    """Mean T_inf and TTFA of the episodes that did not error (and have the time)."""
    ok = [e for e in episodes if not e.errored]
    stats.t_inf_mean_s = mean([e.inference_s for e in ok if e.inference_s is not None])
    stats.ttfa_mean_s = mean([e.ttfa_s for e in ok if e.ttfa_s is not None])


def count_decisions(counts: RoutedCounts, episodes: Iterable[Episode]) -> None:
    """Final Act and Abstain counts of routed episodes that did not error, and of those the ones through Think."""
    for e in episodes:
        if e.decision == "act":
            counts.act += 1
            counts.act_through_think += int(e.through_think)
        elif e.decision == "abstain":
            counts.abstain += 1
            counts.abstain_through_think += int(e.through_think)


def count_against_baseline(counts: RoutedCounts, paired: Sequence[tuple[Episode, Episode]]) -> None:
    """From (routed, baseline) pairs of the same episode: prevented failures (abstentions whose baseline failed)
    and unnecessary abstentions (whose baseline succeeded); both stay None without pairs."""
    counts.paired_with_baseline = len(paired)
    if paired:
        counts.prevented_failures = sum(r.decision == "abstain" and not b.success for r, b in paired)
        counts.abstain_on_baseline_success = sum(
            r.decision == "abstain" and bool(b.success) for r, b in paired
        )


def fmt(value: float | None, digits: int) -> str:
    """A number with ``digits`` decimals; a dash for a missing one (None or NaN)."""
    return "–" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def sr_text(sr_mean: float | None, sr_std: float | None, digits: int) -> str:
    """A success rate as the tables print it, ``mean ± std`` (a dash for a missing std); a dash without a mean."""
    return "–" if sr_mean is None else f"{sr_mean:.{digits}f} ± {fmt(sr_std, digits)}"


def write_report_files(
    out_dir: str | Path,
    markdown: str,
    json_dict: Mapping[str, Any],
    csv_columns: Sequence[str] = (),
    csv_rows: Iterable[Mapping[str, Any]] = (),
) -> dict[str, Path]:
    """report.md, report.json and (with ``csv_columns``) report.csv into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "report.md", "json": out / "report.json"}
    paths["markdown"].write_text(markdown, encoding="utf-8")
    paths["json"].write_text(json.dumps(json_dict, indent=2, sort_keys=True), encoding="utf-8")
    if csv_columns:
        paths["csv"] = out / "report.csv"
        with paths["csv"].open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(csv_columns))
            writer.writeheader()
            writer.writerows(csv_rows)
    return paths
