"""`make demo` end to end in a tiny setting: real expert, real LIBERO, real five-service stack, real detector.

The tiny setting: libero_object task 0 demonstrated on 6 initial states (3 per seed, 2 seeds), task 1 not
demonstrated (its rollouts are the failures of D), base and swap evaluated. 12 rows is about the smallest D the
detector calibrates on (its MLP split needs 4 samples).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from detector.dataset import load_dataset
from tools.demo import DemoConfig, expert_summary, routing_rows, to_html, to_markdown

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


def test_index_renders_tables_links_and_escapes() -> None:
    blocks = [
        ("h1", "T"),
        ("p", "see [a](x/a.md) and `c` <b>"),
        ("table", (["k", "v"], [["1", "2"]])),
        ("img", ("plot", "ablate/p.png")),
    ]
    md, page = to_markdown(blocks), to_html(blocks)
    assert "| k | v |" in md and "![plot](ablate/p.png)" in md
    assert '<a href="x/a.md">a</a>' in page and "<code>c</code>" in page and "&lt;b&gt;" in page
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
