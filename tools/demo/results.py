"""Figures read back from the stages' own outputs, for the index and summary.json (nothing computed twice)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def expert_summary(root: Path) -> list[dict[str, Any]]:
    """Per suite: demonstrations recorded / attempted (init states of supported tasks), unsupported tasks."""
    meta = read_json(root / "meta" / "att_demonstrations.json")
    if not meta:
        return []
    rows: dict[str, dict[str, Any]] = {}
    for ep in meta.get("episodes", []):
        r = rows.setdefault(ep["suite"], {"suite": ep["suite"], "recorded": 0, "failed": 0, "unsupported": 0})
        r["recorded"] += 1
    for sk in meta.get("skipped", []):
        r = rows.setdefault(sk["suite"], {"suite": sk["suite"], "recorded": 0, "failed": 0, "unsupported": 0})
        r["failed" if "init_state_index" in sk else "unsupported"] += 1
    for r in rows.values():
        attempted = r["recorded"] + r["failed"]
        r["success_pct"] = 100.0 * r["recorded"] / attempted if attempted else None
    return [rows[k] for k in sorted(rows)]


def dataset_summary(path: Path) -> dict[str, Any] | None:
    """Rows of D per (suite, variant): successes / total."""
    if not path.is_file():
        return None
    import numpy as np

    with np.load(path, allow_pickle=False) as npz:
        suite, variant, outcome = npz["suite"], npz["variant"], npz["outcome"]
        groups: dict[str, list[int]] = {}
        for s, v, o in zip(suite.tolist(), variant.tolist(), outcome.tolist(), strict=True):
            g = groups.setdefault(f"{s}/{v}", [0, 0])
            g[0] += int(o == 1)
            g[1] += 1
        return {
            "rows": int(outcome.shape[0]),
            "successes": int((outcome == 1).sum()),
            "groups": groups,
            "dims": [int(npz["z_vis"].shape[1]), int(npz["z_text"].shape[1])],
        }


def routing_rows(report: Any, section: str = "rows") -> list[dict[str, Any]]:
    """Per suite and variant, from att sim's report.json: SR without / with routing, PF, unnecessary abstentions,
    TTFA overheads; ``section="suite_totals"``: the rows pooled over suites (suite "all")."""
    out = []
    for row in (report or {}).get(section) or []:
        b, r = row.get("baseline") or {}, row.get("routed") or {}
        out.append(
            {
                "suite": row["suite"],
                "variant": row["variant"],
                "baseline_sr": b.get("sr_mean"),
                "baseline_sr_std": b.get("sr_std"),
                "baseline_n": b.get("episodes"),
                "baseline_errored": b.get("errored"),
                "routed_sr": r.get("sr_mean"),
                "routed_sr_std": r.get("sr_std"),
                "routed_n": r.get("episodes"),
                "routed_errored": r.get("errored"),
                "pf": r.get("prevented_failures"),
                "unnecessary": r.get("abstain_on_baseline_success"),
                "act": r.get("act"),
                "act_t": r.get("act_through_think"),
                "abstain": r.get("abstain"),
                "abstain_t": r.get("abstain_through_think"),
                "baseline_t_inf": b.get("t_inf_mean_s"),
                "routed_t_inf": r.get("t_inf_mean_s"),
                "ttfa_overhead_act_s": row.get("ttfa_overhead_act_s"),
                "ttfa_overhead_think_s": row.get("ttfa_overhead_think_s"),
            }
        )
    return out


def evaluation_reports(folder: Path) -> list[tuple[str, dict[str, Any]]]:
    """att evaluate's report.json in ``folder`` and in its sub-folders (one per detector configuration, e.g.
    evaluate/logpzo/report.json), as (relative folder, report): the rows of Table II, whatever they are."""
    found = []
    for path in [folder / "report.json", *sorted(folder.glob("*/report.json"))]:
        report = read_json(path)
        if isinstance(report, dict):
            found.append((str(path.parent.relative_to(folder.parent)), report))
    return found
