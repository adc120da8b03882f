"""The index page: index.md and index.html rendered from the templates in templates/, and summary.json.

The context holds only text and tables read from the stages' outputs; the two templates lay out the same
sections and rows, the HTML one escaped (autoescape), the Markdown one as written. Every table of the paper is
laid beside the paper's own numbers (tools/demo/paper.py): its reference rows say the backbone and policy they
ran on, and rows come from whatever the reports hold (any detector configuration, any test dataset).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jinja2
from markupsafe import Markup, escape

from clients.report import sr_text
from tools.demo import paper
from tools.demo.config import HOLD_MARGIN_STEPS
from tools.demo.results import dataset_summary, evaluation_reports, expert_summary, read_json, routing_rows

if TYPE_CHECKING:
    from tools.demo.stages import Demo

ABLATE_FIGURES = ("data_scaling.png", "fused_scores_kde.png")
# Table II's metrics, in its order, and the paper's column names of our test datasets.
TABLE2_METRICS = (("balanced_accuracy", "Bal-Acc"), ("tpr", "TPR"), ("tnr", "TNR"), ("roc_auc", "ROC-AUC"))
PAPER_COLUMNS = {"LIBERO": "libero", "LIBERO-PRO": "libero_pro"}


@dataclass(frozen=True)
class Link:
    text: str
    href: str


# A table cell: text, or links (the outputs and log of a stage).
Cell = str | list[Link]


@dataclass(frozen=True)
class Table:
    header: list[str]
    rows: list[list[Cell]]
    # Row indices that hold the paper's numbers (shaded on the page).
    reference: frozenset[int] = frozenset()


def _f(value: Any, digits: int = 1) -> str:
    if value is None or value == "":
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _pct(value: Any) -> str:
    """A fraction in [0, 1] as % with two decimals, as the paper prints it."""
    return "–" if value is None else f"{100.0 * float(value):.2f}"


def _pct_pm(stats: Any) -> str:
    if not isinstance(stats, dict) or stats.get("mean") is None:
        return "–"
    return f"{100.0 * stats['mean']:.2f} ± {100.0 * (stats.get('std') or 0.0):.2f}"


def _joined(values: Any, digits: int = 2) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in values) if values else "–"


def _value(value: Any) -> str:
    """A metric or count of a report, as a table shows it."""
    if isinstance(value, float):
        return _f(value, 3)
    if isinstance(value, list | dict):
        return json.dumps(value, sort_keys=True)
    return _f(value)


# The order the reports are written in (their JSON may come with sorted keys); other keys follow as they come.
KEY_ORDER = (
    *("three_class", "binary", "counts"),
    *("precision", "recall", "macro_f1", "balanced_accuracy", "tpr", "tnr", "roc_auc"),
    *(
        "rows",
        "think_samples",
        "initial",
        "final",
        "think_resolved_with_embedding",
        "act",
        "think",
        "abstain",
    ),
    *("episodes", "errored", "successes", "abstentions", "prevented_failures", "added_successes"),
    *("baseline", "routed"),
)


def _ordered(keys: Any) -> list[str]:
    keys = list(keys)
    return sorted(
        keys, key=lambda k: (KEY_ORDER.index(k) if k in KEY_ORDER else len(KEY_ORDER), keys.index(k))
    )


def section_tables(title: str, values: dict[str, Any]) -> list[Table]:
    """A report's section as tables: its dicts as one grid (a row each, a column per key they hold), its plain
    values as rows of name and value."""
    values = {k: values[k] for k in _ordered(values)}
    nested = {k: v for k, v in values.items() if isinstance(v, dict)}
    plain: list[list[Cell]] = [[k, _value(v)] for k, v in values.items() if not isinstance(v, dict)]
    tables = []
    if nested:
        columns = _ordered(dict.fromkeys(c for inner in nested.values() for c in inner))
        rows: list[list[Cell]] = [[k, *(_value(v.get(c)) for c in columns)] for k, v in nested.items()]
        tables.append(Table([title, *columns], rows))
    if plain:
        tables.append(Table([title, "value"], plain))
    return tables


def metrics_tables(metrics: dict[str, Any]) -> list[Table]:
    """The detector's metrics (three_class, binary, counts): each section's tables, one after the other."""
    tables = [t for k in _ordered(metrics) if isinstance(v := metrics[k], dict) for t in section_tables(k, v)]
    plain = {k: v for k, v in metrics.items() if not isinstance(v, dict)}
    return tables + (section_tables("metrics", plain) if plain else [])


def _stage_table(demo: Demo) -> Table:
    def rel(p: str) -> str:
        return os.path.relpath(p, demo.out)

    rows: list[list[Cell]] = []
    for r in demo.results.values():
        outputs = [Link(k, rel(v)) for k, v in r.outputs.items() if Path(v).exists() and k != "checkpoint"]
        log = [Link("log", rel(r.log))] if r.log and Path(r.log).exists() else []
        rows.append([r.name, r.status, _f(r.wall_s, 0), r.message, outputs, log])
    return Table(["stage", "status", "wall (s)", "note", "outputs", "log"], rows)


def _expert(demo: Demo) -> Table | None:
    experts = expert_summary(demo.path("demos"))
    if not experts:
        return None
    return Table(
        ["suite", "recorded", "expert failed", "unsupported tasks", "expert success (%)"],
        [
            [e["suite"], _f(e["recorded"]), _f(e["failed"]), _f(e["unsupported"]), _f(e["success_pct"])]
            for e in experts
        ],
    )


def _dataset(demo: Demo) -> dict[str, Any] | None:
    ds = dataset_summary(demo.path("D.npz"))
    if not ds:
        return None
    groups = [[k, _f(v[0]), _f(v[1])] for k, v in sorted(ds["groups"].items())]
    return {**ds, "table": Table(["suite/variant", "successes", "rollouts"], groups)}


def _bundle(demo: Demo) -> dict[str, Any] | None:
    manifest = read_json(demo.path("bundle", "manifest.json"))
    if not manifest:
        return None
    splits = manifest.get("splits")
    return {
        "bundle_id": manifest.get("bundle_id", "?"),
        "config": manifest.get("config", "?"),
        "splits": section_tables("split", splits) if isinstance(splits, dict) else [],
        "metrics": metrics_tables(manifest.get("metrics") or {}),
    }


def _this_run(demo: Demo) -> str:
    """What our rows ran on, in the words of the paper's "backbone" column."""
    return f"this run: tiny random-weight SmolVLA, retrieval policy, {os.cpu_count()} CPU cores"


