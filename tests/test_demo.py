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
    manifest = {"bundle_id": "b<1>", "config": "gmm_fused", "splits": {"detector": 6, "validation": 3}}
    _write_json(out / "bundle" / "manifest.json", {**manifest, "metrics": metrics})
    _write_json(out / "evaluate" / "report.json", {"scope": "the <bundle>'s own dataset", **metrics})
    baseline = {"sr_mean": 50.0, "sr_std": 0.0, "episodes": 6, "errored": 0, "t_inf_mean_s": 0.25}
    routed = {**baseline, "act": 4, "abstain": 2, "act_through_think": 1, "abstain_through_think": 0}
    _write_json(
        out / "sim" / "report.json",
        {
            "rows": [{"suite": "libero_object", "variant": "swap", "baseline": baseline, "routed": routed}],
            "totals": {"episodes": {"baseline": 6, "routed": 6}, "abstentions": 2, "prevented_failures": 1},
        },
    )
    ablation = {"configs": {"gmm_fused": {"macro_f1": {"mean": 70.0, "std": 1.5}}}}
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
    note = "`calibrate --config x` exited with code 2: <script>alert(1)</script> | bad".replace("`", "")
    for row in (
        ["calibrate", "failed", "12", note, "manifest", "log"],
        ["evaluate", "not run", "3", "needs calibrate", "", ""],
        ["precision", "0.833"],
        ["roc_auc", "–"],
        ["counts", "act", "think", "abstain"],
        ["initial", "3", "1", "2"],
        ["final", "4", "–", "2"],
        ["totals", "baseline", "routed"],
        ["episodes", "6", "6"],
        ["prevented_failures", "1"],
        ["split", "value"],
        ["validation", "3"],
        [
            "libero_object",
            "swap",
            "50.0 ± 0.0",
            "50.0 ± 0.0",
            "–",
            "–",
            "4 (1) / 2 (0)",
            "0.25",
            "0.25",
            "6 (0) / 6 (0)",
        ],
        ["gmm_fused", "–", "–", "70.00 ± 1.50", "–", "–"],
    ):
        # The detector's metrics appear twice: the bundle's (att calibrate) and att evaluate's.
        assert rows.count(row) == (2 if row[0] in ("precision", "roc_auc") else 1), row

    # HTML: strings escaped, the stage's links and code spans, the figure; none of the reports as JSON.
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "b&lt;1&gt;" in page and "the &lt;bundle&gt;&#39;s own dataset" in page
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
        ("checkpoint", "demos", "collect", "calibrate", "sim", "evaluate", "ablate"), "done"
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
    assert set(evaluation["binary"]) >= {"balanced_accuracy", "tpr", "tnr", "roc_auc"}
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
    assert "FAILED stages: calibrate, sim, evaluate" in broken.stdout + broken.stderr
    stages = json.loads((out / "summary.json").read_text())["stages"]
    assert stages["calibrate"]["status"] == "failed"
    assert stages["sim"]["status"] == stages["evaluate"]["status"] == "not run"
    assert stages["ablate"]["status"] == "cached"
    assert "**Status: FAILED (calibrate, sim, evaluate)**" in (out / "index.md").read_text()
