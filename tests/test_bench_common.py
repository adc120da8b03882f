"""The benchmarks' shared helpers (bench/common.py), and how the bench package imports its modules."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from bench import common
from tools.stack.config import SERVICE_NAMES, StackConfig

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_percentiles_are_in_milliseconds() -> None:
    seconds = [0.001, 0.002, 0.003, 0.004, 0.100]
    assert common.percentile_ms(seconds, 50) == pytest.approx(3.0)
    assert common.percentile_ms(seconds, 99) == pytest.approx(float(np.percentile(seconds, 99)) * 1e3)
    assert math.isnan(common.percentile_ms([], 50))
    summary = common.latency_summary(seconds)
    assert summary == {"p50_ms": pytest.approx(3.0), "p99_ms": pytest.approx(96.16), "n": 5}
    assert common.latency_line(seconds) == "p50   3.00 ms  p90  61.60 ms  p99  96.16 ms  (n=5)"


def test_start_stack_asks_the_supervisor_for_free_ports(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    asked: list[tuple[StackConfig, bool]] = []
    monkeypatch.setattr(
        common.supervisor, "stack_up", lambda config, progress: asked.append((config, progress))
    )
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "bundle").mkdir()
    common.start_stack(
        tmp_path / "run",
        str(tmp_path / "ckpt"),
        tmp_path / "bundle",
        topology="separate",
        startup_timeout_s=5,
    )
    ((config, progress),) = asked
    assert progress is False
    assert config.ports == dict.fromkeys(SERVICE_NAMES, 0)
    assert config.metrics_ports == dict.fromkeys(SERVICE_NAMES, 0)
    assert config.run_path == tmp_path / "run"
    assert (config.checkpoint, config.bundle) == (str(tmp_path / "ckpt"), str(tmp_path / "bundle"))
    assert (config.topology, config.startup_timeout_s) == ("separate", 5)


def _module_level_path_edits(tree: ast.Module) -> list[int]:
    """Lines of statements outside functions that touch sys.path."""
    lines = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            continue
        for sub in ast.walk(node):
            if (
                isinstance(sub, ast.Attribute)
                and sub.attr == "path"
                and getattr(sub.value, "id", "") == "sys"
            ):
                lines.append(sub.lineno)
    return lines


@pytest.mark.parametrize("path", sorted(BENCH.glob("*.py")), ids=lambda p: p.name)
def test_bench_modules_import_their_siblings_through_the_package(path: Path) -> None:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    assert _module_level_path_edits(tree) == [], f"{path.name} edits sys.path at import"
    siblings = {p.stem for p in BENCH.glob("*.py")} - {"__init__"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            bare = [a.name for a in node.names if a.name in siblings]
        elif isinstance(node, ast.ImportFrom):
            bare = [node.module] if node.level == 0 and node.module in siblings else []
            assert node.level == 0, f"{path.name}:{node.lineno}: a relative import"
        else:
            continue
        assert not bare, f"{path.name}:{node.lineno}: import {bare[0]} as bench.{bare[0]}"


def test_the_package_itself_needs_only_the_standard_library() -> None:
    """`python -m bench.gpu_wheels` runs on any Python, so importing the package may not pull numpy."""
    tree = ast.parse((BENCH / "__init__.py").read_text(encoding="utf-8"))
    assert not [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)]
