"""The simulation report (paper Table III) from episode records: markdown, JSON and CSV (pooled rows last).

Per suite and variant, for each mode that was run:

- SR: success rate in %, mean and sample std (ddof=1) over seeds. Every planned episode counts in the
  denominator; errored and abstained episodes are never successes. Errored episodes are also counted apart.
- T_inf: mean episode inference time in seconds (first request to end, env steps included), errored
  episodes left out.
- TTFA: mean time to first action (episodes that got an action). The routed overhead is given per path, as
  the paper does: routed TTFA of episodes acted on straight away, and of those acted on through Think, each minus
  the baseline TTFA of the same suite and variant.
- Routed only: PF, prevented failures = final abstentions on episodes whose baseline run failed (needs the
  baseline of the same episode; None when it was not run); A (T) / Ab (T) = final Act and Abstain counts,
  in parentheses those reached through Think; steps saved by abstaining (the suite step limit each) and the
  time saved against the baseline of the same episodes.

Beside the per-suite rows, ``suite_totals`` pools the episodes over suites: one row per variant (suite ``all``)
when more than one suite ran, and one row over everything (suite and variant ``all``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients import report
from clients.sim.records import EpisodeRecord

SUITE_NAMES = {
    "libero_goal": "Goal",
    "libero_object": "Object",
    "libero_spatial": "Spatial",
    "libero_10": "Long",
    "libero_90": "LIBERO-90",
}
# LIBERO-PRO suffix -> the paper's name of the shift.
VARIANT_NAMES = {"base": "base", "object": "object", "swap": "position", "lan": "semantic", "task": "task"}
# The pooled rows of suite_totals.
ALL = "all"
SUITE_ORDER = ("libero_goal", "libero_object", "libero_spatial", "libero_10", "libero_90")
VARIANT_ORDER = ("base", "object", "swap", "lan", "task")


@dataclass
class ModeStats(report.ModeStats):
    seeds: int = 0
    sr_per_seed: dict[str, float] = field(default_factory=dict)
    steps_mean: float | None = None


@dataclass
class RoutedStats(ModeStats, report.RoutedCounts):
    ttfa_act_mean_s: float | None = None  # Act straight away
    ttfa_think_mean_s: float | None = None  # Act reached through Think
    steps_saved: int = 0
    time_saved_s: float | None = None  # vs the baseline run of the same episodes
    # steps_saved x the run's mean time per executed step: an estimate where no baseline was run
    time_saved_est_s: float | None = None
    # The gateway's run-time monitor: acted episodes it stopped, of those the ones whose baseline
    # run failed (caught) or succeeded (stopped needlessly), and the env steps the stops saved.
    monitor_stopped: int = 0
    monitor_failures_caught: int | None = None
    monitor_successes_stopped: int | None = None
    monitor_steps_saved: int = 0


@dataclass
class ReportRow:
    suite: str
    variant: str
    baseline: ModeStats | None = None
    routed: RoutedStats | None = None
    ttfa_overhead_act_s: float | None = None  # routed TTFA (Act straight away) - baseline TTFA
    ttfa_overhead_think_s: float | None = None  # routed TTFA (Act through Think) - baseline TTFA


def _fill_common(stats: ModeStats, recs: list[EpisodeRecord]) -> None:
    rates = dict(sorted(report.count_outcomes(stats, recs, lambda r: r.seed).items()))
    stats.seeds = len(rates)
    stats.sr_per_seed = {str(s): v for s, v in rates.items()}
    vals = list(rates.values())
    stats.sr_mean = float(np.mean(vals)) if vals else None
    stats.sr_std = float(np.std(vals, ddof=1)) if len(vals) > 1 else (0.0 if vals else None)
    report.fill_times(stats, recs)
    stats.steps_mean = report.mean([float(r.steps) for r in recs if not r.errored])


def _order(key: tuple[str, str]) -> tuple[int, str, int, str]:
    s, v = key
    return (
        SUITE_ORDER.index(s) if s in SUITE_ORDER else 99,
        s,
        VARIANT_ORDER.index(v) if v in VARIANT_ORDER else 99,
        v,
    )


def _seconds_per_step(recs: Sequence[EpisodeRecord]) -> float | None:
    executed = [r for r in recs if not r.errored and r.steps > 0 and r.inference_s is not None]
    total_steps = sum(r.steps for r in executed)
    return sum(float(r.inference_s or 0.0) for r in executed) / total_steps if total_steps else None


def _row(
    suite: str,
    variant: str,
    recs: Sequence[EpisodeRecord],
    baseline_by_pair: dict[str, EpisodeRecord],
    s_per_step: float | None,
) -> ReportRow:
    row = ReportRow(suite=suite, variant=variant)
    baseline = [r for r in recs if r.mode == "baseline"]
    routed = [r for r in recs if r.mode == "routed"]
    if baseline:
        row.baseline = ModeStats()
        _fill_common(row.baseline, baseline)
    if routed:
        rs = RoutedStats()
        _fill_common(rs, routed)
        ok = [r for r in routed if not r.errored]
        report.count_decisions(rs, ok)
        rs.steps_saved = sum(r.saved_steps for r in ok if r.decision == "abstain")
        rs.time_saved_est_s = rs.steps_saved * s_per_step if s_per_step is not None else None
        rs.ttfa_act_mean_s = report.mean(
            [r.ttfa_s for r in ok if r.ttfa_s is not None and not r.through_think]
        )
        rs.ttfa_think_mean_s = report.mean([r.ttfa_s for r in ok if r.ttfa_s is not None and r.through_think])
        # PF and time saved need the baseline of the same episode, and a baseline that did not error.
        paired = [
            (r, baseline_by_pair[r.pair_key])
            for r in ok
            if r.pair_key in baseline_by_pair and not baseline_by_pair[r.pair_key].errored
        ]
        report.count_against_baseline(rs, paired)
        if paired:
            saved = [
                b.inference_s - r.inference_s
                for r, b in paired
                if r.inference_s is not None and b.inference_s is not None
            ]
            rs.time_saved_s = float(np.sum(saved)) if saved else None
        _fill_monitor(rs, ok, paired)
        row.routed = rs
    if row.baseline is not None and row.routed is not None and row.baseline.ttfa_mean_s is not None:
        if row.routed.ttfa_act_mean_s is not None:
            row.ttfa_overhead_act_s = row.routed.ttfa_act_mean_s - row.baseline.ttfa_mean_s
        if row.routed.ttfa_think_mean_s is not None:
            row.ttfa_overhead_think_s = row.routed.ttfa_think_mean_s - row.baseline.ttfa_mean_s
    return row


def _fill_monitor(
    rs: RoutedStats, ok: Sequence[EpisodeRecord], paired: Sequence[tuple[EpisodeRecord, EpisodeRecord]]
) -> None:
    stopped = [r for r in ok if r.monitor_stop_step > 0]
    rs.monitor_stopped = len(stopped)
    rs.monitor_steps_saved = sum(r.saved_steps for r in stopped)
    if paired:
        rs.monitor_failures_caught = sum(r.monitor_stop_step > 0 and not b.success for r, b in paired)
        rs.monitor_successes_stopped = sum(r.monitor_stop_step > 0 and b.success for r, b in paired)


def monitor_markdown(rows: Sequence[ReportRow]) -> str:
    """Table III's monitor columns (a section of its own, when the monitor stopped any episode)."""
    watched = [r for r in rows if r.routed is not None and r.routed.monitor_stopped]
    if not watched:
        return ""

    def count(value: int | None) -> str:
        return "–" if value is None else str(value)

    lines = [
        "",
        "### Run-time monitor",
        "",
        "| Suite | Variant | Stopped by the monitor | Failures caught | Successes stopped | Steps saved |",
        "|---|---|---|---|---|---|",
    ]
    for r in watched:
        m = r.routed
        assert m is not None  # noqa: S101  (narrowing: filtered above)
        lines.append(
            f"| {SUITE_NAMES.get(r.suite, r.suite)} | {VARIANT_NAMES.get(r.variant, r.variant)} | "
            f"{m.monitor_stopped} | {count(m.monitor_failures_caught)} | {count(m.monitor_successes_stopped)} "
            f"| {m.monitor_steps_saved} |"
        )
    lines += [
        "",
        "Failures caught / successes stopped: monitor-stopped episodes whose baseline run of the same episode "
        "failed / succeeded (– without baseline runs); steps saved: the env steps left when it stopped.",
    ]
    return "\n".join(lines) + "\n"


