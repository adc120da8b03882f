"""The real-robot protocol (paper Table IV): the robot's episode store and the report written from it.

`att robot --mode baseline|routed --regime id|partial|full --store DIR` appends one JSON line per episode to
``DIR/episodes.jsonl``: both modes, abstentions and timings included. The gateway's own episode store keeps only
acted episodes' embeddings and outcomes (the calibration data) and no timings, so the table is built here.
`att robot report DIR` writes ``report.md`` and ``report.json`` beside it; per regime (ID, partially OOD, fully
OOD) and mode, as in the paper:

- SR: success rate in %, mean and sample std (ddof=1) over trials (the episode's index in its run: trial k of
  every task); every episode counts, abstained and errored ones are never successes; errored ones are counted
  apart. Acted episodes whose outcome the operator skipped are left out.
- T_inf: mean inference time in seconds (first observation to the end of the control loop), errored left out.
- TTFA: mean time to first action of the episodes that got one.
- Routed only: PF, prevented failures = final abstentions whose baseline episode (same regime, task and trial)
  failed (None without any baseline pair); A (T) / Ab (T) = final Act and Abstain counts, in parentheses those
  reached through Think.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients import report

STORE_FILE = "episodes.jsonl"
STORE_VERSION = 1
MODES = ("baseline", "routed")
REGIMES = ("id", "partial", "full")
REGIME_NAMES = {"id": "ID", "partial": "Partially OOD", "full": "Fully OOD"}
# Statuses (clients.robot.runner) of episodes that ended on a failure of the system, not of the task.
ERRORED = ("gateway_error", "deadline_missed", "robot_error")
# Table IV of the paper (SmolVLA fine-tuned on an SO-ARM 101; 30 rollouts per regime and method).
PAPER_TABLE_IV = {
    "id": {"baseline_sr": 90.0, "baseline_t_inf_s": 114.8, "routed_sr": 96.7, "pf": 0, "t_inf_s": 108.6},
    "partial": {"baseline_sr": 36.7, "baseline_t_inf_s": 190.3, "routed_sr": 50.0, "pf": 11, "t_inf_s": 78.2},
    "full": {"baseline_sr": 6.7, "baseline_t_inf_s": 207.3, "routed_sr": 13.3, "pf": 23, "t_inf_s": 25.1},
}


@dataclass(frozen=True)
class RobotEpisode:
    """One episode as the robot client saw it (one line of the store)."""

    mode: str
    regime: str
    task: str  # the instruction
    trial: int  # 1-based index of the episode in its run
    status: str
    decision: str | None
    initial_decision: str | None
    success: bool | None
    steps: int
    ttfa_s: float | None
    inference_s: float | None
    model_s: float
    episode_id: str | None = None
    recorded_at: str = ""
    tags: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.regime not in REGIMES:
            raise ValueError(f"regime: must be one of {', '.join(REGIMES)}, got {self.regime!r}")
        if self.trial < 1:
            raise ValueError(f"trial: must be >= 1, got {self.trial}")

    @property
    def errored(self) -> bool:
        return self.status in ERRORED

    @property
    def through_think(self) -> bool:
        return self.initial_decision == "think"

    @property
    def pair_key(self) -> tuple[str, str, int]:
        return self.regime, self.task, self.trial


class RobotEpisodeStore:
    """``DIR/episodes.jsonl``, appended one line per episode (flushed, so a crash loses no ended episode)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.path = self.directory / STORE_FILE

    def append(self, episode: RobotEpisode) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        row = {"version": STORE_VERSION, **asdict(episode), "tags": dict(episode.tags)}
        if not row["recorded_at"]:
            row["recorded_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        with self.path.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(row, sort_keys=True) + "\n")
            handle.flush()

    def episodes(self) -> Iterator[RobotEpisode]:
        """Every stored episode, oldest first; a malformed line is an error naming the file and line."""
        if not self.path.is_file():
            raise ValueError(
                f"store: {self.path} does not exist (run `att robot ... --store {self.directory}`)"
            )
        with self.path.open(encoding="utf-8") as handle:
            for number, line in enumerate(handle, 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                    if row.pop("version", None) != STORE_VERSION:
                        raise ValueError(f"version: expected {STORE_VERSION}")
                    yield RobotEpisode(**row)
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"store: {self.path} line {number}: {exc}") from None


@dataclass
class ModeStats(report.ModeStats):
    trials: int = 0
    model_mean_s: float | None = None


@dataclass
class RoutedStats(ModeStats, report.RoutedCounts):
    pass


@dataclass
class RegimeRow:
    regime: str
    baseline: ModeStats | None = None
    routed: RoutedStats | None = None
    ttfa_overhead_s: float | None = None  # routed TTFA - baseline TTFA
    paper: Mapping[str, float] = field(default_factory=dict)


def _fill(stats: ModeStats, episodes: list[RobotEpisode]) -> None:
    counted = [e for e in episodes if e.errored or e.decision != "act" or e.success is not None]
    rates = list(report.count_outcomes(stats, counted, lambda e: e.trial).values())
    stats.trials = len(rates)
    stats.sr_mean = float(np.mean(rates)) if rates else None
    stats.sr_std = float(np.std(rates, ddof=1)) if len(rates) > 1 else None
    report.fill_times(stats, episodes)
    stats.model_mean_s = report.mean([e.model_s for e in episodes if not e.errored])


def build_report(episodes: Iterable[RobotEpisode]) -> list[RegimeRow]:
    """One row per regime that was run, in the paper's order; a later run of the same episode replaces the
    earlier one (same mode, regime, task and trial)."""
    latest: dict[tuple[str, tuple[str, str, int]], RobotEpisode] = {}
    for e in episodes:
        latest[(e.mode, e.pair_key)] = e
    eps = list(latest.values())
    baseline_by_pair = {e.pair_key: e for e in eps if e.mode == "baseline" and not e.errored}
    rows = []
    for regime in REGIMES:
        of = {m: [e for e in eps if e.regime == regime and e.mode == m] for m in MODES}
        if not of["baseline"] and not of["routed"]:
            continue
        row = RegimeRow(regime=regime, paper=PAPER_TABLE_IV[regime])
        if of["baseline"]:
            row.baseline = ModeStats()
            _fill(row.baseline, of["baseline"])
        if of["routed"]:
            rs = RoutedStats()
            _fill(rs, of["routed"])
            ok = [e for e in of["routed"] if not e.errored]
            report.count_decisions(rs, ok)
            paired = [(e, baseline_by_pair[e.pair_key]) for e in ok if e.pair_key in baseline_by_pair]
            report.count_against_baseline(rs, [(e, b) for e, b in paired if b.success is not None])
            row.routed = rs
        if row.baseline and row.routed and row.baseline.ttfa_mean_s is not None:
            if row.routed.ttfa_mean_s is not None:
                row.ttfa_overhead_s = row.routed.ttfa_mean_s - row.baseline.ttfa_mean_s
        rows.append(row)
    return rows


def _sr(stats: ModeStats | None) -> str:
    """SR mean ± std (no std from one trial), with the episodes counted and the errored ones among them."""
    if stats is None or stats.sr_mean is None:
        return "–"
    std = f" ± {stats.sr_std:.1f}" if stats.sr_std is not None else ""
    return f"{stats.sr_mean:.1f}{std} (n={stats.episodes}{f', {stats.errored} errored' if stats.errored else ''})"


def to_markdown(rows: Sequence[RegimeRow], title: str = "Real-robot evaluation (Table IV protocol)") -> str:
    lines = [
        f"# {title}",
        "",
        "| Regime | Baseline SR (%) | Baseline T_inf (s) | Baseline TTFA (s) | Ours SR (%) | PF | A (T) / Ab (T) "
        "| Ours T_inf (s) | Ours TTFA (s) | TTFA overhead (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        b, o = r.baseline, r.routed
        decisions = (
            f"{o.act} ({o.act_through_think}) / {o.abstain} ({o.abstain_through_think})"
            if o is not None
            else "–"
        )
        pf = "–" if o is None or o.prevented_failures is None else f"{o.prevented_failures} of {o.abstain}"
        lines.append(
            f"| {REGIME_NAMES[r.regime]} | {_sr(b)} | {report.fmt(b.t_inf_mean_s if b else None, 1)} "
            f"| {report.fmt(b.ttfa_mean_s if b else None, 3)} | {_sr(o)} | {pf} | {decisions} "
            f"| {report.fmt(o.t_inf_mean_s if o else None, 1)} | {report.fmt(o.ttfa_mean_s if o else None, 3)} "
            f"| {report.fmt(r.ttfa_overhead_s, 3)} |"
        )
    lines += [
        "",
        "SR: mean ± sample std over trials; abstained and errored episodes count as failures. PF: abstentions whose "
        "baseline episode (same regime, task, trial) failed. A (T) / Ab (T): final Act / Abstain, in parentheses "
        "through Think. T_inf: first observation to the end of the control loop. TTFA: to the first action.",
        "",
        "The paper (SmolVLA fine-tuned on an SO-ARM 101, 30 rollouts per regime and method):",
        "",
        "| Regime | Baseline SR (%) | Baseline T_inf (s) | Ours SR (%) | PF | Ours T_inf (s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for regime in REGIMES:
        p = PAPER_TABLE_IV[regime]
        lines.append(
            f"| {REGIME_NAMES[regime]} | {p['baseline_sr']} | {p['baseline_t_inf_s']} | {p['routed_sr']} "
            f"| {p['pf']} | {p['t_inf_s']} |"
        )
    return "\n".join(lines) + "\n"


def to_json_dict(rows: Sequence[RegimeRow]) -> dict[str, Any]:
    return {"rows": [asdict(r) for r in rows], "paper": PAPER_TABLE_IV}


def write_report(store: RobotEpisodeStore, out_dir: str | Path | None = None) -> dict[str, Path]:
    """report.md and report.json into ``out_dir`` (default: the store's directory); returns their paths."""
    rows = build_report(store.episodes())
    if not rows:
        raise ValueError(f"store: {store.path} holds no episodes")
    return report.write_report_files(
        out_dir if out_dir is not None else store.directory, to_markdown(rows), to_json_dict(rows)
    )