def _config_names() -> dict[str, str]:
    from detector.ablate import TABLE_NAMES

    return {**TABLE_NAMES, **{r.config: r.method for r in paper.TABLE2 if r.config not in TABLE_NAMES}}


def _table1(demo: Demo) -> dict[str, Any] | None:
    """Table I: our component analysis (every configuration att ablate ran) beside the paper's P / R / F1."""
    ca = read_json(demo.path("ablate", "component_analysis.json"))
    ours = ca.get("configs") if isinstance(ca, dict) else None
    if not isinstance(ours, dict):
        return None
    names = _config_names()
    header = [
        "config",
        "method (paper's name)",
        "P (%)",
        "R (%)",
        "F1 (%)",
        "Bal-Acc (%)",
        "ROC-AUC (%)",
        "paper SmolVLA P / R / F1",
        "paper pi0 P / R / F1",
    ]
    rows: list[list[Cell]] = []
    for config in [*ours, *(c for c in paper.TABLE1 if c not in ours)]:
        vals = ours.get(config) or {}
        ref = paper.TABLE1.get(config, {})
        metrics = ("precision", "recall", "macro_f1", "balanced_accuracy", "roc_auc")
        rows.append(
            [
                config,
                names.get(config, config),
                *(_pct_pm(vals.get(m)) if config in ours else "not run" for m in metrics),
                _joined(ref.get("SmolVLA")),
                _joined(ref.get("pi0")),
            ]
        )
    return {
        "table": Table(header, rows),
        "seeds": ca.get("seeds"),
        "rows": ca.get("rows"),
        "figures": [n for n in ABLATE_FIGURES if demo.path("ablate", n).is_file()],
        "fig4": paper.FIG4_TEXT,
    }