def build_report(records: Iterable[EpisodeRecord]) -> list[ReportRow]:
    """Rows in the paper's order (Goal, Object, Spatial, Long; base, object, position, semantic, task)."""
    recs = list(records)
    groups: dict[tuple[str, str], list[EpisodeRecord]] = {}
    for r in recs:
        groups.setdefault((r.suite, r.variant), []).append(r)
    baseline_by_pair = {r.pair_key: r for r in recs if r.mode == "baseline"}
    s_per_step = _seconds_per_step(recs)
    return [
        _row(key[0], key[1], groups[key], baseline_by_pair, s_per_step) for key in sorted(groups, key=_order)
    ]


def suite_totals(records: Iterable[EpisodeRecord]) -> list[ReportRow]:
    """The episodes pooled over suites: per variant (when more than one suite ran), then over everything.

    SR mean ± std is over seeds of the pooled episodes; counts are sums; T_inf and TTFA are episode means.
    """
    recs = list(records)
    if not recs:
        return []
    baseline_by_pair = {r.pair_key: r for r in recs if r.mode == "baseline"}
    s_per_step = _seconds_per_step(recs)
    rows = []
    if len({r.suite for r in recs}) > 1:
        variants = sorted({r.variant for r in recs}, key=lambda v: _order((ALL, v)))
        for variant in variants:
            pooled = [r for r in recs if r.variant == variant]
            rows.append(_row(ALL, variant, pooled, baseline_by_pair, s_per_step))
    rows.append(_row(ALL, ALL, recs, baseline_by_pair, s_per_step))
    return rows


