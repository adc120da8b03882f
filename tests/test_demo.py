"""`make demo` end to end in a tiny setting: real expert, real LIBERO, real five-service stack, real detector.

The tiny setting: libero_object task 0 demonstrated on 6 initial states (3 per seed, 2 seeds), task 1 not
demonstrated (its rollouts are the failures of D), base and swap evaluated. 12 rows is about the smallest D the
detector calibrates on (its MLP split needs 4 samples).
"""

from __future__ import annotations

import contextlib
import html.parser
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from detector.dataset import load_dataset
from tools.demo.config import DemoConfig
from tools.demo.page import index_context, render_index
from tools.demo.results import expert_summary, routing_rows
from tools.demo.stages import Demo

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "--tasks-per-suite",
    "1",
    "--unseen-tasks",
    "1",
    "--init-states",
    "3",
    "--seeds",
    "2",
    "--variants",
    "base,swap",
    "--workers",
    "2",
    "--ablate-seeds",
    "1",
    "--ablate-fractions",
    "0.5,0.75",
    # 2 held-out successes in the tiny D: conformal thresholds need alpha >= 1/3 (so both rules are compared)
    "--alpha",
    "0.34",
    # the monitor's band calibrates on half of them: 1, which allows alpha >= 1/2
    "--monitor-alpha",
    "0.5",
]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    return env


def _demo(args: list[str]) -> subprocess.CompletedProcess[str]:
    """`make demo DEMO_ARGS=...` (install taken as done: the venv is the one running this test)."""
    if shutil.which("make") and (REPO / ".venv" / "bin" / "att").exists():
        argv = ["make", "-s", "-o", "install", "demo", f"DEMO_ARGS={' '.join(args)}"]
    else:
        argv = [sys.executable, "-m", "tools.cli", "demo", *args]
    # A session of its own, so that a failing or timed-out test takes the demo (and its stack) down with it.
    proc = subprocess.Popen(
        argv,
        cwd=REPO,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate()
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
        raise
    return subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr)


def _att(*argv: str) -> int:
    from tools.cli import main

    return main(list(argv))


def test_evaluate_reports_one_column_per_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`att evaluate --dataset A --dataset NAME=B`: Table II's two test columns, each scored on its own rows."""
    from detector_synthetic import make_three_regime_dataset

    from detector.calibrate import calibrate
    from detector.dataset import save_dataset
    from detector.evaluation import report_columns
    from detector.router import TrainSettings

    def save(ds: Any, path: Path) -> Path:
        fields = ("z_vis", "z_text", "z_text_think", "outcome", "episode_id", "suite", "variant", "meta")
        return save_dataset(path, **{f: getattr(ds, f) for f in fields})

    own = make_three_regime_dataset(n=120, seed=3)
    own_path = save(own, tmp_path / "libero_test.npz")
    pro_path = save(make_three_regime_dataset(n=40, seed=9), tmp_path / "pro.npz")
    bundle = calibrate(load_dataset(own_path), "gmm_fused", 0, train_settings=TrainSettings(max_epochs=20))
    bundle.save(tmp_path / "bundle")
    argv = ["evaluate", "--bundle", str(tmp_path / "bundle"), "--report", str(tmp_path / "r")]
    assert _att(*argv, "--dataset", str(own_path), "--dataset", f"LIBERO-PRO={pro_path}") == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    columns = report_columns(report)
    assert [c["name"] for c in columns] == ["libero_test", "LIBERO-PRO"]
    # The bundle's own dataset: its validation episodes only; another: every row.
    assert columns[0]["counts"]["rows"] == 30 and columns[1]["counts"]["rows"] == 40
    assert "validation episodes" in columns[0]["scope"] and "all 40 rows" in columns[1]["scope"]
    for c in columns:
        assert set(c["binary"]) == {"balanced_accuracy", "tpr", "tnr", "roc_auc"}
    assert columns[0]["binary"] != columns[1]["binary"]
    table = (tmp_path / "r" / "report.md").read_text()
    assert "| Method | libero_test Bal-Acc | libero_test TPR |" in table and "| LIBERO-PRO ROC-AUC |" in table
    auc = columns[1]["binary"]["roc_auc"]
    assert f"| {100 * auc:.2f} |" in table

    # One dataset keeps the single-column layout that consumers of report.json read.
    assert _att(*argv, "--dataset", str(pro_path)) == 0
    single = json.loads((tmp_path / "r" / "report.json").read_text())
    assert "datasets" not in single and single["binary"] == columns[1]["binary"]
    assert [c["name"] for c in report_columns(single)] == ["pro"]

    # Two columns of one name, and a name that is not a label, are refused before anything is scored.
    assert _att(*argv, "--dataset", str(pro_path), "--dataset", str(pro_path)) == 2
    with pytest.raises(SystemExit):
        _att(*argv, "--dataset", str(tmp_path / "bad name!.npz"))
    capsys.readouterr()


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match="suites"):
        DemoConfig(suites=("libero_nope",))
    with pytest.raises(ValueError, match="unseen_suites"):
        DemoConfig(suites=("libero_object",), unseen_suites=("libero_object",))
    with pytest.raises(ValueError, match="variants"):
        DemoConfig(variants=("base", "mirror"))
    with pytest.raises(ValueError, match="seeds"):
        DemoConfig(seeds=0)
    with pytest.raises(ValueError, match="ablate_fractions"):
        DemoConfig(ablate_fractions=(0.0,))
    assert DemoConfig(init_states=2, seeds=3).demo_init_states == "0,1,2,3,4,5"