def _label(names: dict[str, str], config: str, folder: str, rule: str | None = None) -> str:
    """A Table II row's method: its configuration's name, the sub-folder it came from when that says more, and
    the decision rule of ours (the MLP's argmax or conformal thresholds; a baseline has its one binary rule)."""
    label = names.get(config, config)
    sub = Path(folder).name
    label = label if "/" not in folder or sub == config else f"{label} ({sub})"
    return f"{label}, {rule} rule" if rule in ("mlp", "conformal") else label


def _rule(by_name: dict[str, dict[str, Any]]) -> str | None:
    """The decision rule of a row of ours (whose columns carry ``rules``); None for a baseline's."""
    first = next(iter(by_name.values()), {})
    return str(first.get("rule")) if first.get("rules") else None


def _table2(demo: Demo) -> dict[str, Any] | None:
    """Table II: a row per att evaluate report (one column group per test dataset) and the paper's rows."""
    from detector.evaluation import report_columns

    reports = evaluation_reports(demo.path("evaluate"))
    if not reports:
        return None
    names = _config_names()
    columns: list[str] = []
    ours: list[tuple[str, str, dict[str, dict[str, Any]]]] = []
    details: list[dict[str, Any]] = []
    for folder, report in reports:
        by_name = {str(c.get("name")): c for c in report_columns(report)}
        columns += [n for n in by_name if n not in columns]
        config = str(report.get("config", "?"))
        ours.append((folder, config, by_name))
        # The other decision rule of the same bundle, on the same rows (detector.evaluation.rules_side_by_side).
        served = {str(c.get("rule")) for c in by_name.values()}
        other_rules = {
            rule
            for c in by_name.values()
            for rule, result in (c.get("rules") or {}).items()
            if rule not in served and "unavailable" not in result
        }
        for rule in sorted(other_rules):
            ours.append(
                (
                    folder,
                    config,
                    {n: {**c, **c["rules"][rule]} for n, c in by_name.items() if rule in c.get("rules", {})},
                )
            )
        for name, column in by_name.items():
            details.append(
                {
                    "title": f"{_label(names, config, folder)} on {name}",
                    "folder": folder,
                    "scope": _f(column.get("scope")),
                    "metrics": metrics_tables(
                        {k: column[k] for k in ("three_class", "counts") if column.get(k) is not None}
                    ),
                }
            )
    header = ["method", "ran on", *(f"{col} {label}" for col in columns for _, label in TABLE2_METRICS)]
    rows: list[list[Cell]] = []
    for folder, config, by_name in ours:
        cells = [
            _pct((by_name.get(col) or {}).get("binary", {}).get(metric))
            for col in columns
            for metric, _ in TABLE2_METRICS
        ]
        label = _label(names, config, folder, _rule(by_name))
        rows.append([[Link(label, f"{folder}/report.json")], _this_run(demo), *cells])
    reference = []
    for ref in paper.TABLE2:
        reference.append(len(rows))
        values = {"libero": ref.libero, "libero_pro": ref.libero_pro}
        cells = []
        for col in columns:
            found = values.get(PAPER_COLUMNS.get(col, ""))
            cells += [f"{v:.2f}" for v in found] if found else ["–"] * len(TABLE2_METRICS)
        rows.append([ref.method, f"paper: {paper.BACKBONES[paper.TABLE2_BACKBONE]}", *cells])
    # Keyed by method; a report's served rule comes first and takes the plain name (the summary's "ours").
    binary: dict[str, dict[str, Any]] = {}
    for folder, config, by_name in ours:
        plain = _label(names, config, folder)
        key = plain if plain not in binary else _label(names, config, folder, _rule(by_name))
        binary[key] = {n: c.get("binary") or {} for n, c in by_name.items()}
    return {
        "table": Table(header, rows, frozenset(reference)),
        "details": details,
        "columns": columns,
        "binary": binary,
        "decision": _served_rule(demo),
    }