def totals(rows: Sequence[ReportRow]) -> dict[str, Any]:
    """Whole-run figures the paper quotes: added successes, abstentions that prevented failures."""
    out: dict[str, Any] = {"episodes": {}, "errored": {}}
    for mode in ("baseline", "routed"):
        stats = [getattr(r, mode) for r in rows if getattr(r, mode) is not None]
        out["episodes"][mode] = sum(s.episodes for s in stats)
        out["errored"][mode] = sum(s.errored for s in stats)
        out.setdefault("successes", {})[mode] = sum(s.successes for s in stats)
    routed = [r.routed for r in rows if r.routed is not None]
    out["abstentions"] = sum(s.abstain for s in routed)
    pf = [s.prevented_failures for s in routed if s.prevented_failures is not None]
    out["prevented_failures"] = sum(pf) if pf else None
    both = [(r.baseline, r.routed) for r in rows if r.baseline is not None and r.routed is not None]
    if both:
        out["added_successes"] = sum(o.successes - b.successes for b, o in both)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Output


def _sr(stats: ModeStats | None) -> str:
    return "–" if stats is None else report.sr_text(stats.sr_mean, stats.sr_std, 2)


def _decisions(rs: RoutedStats | None) -> str:
    if rs is None:
        return "–"
    return f"{rs.act} ({rs.act_through_think}) / {rs.abstain} ({rs.abstain_through_think})"


def _markdown_row(r: ReportRow, suite: str) -> str:
    variant = VARIANT_NAMES.get(r.variant, r.variant)
    if variant != r.variant:
        variant = f"{variant} (`{r.variant}`)"
    b, o = r.baseline, r.routed
    pf = "–" if o is None or o.prevented_failures is None else str(o.prevented_failures)
    ttfa = f"{report.fmt(b.ttfa_mean_s if b else None, 3)} / {report.fmt(o.ttfa_mean_s if o else None, 3)}"
    overhead = f"{report.fmt(r.ttfa_overhead_act_s, 3)} / {report.fmt(r.ttfa_overhead_think_s, 3)}"
    eps = (
        f"{b.episodes if b else 0} ({b.errored if b else 0}) / {o.episodes if o else 0} "
        f"({o.errored if o else 0})"
    )
    return (
        f"| {suite} | {variant} | {_sr(b)} | {report.fmt(b.t_inf_mean_s if b else None, 2)} | {_sr(o)} | {pf} | "
        f"{_decisions(o)} | {report.fmt(o.t_inf_mean_s if o else None, 2)} | {ttfa} | {overhead} | {eps} |"
    )


def to_markdown(
    rows: Sequence[ReportRow], title: str = "Simulation evaluation", pooled: Sequence[ReportRow] = ()
) -> str:
    """Table III: the per-suite rows, then ``pooled`` (suite_totals) under "All suites"."""
    header = (
        "| Suite | Variant | Baseline SR (%) ↑ | Baseline T_inf (s) ↓ | Ours SR (%) ↑ | PF | A (T) / Ab (T) "
        "| Ours T_inf (s) ↓ | TTFA base / ours (s) | TTFA overhead Act / Think (s) "
        "| Episodes (errored) base / ours |"
    )
    lines = [f"## {title}", "", header, "|" + "---|" * 11]
    last_suite = None
    for r in rows:
        suite = SUITE_NAMES.get(r.suite, r.suite) if r.suite != last_suite else ""
        last_suite = r.suite
        lines.append(_markdown_row(r, suite))
    for i, r in enumerate(pooled):
        lines.append(_markdown_row(r, "**All suites**" if i == 0 else ""))
    t = totals(rows)
    lines += [
        "",
        f"Totals: {json.dumps(t, sort_keys=True)}",
        "",
        "SR over all planned episodes (errored and abstained count as not successful), mean ± std over seeds; "
        "PF = final abstentions on episodes whose baseline run failed; A (T) / Ab (T) = final Act / Abstain, "
        "in parentheses through Think; T_inf = mean episode time (first request to end, env steps included); "
        "TTFA = time to first action; its overhead = routed TTFA minus baseline TTFA, for episodes acted on "
        "straight away (Act) and through Think (Think). All suites: the episodes pooled over suites, per "
        "variant and over every variant (`all`).",
    ]
    return "\n".join(lines) + "\n" + monitor_markdown([*rows, *pooled])


