"""The index page: index.md and index.html rendered from the templates in templates/, and summary.json.

The context holds only text and tables read from the stages' outputs; the two templates lay out the same
sections and rows, the HTML one escaped (autoescape), the Markdown one as written.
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

from tools.demo.config import HOLD_MARGIN_STEPS
from tools.demo.results import dataset_summary, expert_summary, read_json, routing_rows

if TYPE_CHECKING:
    from tools.demo.stages import Demo

ABLATE_METRICS = ("precision", "recall", "macro_f1", "balanced_accuracy", "roc_auc")
ABLATE_FIGURES = ("data_scaling.png", "fused_scores_kde.png")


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


def _f(value: Any, digits: int = 1) -> str:
    if value is None or value == "":
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _sr(mean: Any, std: Any) -> str:
    return "–" if mean is None else f"{mean:.1f} ± {_f(std)}"


def _pm(value: Any) -> str:
    if not isinstance(value, dict) or value.get("mean") is None:
        return "–"
    return f"{value['mean']:.2f} ± {_f(value.get('std'), 2)}"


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


def _sim(demo: Demo) -> dict[str, Any] | None:
    sim = read_json(demo.path("sim", "report.json"))
    if not sim:
        return None
    rows: list[list[Cell]] = [
        [
            r["suite"],
            r["variant"],
            _sr(r["baseline_sr"], r["baseline_sr_std"]),
            _sr(r["routed_sr"], r["routed_sr_std"]),
            _f(r["pf"]),
            _f(r["unnecessary"]),
            f"{_f(r['act'])} ({_f(r['act_t'])}) / {_f(r['abstain'])} ({_f(r['abstain_t'])})",
            _f(r["baseline_t_inf"], 2),
            _f(r["routed_t_inf"], 2),
            f"{_f(r['baseline_n'])} ({_f(r['baseline_errored'])}) / {_f(r['routed_n'])} ({_f(r['routed_errored'])})",
        ]
        for r in routing_rows(sim)
    ]
    header = [
        "suite",
        "variant",
        "SR without routing (%)",
        "SR with routing (%)",
        "prevented failures",
        "unnecessary abstentions",
        "A (T) / Ab (T)",
        "T_inf base (s)",
        "T_inf routed (s)",
        "episodes (errored) base / routed",
    ]
    totals = sim.get("totals")
    return {
        "table": Table(header, rows),
        "totals": section_tables("totals", totals) if isinstance(totals, dict) else [],
    }


def _evaluation(demo: Demo) -> dict[str, Any] | None:
    ev = read_json(demo.path("evaluate", "report.json"))
    if not ev:
        return None
    return {
        "scope": _f(ev.get("scope")),
        "metrics": metrics_tables({k: ev.get(k) for k in ("three_class", "binary") if ev.get(k) is not None}),
    }


def _ablation(demo: Demo) -> dict[str, Any] | None:
    ca = read_json(demo.path("ablate", "component_analysis.json"))
    if not (ca and isinstance(ca.get("configs"), dict)):
        return None
    rows: list[list[Cell]] = [
        [name, *(_pm(vals.get(m)) for m in ABLATE_METRICS)] for name, vals in ca["configs"].items()
    ]
    return {
        "table": Table(["config", *ABLATE_METRICS], rows),
        "figures": [n for n in ABLATE_FIGURES if demo.path("ablate", n).is_file()],
    }


def index_context(demo: Demo) -> dict[str, Any]:
    """Everything the templates show, read from the stages' results and outputs."""
    c = demo.config
    wall = time.time() - demo.started
    return {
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
        "bundle": _bundle(demo),
        "sim": _sim(demo),
        "evaluation": _evaluation(demo),
        "ablation": _ablation(demo),
    }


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
    }
    demo.path("summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return index