def _served_rule(demo: Demo) -> str:
    """The sentence saying which decision rule the demo's bundle serves (Table III's routed runs), and why."""
    decision = (read_json(demo.path("bundle", "manifest.json")) or {}).get("decision") or {}
    if not decision:  # no bundle (its stage failed), or one from before the rule was recorded
        return ""
    rule = decision["rule"]
    reason = (decision.get("chosen") or {}).get("reason")
    return f"The bundle serves the {rule} rule" + (
        f", chosen by D's validation split: {reason}." if reason else " (as calibrated)."
    )


def _sim_cells(r: dict[str, Any]) -> list[Cell]:
    return [
        sr_text(r["baseline_sr"], r["baseline_sr_std"], 1),
        sr_text(r["routed_sr"], r["routed_sr_std"], 1),
        _f(r["pf"]),
        _f(r["unnecessary"]),
        f"{_f(r['act'])} ({_f(r['act_t'])}) / {_f(r['abstain'])} ({_f(r['abstain_t'])})",
        _f(r["baseline_t_inf"], 2),
        _f(r["routed_t_inf"], 2),
        f"{_f(r.get('ttfa_overhead_act_s'), 3)} / {_f(r.get('ttfa_overhead_think_s'), 3)}",
        f"{_f(r['baseline_n'])} ({_f(r['baseline_errored'])}) / {_f(r['routed_n'])} ({_f(r['routed_errored'])})",
    ]


def _paper_sim_cells(ref: paper.Table3Ref, ttfa: str = "– / –") -> list[Cell]:
    a, at, ab, abt = ref.decisions
    n = paper.TABLE3_EPISODES
    return [
        sr_text(ref.baseline_sr, ref.baseline_sr_std, 1),
        sr_text(ref.routed_sr, ref.routed_sr_std, 1),
        str(ref.pf),
        str(ab - ref.pf),  # the paper: abstentions beyond PF are the unnecessary ones
        f"{a} ({at}) / {ab} ({abt})",
        f"{ref.baseline_t_inf:.2f}",
        f"{ref.routed_t_inf:.2f}",
        ttfa,
        f"{n} / {n}",
    ]