def test_bad_flag_exits_with_message(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "demo", "--variants", "base,mirror", "--out", str(tmp_path)],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "variants" in proc.stderr
    assert not (tmp_path / "index.md").exists()


class _HtmlTables(html.parser.HTMLParser):
    """The text of every table row of a page, cell by cell."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell))
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _markdown_rows(markdown: str) -> list[list[str]]:
    rows = []
    for line in markdown.splitlines():
        if line.startswith("| "):
            cells = line[2:-2].split(" | ")
            rows.append([re.sub(r"\[([^\]]+)\]\([^)]+\)", r"\1", c).replace("`", "") for c in cells])
    return rows


def _write_json(path: Path, value: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value))


def _fake_demo(out: Path) -> Demo:
    """A demo whose calibrate stage failed, with the reports the later stages would have left behind."""
    demo = Demo(DemoConfig(out=str(out)))
    demo.checkpoint, demo.image_size = "/ckpt/tiny", 64
    (out / "logs").mkdir(parents=True)
    (out / "logs" / "calibrate.log").write_text("log\n")
    for result in demo.results.values():
        result.status, result.wall_s, result.message = "done", 3.2, "ok"
    for name in ("sim", "evaluate"):
        demo.results[name].status, demo.results[name].message = "not run", "needs calibrate"
    calibrate = demo.results["calibrate"]
    calibrate.status, calibrate.wall_s = "failed", 12.4
    calibrate.message = "`calibrate --config x` exited with code 2: <script>alert(1)</script> | bad"
    calibrate.log = str(out / "logs" / "calibrate.log")
    calibrate.outputs = {"manifest": str(out / "bundle" / "manifest.json")}
    metrics = {
        "three_class": {"precision": 0.83333, "recall": 0.75, "macro_f1": 0.7},
        "binary": {"balanced_accuracy": 0.5, "tpr": 1.0, "tnr": 0.0, "roc_auc": None},
        "counts": {
            "rows": 6,
            "initial": {"act": 3, "think": 1, "abstain": 2},
            "final": {"act": 4, "abstain": 2},
        },
    }
    manifest = {
        "bundle_id": "b<1>",
        "config": "gmm_fused",
        "splits": {"detector": 6, "validation": 3},
        "decision": {
            "rule": "mlp",
            "chosen": {"reason": "mlp: higher balanced accuracy on 3 validation rows"},
        },
    }
    _write_json(out / "bundle" / "manifest.json", {**manifest, "metrics": metrics})
    pro_metrics = {**metrics, "binary": {"balanced_accuracy": 0.75, "tpr": 0.5, "tnr": 1.0, "roc_auc": 0.875}}
    # Ours under both decision rules on the same rows (att evaluate's `rules`); it serves the MLP's.
    conformal_binary = {"balanced_accuracy": 0.625, "tpr": 0.5, "tnr": 0.75, "roc_auc": 0.5}
    rules = {
        "mlp": {**metrics, "rule": "mlp"},
        "conformal": {**metrics, "binary": conformal_binary, "rule": "conformal"},
    }
    _write_json(
        out / "evaluate" / "report.json",
        {
            "bundle_id": "b<1>",
            "config": "gmm_fused",
            "datasets": [
                {
                    "name": "LIBERO",
                    "scope": "the <bundle>'s own dataset",
                    **metrics,
                    "rule": "mlp",
                    "rules": rules,
                },
                {"name": "LIBERO-PRO", "scope": "a new dataset: all 6 rows", **pro_metrics, "rule": "mlp"},
            ],
        },
    )
    # A baseline configuration's report in a sub-folder (one dataset: the single-column layout).
    logpzo = {"config": "logpzo", "dataset": "/x/LIBERO.npz", "scope": "own", **pro_metrics}
    _write_json(out / "evaluate" / "logpzo" / "report.json", logpzo)
    baseline = {
        "sr_mean": 50.0,
        "sr_std": 0.0,
        "episodes": 6,
        "errored": 0,
        "t_inf_mean_s": 0.25,
    }
    routed = {**baseline, "act": 4, "abstain": 2, "act_through_think": 1, "abstain_through_think": 0}
    row = {"suite": "libero_object", "variant": "swap", "baseline": baseline, "routed": routed}
    pooled = {
        **row,
        "suite": "all",
        "variant": "all",
        "ttfa_overhead_act_s": 0.0125,
        "ttfa_overhead_think_s": None,
    }
    _write_json(
        out / "sim" / "report.json",
        {
            "rows": [{**row, "ttfa_overhead_act_s": 0.0125}],
            "suite_totals": [pooled],
            "totals": {"episodes": {"baseline": 6, "routed": 6}, "abstentions": 2, "prevented_failures": 1},
        },
    )
    # The other decision rule's routed run (stage sim_rule): its rows carry the rule's name.
    _write_json(out / "sim" / "conformal" / "report.json", {"rows": [{**row, "ttfa_overhead_act_s": 0.5}]})
    collection = {"rows": 12, "think_rows": 0, "think_unparsed": 12}
    _write_json(out / "collect" / "report.json", {"run": {"collection": collection}})
    ablation = {
        "seeds": 1,
        "rows": 12,
        "configs": {
            "gmm_fused": {"macro_f1": {"mean": 0.7, "std": 0.015}},
            "safe_mlp": {"macro_f1": {"mean": 0.5, "std": 0.0}},
        },
    }
    _write_json(out / "ablate" / "component_analysis.json", ablation)
    (out / "ablate" / "fused_scores_kde.png").write_bytes(b"\x89PNG")
    return demo


def test_index_page_shows_the_reports_as_tables_and_escapes(tmp_path: Path) -> None:
    markdown, page = render_index(index_context(_fake_demo(tmp_path)))

    parser = _HtmlTables()
    parser.feed(page)
    assert parser.rows, "the page has tables"
    # The Markdown tables have the same rows as the HTML ones (a Markdown cell has no column separator).
    assert _markdown_rows(markdown) == [[c.replace("|", "/") for c in row] for row in parser.rows]
    rows = parser.rows
    this_run = f"this run: tiny random-weight SmolVLA, retrieval policy, {os.cpu_count()} CPU cores"
    paper_arm = "paper: SmolVLA fine-tuned on 100 SO-ARM 101 trajectories, 10 tasks per regime x 3 trials"
    note = "`calibrate --config x` exited with code 2: <script>alert(1)</script> | bad".replace("`", "")
    for row in (
        ["calibrate", "failed", "12", note, "manifest", "log"],
        ["evaluate", "not run", "3", "needs calibrate", "", ""],
        ["precision", "0.833"],
        ["counts", "act", "think", "abstain"],
        ["initial", "3", "1", "2"],
        ["final", "4", "–", "2"],
        ["totals", "baseline", "routed"],
        ["episodes", "6", "6"],
        ["prevented_failures", "1"],
        ["split", "value"],
        ["validation", "3"],
        # Table I: every configuration the report holds, then the paper's that it lacks; paper columns beside.
        [
            "gmm_fused",
            "MLP + GMM (fused)",
            "–",
            "–",
            "70.00 ± 1.50",
            "–",
            "–",
            "86.82 / 85.95 / 85.79",
            "88.66 / 87.66 / 87.47",
        ],
        ["safe_mlp", "SAFE-MLP", "–", "–", "50.00 ± 0.00", "–", "–", "–", "–"],
        ["mlp_raw", "MLP (Raw features)", *["not run"] * 5, "80.08 / 69.70 / 62.34", "80.73 / 69.97 / 62.77"],
        # Table II: one column group per dataset of the report; the baseline's report has LIBERO only.
        [
            "method",
            "ran on",
            *(f"{d} {m}" for d in ("LIBERO", "LIBERO-PRO") for m in ("Bal-Acc", "TPR", "TNR", "ROC-AUC")),
        ],
        [
            "MLP + GMM (fused), mlp rule",
            this_run,
            "50.00",
            "100.00",
            "0.00",
            "–",
            "75.00",
            "50.00",
            "100.00",
            "87.50",
        ],
        # The other rule's row: LIBERO only (the LIBERO-PRO column carries no rules here).
        [
            "MLP + GMM (fused), conformal rule",
            this_run,
            "62.50",
            "50.00",
            "75.00",
            "50.00",
            "–",
            "–",
            "–",
            "–",
        ],
        ["logpZO (FAIL-Detect)", this_run, "75.00", "50.00", "100.00", "87.50", "–", "–", "–", "–"],
        [
            "SAFE-MLP",
            "paper: pi0 pi0_libero_base, backbone and policy",
            *("76.33", "70.27", "82.40", "82.23", "89.50", "90.01", "88.98", "89.45"),
        ],
        # Table III: our row, then the paper's rows of the same suite and shift, then the pooled row.
        [
            "Object",
            "position (swap)",
            f"{this_run} (mlp rule)",
            "50.0 ± 0.0",
            "50.0 ± 0.0",
            "–",
            "–",
            "4 (1) / 2 (0)",
            "0.25",
            "0.25",
            "0.013 / –",
            "6 (0) / 6 (0)",
        ],
        [
            "Object",
            "position (swap)",
            f"{this_run} (conformal rule)",
            "50.0 ± 0.0",
            "50.0 ± 0.0",
            "–",
            "–",
            "4 (1) / 2 (0)",
            "0.25",
            "0.25",
            "0.500 / –",
            "6 (0) / 6 (0)",
        ],
        [
            "Object",
            "position (swap)",
            "paper: SmolVLA smolvla_libero, backbone and policy",
            "0.0 ± 0.0",
            "3.3 ± 5.8",
            "28",
            "1",
            "1 (1) / 29 (5)",
            "154.80",
            "8.58",
            "– / –",
            "30 / 30",
        ],
        [
            "Table III: TTFA overhead Act / Think (s)",
            "0.013 / –",
            "0.523 / 1.612 (SmolVLA, NVIDIA RTX Quadro 6000)",
        ],
        [
            "Table II: MLP + GMM (fused) Bal-Acc / ROC-AUC (%), LIBERO-PRO",
            "75.00 / 87.50",
            "93.58 / 94.12 (pi0)",
        ],
        ["ID", paper_arm, "90.0 ± 10.0", "114.8", "96.7 ± 5.8", "0", "30 (4) / 0 (0)", "108.6"],
    ):
        # The three-class metrics appear four times: the bundle's (att calibrate) and each evaluated column's.
        repeated = row[0] in ("precision", "counts", "initial", "final")
        assert rows.count(row) == (4 if repeated else 1), row
    assert "The bundle serves the mlp rule, chosen by D&#39;s validation split: mlp: higher balanced" in page
    assert "Think parsed on 0 of 12 first frames" in page
    assert '<tr class="ref"><td>SAFE-MLP</td>' in page

    # HTML: strings escaped, the stage's links and code spans, the figure; none of the reports as JSON.
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "b&lt;1&gt;" in page and "the &lt;bundle&gt;&#39;s own dataset" in page
    assert '<a href="evaluate/logpzo/report.json">logpZO (FAIL-Detect)</a>' in page
    assert "<code>calibrate --config x</code>" in page
    assert (
        '<a href="logs/calibrate.log">log</a>' in page
        and '<a href="bundle/manifest.json">manifest</a>' in page
    )
    assert '<img alt="fused_scores_kde.png" src="ablate/fused_scores_kde.png">' in page
    assert "Status: FAILED (calibrate, sim, evaluate)" in page
    assert '"three_class"' not in page and '"episodes"' not in page

    assert "**Status: FAILED (calibrate, sim, evaluate)**" in markdown
    assert "| `calibrate --config x` exited with code 2: <script>alert(1)</script> / bad |" in markdown
    assert (
        "[log](logs/calibrate.log)" in markdown
        and "![fused_scores_kde.png](ablate/fused_scores_kde.png)" in markdown
    )
    assert "| totals | baseline | routed |\n|---|---|---|\n| episodes | 6 | 6 |" in markdown
    assert "```" in markdown and 'three_class"' not in markdown
    assert routing_rows(None) == [] and expert_summary(Path("/nonexistent")) == []


def _check_monitor_stages(out: Path, manifest: dict) -> None:
    """The run-time monitor's stages: the perturbed test set, the offline comparison on the three test sets, and
    the routed episodes through the gateway's monitor, whose stops are the replay's on the same episodes."""
    perturbed = load_dataset(out / "perturbed_test.npz")
    assert len(perturbed) == 6 and set(perturbed.variant.tolist()) == {"base"} and perturbed.has_steps
    assert (perturbed.steps_valid.sum(axis=1) > 1).all(), "chunk boundaries past the first frame"
    monitor_manifest = json.loads((out / "bundle-monitor" / "manifest.json").read_text())
    assert monitor_manifest["monitor"]["params"]["alpha"] == 0.5
    # Its start routing is fitted as the served bundle's: the same D, split and seed.
    assert monitor_manifest["validation_episode_ids"] == manifest["validation_episode_ids"]
    report = json.loads((out / "monitor" / "report.json").read_text())
    columns = {c["name"]: c for c in report["datasets"]}
    assert list(columns) == ["LIBERO", "LIBERO-PRO", "LIBERO-perturbed"]
    for name, rows in (
        ("LIBERO", len(manifest["validation_episode_ids"])),
        ("LIBERO-PRO", 6),
        ("LIBERO-perturbed", 6),
    ):
        routing = columns[name]["monitor"]["routing"]
        assert routing["episodes"] == rows, name
        assert list(routing["routings"]) == ["start_only", "monitor_only", "both"]
        assert routing["routings"]["monitor_only"]["acted"] == rows
        assert routing["routings"]["start_only"]["stopped"] == 0
    assert "## Start-only vs monitor-only vs both" in (out / "monitor" / "report.md").read_text()
    # Through the gateway: the same episodes as the offline columns, stopped exactly where the replay stops them.
    for stage, column, variant in (
        ("sim_monitor", "LIBERO-PRO", "swap"),
        ("sim_monitor_perturbed", "LIBERO-perturbed", "base"),
    ):
        sim = json.loads((out / stage / "report.json").read_text())
        row = next(r for r in sim["rows"] if r["variant"] == variant)
        routed = row["routed"]
        assert routed["episodes"] == 6 and routed["errored"] == 0, stage
        both = columns[column]["monitor"]["routing"]["routings"]["both"]
        assert routed["act"] == both["acted"], stage
        assert routed["monitor_stopped"] == both["stopped"], stage
    summary = json.loads((out / "summary.json").read_text())["monitor"]
    assert summary == {name: c["monitor"]["routing"] for name, c in columns.items()}
    index = (out / "index.md").read_text()
    assert "## Run-time monitor: start-only vs monitor-only vs both" in index
    assert "](sim_monitor_perturbed/report.md)" in index


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_make_demo_tiny_end_to_end_then_cached(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = _demo([*TINY, "--out", str(out)])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    assert f"index at {out / 'index.md'}" in proc.stdout

    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok"
    assert {name: s["status"] for name, s in summary["stages"].items()} == dict.fromkeys(
        (
            "checkpoint",
            "demos",
            "collect",
            "collect_pro",
            "calibrate",
            "sim",
            "collect_perturbed",
            "sim_rule",
            "evaluate",
            "monitor",
            "sim_monitor",
            "sim_monitor_perturbed",
            "ablate",
        ),
        "done",
    )
    # Expert: one task, six init states attempted on libero_object.
    (expert,) = summary["expert"]
    assert expert["suite"] == "libero_object" and expert["recorded"] + expert["failed"] == 6
    assert expert["recorded"] >= 1

    # D: the demonstrated base task and the undemonstrated one, no LIBERO-PRO row.
    dataset = load_dataset(out / "D.npz")
    assert len(dataset) == 12
    assert set(dataset.variant.tolist()) == {"base"} and set(dataset.suite.tolist()) == {"libero_object"}
    task_of = np.array([int(e.split("/")[2]) for e in dataset.episode_id.tolist()])
    assert sorted(task_of.tolist()) == [0] * 6 + [1] * 6
    assert set(np.unique(dataset.outcome).tolist()) == {0, 1}
    assert dataset.outcome[task_of == 1].sum() == 0, "an undemonstrated task replays a wrong demonstration"

    manifest = json.loads((out / "bundle" / "manifest.json").read_text())
    assert manifest["dataset"]["rows"] == 12
    # --decision auto: the served rule is the validation split's choice, and the manifest says why.
    decision = manifest["decision"]
    assert decision["rule"] in ("mlp", "conformal") and decision["rule"] in decision["chosen"]["reason"]
    sim_rule = summary["stages"]["sim_rule"]["message"]
    # With --alpha 0.34 the 2 held-out successes give conformal thresholds: Table III runs with the other rule.
    assert decision["conformal"]["alpha"] == 0.34
    other = ({"mlp", "conformal"} - {decision["rule"]}).pop()
    assert sim_rule.startswith(f"{other} rule: ")
    other_sim = json.loads((out / "sim" / other / "report.json").read_text())
    assert {r["routed_n"] for r in routing_rows(other_sim)} == {6}
    # Think ran offline on every collected first frame; what parsed (a random VLM: maybe nothing) is z_text_think
    # and, for the successes of the detector split, the fused GMM's CoT-augmented reference rows.
    collection = json.loads((out / "collect" / "report.json").read_text())["run"]["collection"]
    assert collection["think_rows"] + collection["think_unparsed"] == 12
    assert collection["think_rows"] == int(dataset.has_think.sum())
    fused_rows = manifest["fused_reference_rows"]
    assert fused_rows["think_augmented"] <= min(fused_rows["successes"], collection["think_rows"])

    # The LIBERO-PRO test set: the baseline runs of the evaluated shifted variant, outcomes from the baseline.
    pro = load_dataset(out / "pro_test.npz")
    assert len(pro) == 6 and set(pro.variant.tolist()) == {"swap"}
    sim_cache = (out / "sim" / "episodes.jsonl").read_text()
    for key in pro.episode_id.tolist():
        assert f'"key": "{key}"' in sim_cache, (
            "the sim stage reuses the collected LIBERO-PRO baseline episodes"
        )

    # The simulation report: base and swap, baseline and routed, 6 episodes each, nothing errored.
    report = json.loads((out / "sim" / "report.json").read_text())
    rows = {(r["suite"], r["variant"]): r for r in routing_rows(report)}
    assert set(rows) == {("libero_object", "base"), ("libero_object", "swap")}
    for row in rows.values():
        assert row["baseline_n"] == 6 and row["routed_n"] == 6
        assert row["baseline_errored"] == 0 and row["routed_errored"] == 0
        assert row["act"] + row["abstain"] == 6
        assert 0 <= row["pf"] + row["unnecessary"] <= row["abstain"]
    # The retrieval policy replays the recorded demonstrations on their own scenes: each one succeeds.
    assert rows[("libero_object", "base")]["baseline_sr"] >= 100.0 * expert["recorded"] / 6 - 1e-9

    evaluation = json.loads((out / "evaluate" / "report.json").read_text())
    libero, libero_pro = evaluation["datasets"]
    assert (libero["name"], libero_pro["name"]) == ("LIBERO", "LIBERO-PRO")
    assert libero["counts"]["rows"] == len(manifest["validation_episode_ids"])
    assert libero_pro["counts"]["rows"] == 6
    for column in (libero, libero_pro):
        assert set(column["binary"]) == {"balanced_accuracy", "tpr", "tnr", "roc_auc"}
    assert "| Method | LIBERO Bal-Acc |" in (out / "evaluate" / "report.md").read_text()
    assert "rules" in libero and libero["rules"]["mlp"]["counts"]["rows"] == libero["counts"]["rows"]
    # The Table II baselines on the same split: a report with both columns, or the reason it could not be fitted.
    for name in ("logpzo", "safe_mlp"):
        folder = out / "evaluate" / name
        if (folder / "report.json").is_file():
            columns = json.loads((folder / "report.json").read_text())["datasets"]
            assert [c["name"] for c in columns] == ["LIBERO", "LIBERO-PRO"]
            assert json.loads((out / "baselines" / name / "manifest.json").read_text())["config"] == name
        else:
            assert "exited with code" in json.loads((folder / "skipped.json").read_text())["reason"]
            assert "not fitted on this D: " in summary["stages"]["evaluate"]["message"]
    _check_monitor_stages(out, manifest)
    pooled = report["suite_totals"]
    assert [(r["suite"], r["variant"]) for r in pooled] == [("all", "all")]
    assert pooled[0]["routed"]["episodes"] == 12
    table = json.loads((out / "ablate" / "component_analysis.json").read_text())
    assert len(table["configs"]) == 8
    for name in ("data_scaling.png", "fused_scores_kde.png"):
        assert (out / "ablate" / name).read_bytes()[:4] == b"\x89PNG"

    index = (out / "index.md").read_text()
    assert "**Status: complete**" in index
    for link in (
        "sim/report.md",
        "bundle/manifest.json",
        "ablate/component_analysis.md",
        "ablate/data_scaling.png",
        "D.npz",
        "logs/sim.log",
    ):
        assert f"]({link})" in index, link
        assert (out / link).exists(), link
    html_page = (out / "index.html").read_text()
    assert 'href="sim/report.md"' in html_page and "fused_scores_kde.png" in html_page
    assert "LIBERO-PRO Bal-Acc" in html_page and '<tr class="ref">' in html_page
    assert "The bundle serves the " in html_page and f"CPU cores ({other} rule)" in html_page
    assert not list((out / "stack").glob("*.pid")), "the stack must be down after the demo"

    # Second run, same configuration: every stage comes from the cache.
    again = _demo([*TINY, "--out", str(out)])
    assert again.returncode == 0, again.stderr[-3000:]
    cached = json.loads((out / "summary.json").read_text())["stages"]
    assert {s["status"] for s in cached.values()} == {"cached"}

    # A stage that fails is reported as failed, the stages needing it as not run, and the exit code says so.
    broken = _demo([*TINY, "--detector-config", "no_such_config", "--out", str(out)])
    # `att demo` exits 1; run through make, make reports a failed recipe with its own status 2.
    assert broken.returncode == (2 if broken.args[0] == "make" else 1), broken.stderr[-3000:]
    assert (
        "FAILED stages: calibrate, sim, sim_rule, evaluate, monitor, sim_monitor, sim_monitor_perturbed"
        in broken.stdout + broken.stderr
    )
    stages = json.loads((out / "summary.json").read_text())["stages"]
    assert stages["calibrate"]["status"] == "failed"
    assert (
        stages["sim"]["status"] == stages["sim_rule"]["status"] == stages["evaluate"]["status"] == "not run"
    )
    assert stages["ablate"]["status"] == "cached"
    assert (
        "**Status: FAILED (calibrate, sim, sim_rule, evaluate, monitor, sim_monitor, sim_monitor_perturbed)**"
        in (out / "index.md").read_text()
    )