CSV_COLUMNS = (
    "suite",
    "variant",
    "baseline_episodes",
    "baseline_errored",
    "baseline_sr_mean",
    "baseline_sr_std",
    "baseline_t_inf_s",
    "baseline_ttfa_s",
    "routed_episodes",
    "routed_errored",
    "routed_sr_mean",
    "routed_sr_std",
    "prevented_failures",
    "act",
    "act_through_think",
    "abstain",
    "abstain_through_think",
    "routed_t_inf_s",
    "routed_ttfa_s",
    "ttfa_act_s",
    "ttfa_think_s",
    "ttfa_overhead_act_s",
    "ttfa_overhead_think_s",
    "steps_saved",
    "time_saved_s",
    "time_saved_est_s",
    "monitor_stopped",
    "monitor_failures_caught",
    "monitor_successes_stopped",
    "monitor_steps_saved",
)


def to_csv_rows(rows: Sequence[ReportRow]) -> list[dict[str, Any]]:
    out = []
    for r in rows:
        b, o = r.baseline, r.routed
        out.append(
            {
                "suite": r.suite,
                "variant": r.variant,
                "baseline_episodes": b.episodes if b else "",
                "baseline_errored": b.errored if b else "",
                "baseline_sr_mean": b.sr_mean if b else "",
                "baseline_sr_std": b.sr_std if b else "",
                "baseline_t_inf_s": b.t_inf_mean_s if b else "",
                "baseline_ttfa_s": b.ttfa_mean_s if b else "",
                "routed_episodes": o.episodes if o else "",
                "routed_errored": o.errored if o else "",
                "routed_sr_mean": o.sr_mean if o else "",
                "routed_sr_std": o.sr_std if o else "",
                "prevented_failures": o.prevented_failures if o and o.prevented_failures is not None else "",
                "act": o.act if o else "",
                "act_through_think": o.act_through_think if o else "",
                "abstain": o.abstain if o else "",
                "abstain_through_think": o.abstain_through_think if o else "",
                "routed_t_inf_s": o.t_inf_mean_s if o else "",
                "routed_ttfa_s": o.ttfa_mean_s if o else "",
                "ttfa_act_s": o.ttfa_act_mean_s if o else "",
                "ttfa_think_s": o.ttfa_think_mean_s if o else "",
                "ttfa_overhead_act_s": r.ttfa_overhead_act_s,
                "ttfa_overhead_think_s": r.ttfa_overhead_think_s,
                "steps_saved": o.steps_saved if o else "",
                "time_saved_est_s": o.time_saved_est_s if o and o.time_saved_est_s is not None else "",
                "time_saved_s": o.time_saved_s if o and o.time_saved_s is not None else "",
                "monitor_stopped": o.monitor_stopped if o else "",
                "monitor_failures_caught": o.monitor_failures_caught if o else "",
                "monitor_successes_stopped": o.monitor_successes_stopped if o else "",
                "monitor_steps_saved": o.monitor_steps_saved if o else "",
            }
        )
        for k, v in out[-1].items():
            if v is None:
                out[-1][k] = ""
    return out


def to_json_dict(
    rows: Sequence[ReportRow], extra: dict[str, Any] | None = None, pooled: Sequence[ReportRow] = ()
) -> dict[str, Any]:
    return {
        "rows": [asdict(r) for r in rows],
        "suite_totals": [asdict(r) for r in pooled],
        "totals": totals(rows),
        **(extra or {}),
    }


def write_report(
    records: Iterable[EpisodeRecord],
    out_dir: str | Path,
    *,
    extra: dict[str, Any] | None = None,
    title: str = "Simulation evaluation",
) -> dict[str, Path]:
    """Writes report.md, report.json and report.csv into ``out_dir``; returns their paths."""
    records = list(records)
    rows, pooled = build_report(records), suite_totals(records)
    return report.write_report_files(
        out_dir,
        to_markdown(rows, title, pooled),
        to_json_dict(rows, extra, pooled),
        CSV_COLUMNS,
        to_csv_rows([*rows, *pooled]),
    )