def _sim(demo: Demo) -> dict[str, Any] | None:
    """Table III: our rows (per suite, then pooled over suites), each followed by the paper's rows for the same
    suite and shift, SmolVLA and pi0."""
    from clients.sim.report import SUITE_NAMES, VARIANT_NAMES

    sim = read_json(demo.path("sim", "report.json"))
    if not sim:
        return None
    header = [
        "suite",
        "variant",
        "ran on",
        "SR without routing (%)",
        "SR with routing (%)",
        "prevented failures",
        "unnecessary abstentions",
        "A (T) / Ab (T)",
        "T_inf base (s)",
        "T_inf routed (s)",
        "TTFA overhead Act / Think (s)",
        "episodes (errored) base / routed",
    ]
    rows: list[list[Cell]] = []
    reference: list[int] = []
    ttfa_ref = f"{paper.TTFA_OVERHEAD_S['act']:.3f} / {paper.TTFA_OVERHEAD_S['think']:.3f}"
    # Another routed configuration (e.g. a decision rule) may leave its report in sim/<name>/: its rows follow
    # ours, labelled by that name, before the paper's.
    others = [(f.parent.name, read_json(f)) for f in sorted(demo.path("sim").glob("*/report.json"))]
    runs = [("", sim), *((name, report) for name, report in others if isinstance(report, dict))]
    if len(runs) > 1:  # the served decision rule's run beside the other rule's (stage sim_rule)
        served = ((read_json(demo.path("bundle", "manifest.json")) or {}).get("decision") or {}).get("rule")
        runs[0] = (str(served or "mlp"), sim)
    rule_runs = {"mlp", "conformal"}
    by_key: dict[tuple[str, str], list[tuple[str, dict[str, Any]]]] = {}
    for name, report in runs:
        for r in [*routing_rows(report), *routing_rows(report, "suite_totals")]:
            by_key.setdefault((r["suite"], r["variant"]), []).append((name, r))
    for (suite_key, variant_key), entries in by_key.items():
        variant = VARIANT_NAMES.get(variant_key, variant_key)
        pooled = suite_key == "all"
        suite = "all suites" if pooled else SUITE_NAMES.get(suite_key, suite_key)
        shown = variant if variant == variant_key else f"{variant} ({variant_key})"
        for name, r in entries:
            label = f"{name} rule" if name in rule_runs else name
            ran_on = _this_run(demo) + (f" ({label})" if label else "")
            rows.append([suite, shown, ran_on, *_sim_cells(r)])
        if pooled and variant_key == "all":
            # The paper quotes the overheads over all its episodes (SmolVLA, Sec. IV-D), not per row.
            reference.append(len(rows))
            blank = ["–"] * 7
            rows.append([suite, shown, f"paper: {paper.BACKBONES['SmolVLA']}", *blank, ttfa_ref, "720 / 720"])
            continue
        for backbone, ref in paper.TABLE3.get((suite, variant), {}).items():
            reference.append(len(rows))
            rows.append([suite, shown, f"paper: {paper.BACKBONES[backbone]}", *_paper_sim_cells(ref)])
    totals = sim.get("totals")
    return {
        "table": Table(header, rows, frozenset(reference)),
        "totals": section_tables("totals", totals) if isinstance(totals, dict) else [],
        "paper_totals": [f"{k}: {v}" for k, v in paper.TABLE3_TOTALS.items()],
        "gpu": paper.GPU,
    }


def _monitor_columns(demo: Demo) -> list[dict[str, Any]] | None:
    """monitor/report.json's columns that hold a ``monitor`` object (None without the report)."""
    from detector.evaluation import report_columns

    report = read_json(demo.path("monitor", "report.json"))
    if not isinstance(report, dict):
        return None
    return [c for c in report_columns(report) if isinstance(c.get("monitor"), dict)]


def _monitor(demo: Demo) -> dict[str, Any] | None:
    """The run-time monitor: its coverage check and start-only vs monitor-only vs both per test set
    (monitor/report.json), then the routed episodes through the gateway's monitor (sim_monitor*/report.json)."""
    from clients.sim.report import SUITE_NAMES, VARIANT_NAMES
    from detector.evaluation import ROUTINGS
    from tools.demo.stages import LIBERO_PRO_TEST, PERTURBED_TEST

    columns = _monitor_columns(demo)
    if columns is None:
        return None
    coverage = Table(
        [
            "test set",
            "episodes (S / F)",
            "alpha",
            "false alarms on successes (%)",
            "failures caught (%)",
            "detection time (median)",
            "SAFE probe: false alarms / caught (%)",
        ],
        [
            [
                c["name"],
                f"{c['monitor'].get('successes')} / {c['monitor'].get('failures')}",
                f"{float(c['monitor']['alpha']):g}",
                _pct(c["monitor"].get("false_alarm_rate")),
                _pct(c["monitor"].get("failures_caught")),
                _f(c["monitor"].get("detection_time"), 2),
                " / ".join(
                    _pct((c["monitor"].get("probe_baseline") or {}).get(k))
                    for k in ("false_alarm_rate", "failures_caught")
                ),
            ]
            for c in columns
        ],
    )
    rows: list[list[Cell]] = []
    replayed_stops: dict[str, int] = {}
    for c in columns:
        comparison = c["monitor"].get("routing") or {}
        for name, r in (comparison.get("routings") or {}).items():
            rows.append(
                [
                    f"{c['name']} ({comparison.get('successes')} S / {comparison.get('failures')} F)",
                    ROUTINGS.get(name, name),
                    _pct(r.get("failures_averted")),
                    _pct(r.get("successes_kept")),
                    _pct(r.get("balanced_accuracy")),
                    _pct(r.get("success_rate_completed")),
                    _pct(r.get("failure_steps_executed")),
                    "–" if name == "start_only" else f"{r['failures_stopped']} / {r['successes_stopped']}",
                    str(r.get("abstained_at_start")),
                ]
            )
            if name == "both":
                replayed_stops[c["name"]] = int(r["stopped"])
    comparison_table = Table(
        [
            "test set",
            "routing",
            "failures averted (%)",
            "successes kept (%)",
            "Bal-Acc (%)",
            "SR of completed (%)",
            "failure steps run (%)",
            "stopped: failures / successes",
            "abstained at start",
        ],
        rows,
    )
    online: list[list[Cell]] = []
    # The online runs, and the offline column that replays the same episodes: exactly this row's episodes only
    # with one suite and one shifted variant.
    shifted = [v for v in demo.config.variants if v != "base"]
    for stage, column in (("sim_monitor", LIBERO_PRO_TEST), ("sim_monitor_perturbed", PERTURBED_TEST)):
        sim = read_json(demo.path(stage, "report.json"))
        for row in (sim or {}).get("rows") or []:
            r = row.get("routed") or {}
            variant = VARIANT_NAMES.get(row["variant"], row["variant"])
            same = len(demo.config.suites) == 1 and (
                stage == "sim_monitor_perturbed" or (shifted == [row["variant"]])
            )
            online.append(
                [
                    SUITE_NAMES.get(row["suite"], row["suite"]),
                    f"{variant}{', perturbed' if stage == 'sim_monitor_perturbed' else ''}",
                    sr_text(
                        (row.get("baseline") or {}).get("sr_mean"),
                        (row.get("baseline") or {}).get("sr_std"),
                        1,
                    ),
                    sr_text(r.get("sr_mean"), r.get("sr_std"), 1),
                    f"{_f(r.get('act'))} / {_f(r.get('abstain'))}",
                    _f(r.get("monitor_stopped")),
                    f"{_f(r.get('monitor_failures_caught'))} / {_f(r.get('monitor_successes_stopped'))}",
                    _f(r.get("monitor_steps_saved")),
                    str(replayed_stops.get(column, "–")) if same else "–",
                    [Link("report", f"{stage}/report.md")],
                ]
            )
    online_table = Table(
        [
            "suite",
            "variant",
            "SR without routing (%)",
            "SR routed + monitor (%)",
            "Act / Abstain at start",
            "stopped by the monitor",
            "failures caught / successes stopped",
            "steps saved",
            "stopped, replayed offline",
            "",
        ],
        online,
    )
    bundle = read_json(demo.path("bundle-monitor", "manifest.json")) or {}
    return {
        "coverage": coverage,
        "comparison": comparison_table,
        "online": online_table if online else None,
        "figures": [
            f"monitor/{name}"
            for name in [f"monitor_auc_{c['name']}.png" for c in columns] + ["monitor_auc.png"]
            if demo.path("monitor", name).is_file()
        ],
        "perturb": demo.config.perturb,
        "alpha": ((bundle.get("monitor") or {}).get("params") or {}).get("alpha"),
        "calibration_successes": (bundle.get("monitor") or {}).get("band_calibration_successes"),
    }


def _table4() -> Table:
    header = [
        "regime",
        "ran on",
        "SR without routing (%)",
        "T_inf base (s)",
        "SR with routing (%)",
        "prevented failures",
        "A (T) / Ab (T)",
        "T_inf routed (s)",
    ]
    rows: list[list[Cell]] = []
    for ref in paper.TABLE4:
        a, at, ab, abt = ref.decisions
        rows.append(
            [
                ref.regime,
                f"paper: {paper.TABLE4_SETUP}",
                sr_text(*ref.baseline_sr, 1),
                f"{ref.baseline_t_inf:.1f}",
                sr_text(*ref.routed_sr, 1),
                str(ref.pf),
                f"{a} ({at}) / {ab} ({abt})",
                f"{ref.routed_t_inf:.1f}",
            ]
        )
    return Table(header, rows, frozenset(range(len(rows))))


def _standing(context: dict[str, Any], sim: Any) -> Table:
    """The headline figure of each table, this run against the paper, side by side."""
    rows: list[list[Cell]] = []
    t1 = context["table1"]
    if t1:
        fused = next((r for r in t1["table"].rows if r[0] == "gmm_fused"), None)
        ours = fused[4] if fused else "–"
        rows.append(
            [
                "Table I: MLP + GMM (fused) macro-F1 (%)",
                ours,
                _joined(paper.TABLE1["gmm_fused"]["SmolVLA"][2:])
                + " (SmolVLA), "
                + _joined(paper.TABLE1["gmm_fused"]["pi0"][2:])
                + " (pi0)",
            ]
        )
    t2 = context["table2"] or {}
    ours_ref = next(r for r in paper.TABLE2 if r.config == "gmm_fused")
    fused = (t2.get("binary") or {}).get(_config_names()["gmm_fused"]) or {}
    for col in t2.get("columns", []):
        ref = {"libero": ours_ref.libero, "libero_pro": ours_ref.libero_pro}.get(PAPER_COLUMNS.get(col, ""))
        if col not in fused:
            continue
        rows.append(
            [
                f"Table II: MLP + GMM (fused) Bal-Acc / ROC-AUC (%), {col}",
                f"{_pct(fused[col].get('balanced_accuracy'))} / {_pct(fused[col].get('roc_auc'))}",
                f"{ref[0]:.2f} / {ref[3]:.2f} (pi0)" if ref else "–",
            ]
        )
    pooled = routing_rows(sim, "suite_totals")
    everything = next((r for r in pooled if r["variant"] == "all"), None)
    if everything:
        rows.append(
            [
                "Table III: prevented failures / abstentions, all rows",
                f"{_f(everything['pf'])} / {_f(everything['abstain'])}",
                "641 / 682 (SmolVLA)",
            ]
        )
        rows.append(
            [
                "Table III: TTFA overhead Act / Think (s)",
                f"{_f(everything['ttfa_overhead_act_s'], 3)} / {_f(everything['ttfa_overhead_think_s'], 3)}",
                f"{paper.TTFA_OVERHEAD_S['act']:.3f} / {paper.TTFA_OVERHEAD_S['think']:.3f} (SmolVLA, {paper.GPU})",
            ]
        )
    rows.append(
        ["Table IV: real robot", "no arm here (att robot --regime, att robot report)", paper.TABLE4_SETUP]
    )
    return Table(["table", "this run", "paper"], rows)


def _think(demo: Demo) -> list[str]:
    """What Think offline gave D and the LIBERO-PRO test set (att sim --think-offline), and the bundle's use of it."""
    lines = []
    for name, label in (("collect", "D"), ("collect_pro", "LIBERO-PRO test set")):
        run = (read_json(demo.path(name, "report.json")) or {}).get("run") or {}
        collection = run.get("collection")
        if isinstance(collection, dict) and "think_rows" in collection:
            lines.append(
                f"{label}: Think parsed on {collection['think_rows']} of {collection.get('rows')} first frames "
                f"(z_text_think), unparsed on {collection.get('think_unparsed')}"
            )
    manifest = read_json(demo.path("bundle", "manifest.json")) or {}
    fused = manifest.get("fused_reference_rows")
    if isinstance(fused, dict):
        lines.append(
            f"fused GMM reference set: {fused.get('successes')} successful rollouts + "
            f"{fused.get('think_augmented')} Think-augmented (CoT) embeddings"
        )
    return lines


def index_context(demo: Demo) -> dict[str, Any]:
    """Everything the templates show, read from the stages' results and outputs."""
    c = demo.config
    wall = time.time() - demo.started
    sim_report = read_json(demo.path("sim", "report.json"))
    context = {
        "failed": demo.failed_stages(),
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
        "wall_s": f"{wall:.0f}",
        "wall_min": f"{wall / 60:.1f}",
        "cpus": os.cpu_count(),
        "command": "att demo " + " ".join(c.argv()),
        "config": c,
        "checkpoint": demo.checkpoint or "?",
        "image_size": demo.image_size,
        "max_steps": demo.max_steps or "the suite limits of",
        "hold_margin": HOLD_MARGIN_STEPS if c.max_steps == -1 and demo.max_steps else None,
        "stages": _stage_table(demo),
        "expert": _expert(demo),
        "dataset": _dataset(demo),
        "think": _think(demo),
        "bundle": _bundle(demo),
        "sim": _sim(demo),
        "table1": _table1(demo),
        "table2": _table2(demo),
        "table4": _table4(),
        "monitor": _monitor(demo),
        "paper_backbones": paper.CHECKPOINTS,
    }
    context["standing"] = _standing(context, sim_report)
    return context


def _code_spans(text: str) -> Markup:
    """Escaped text with its `code` spans (as in the stages' messages) as <code>."""
    escaped = str(escape(text))
    return Markup(re.sub(r"`([^`]+)`", r"<code>\1</code>", escaped))  # noqa: S704  escaped above


def _md_cell(text: str) -> str:
    """Text for a Markdown table cell: no column separator, one line."""
    return str(text).replace("|", "/").replace("\n", " ")


_ENV = jinja2.Environment(
    loader=jinja2.PackageLoader("tools.demo", "templates"),
    autoescape=jinja2.select_autoescape(enabled_extensions=("html.j2",), default_for_string=False),
    undefined=jinja2.StrictUndefined,
    trim_blocks=True,
    lstrip_blocks=True,
    keep_trailing_newline=True,
)
_ENV.filters["code_spans"] = _code_spans
_ENV.filters["md_cell"] = _md_cell


def render_index(context: dict[str, Any]) -> tuple[str, str]:
    """(index.md, index.html) of one context."""
    return _ENV.get_template("index.md.j2").render(context), _ENV.get_template("index.html.j2").render(
        context
    )


def write_index(demo: Demo) -> Path:
    markdown, page = render_index(index_context(demo))
    index = demo.path("index.md")
    index.write_text(markdown, encoding="utf-8")
    index.with_suffix(".html").write_text(page, encoding="utf-8")
    summary = {
        "status": "failed" if demo.failed_stages() else "ok",
        "wall_s": time.time() - demo.started,
        "config": dataclasses.asdict(demo.config),
        "stages": {r.name: dataclasses.asdict(r) for r in demo.results.values()},
        "expert": expert_summary(demo.path("demos")),
        "dataset": dataset_summary(demo.path("D.npz")),
        "routing": routing_rows(read_json(demo.path("sim", "report.json"))),
        "routing_pooled": routing_rows(read_json(demo.path("sim", "report.json")), "suite_totals"),
        # Start-only vs monitor-only vs both per test set (att evaluate --monitor's monitor.routing).
        "monitor": {c["name"]: c["monitor"].get("routing") for c in _monitor_columns(demo) or []},
    }
    demo.path("summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return index
