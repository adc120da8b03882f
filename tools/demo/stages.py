"""The demo's stages: checkpoint, demonstrations, collection, calibration, evaluation runs, evaluate, ablate.

Each one skips itself when its key and outputs are unchanged (StageRunner.cached), runs `att` / the expert as a
child process, and raises StageFailed with the reason and its log when its output is missing.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from tools.demo.config import HOLD_MARGIN_STEPS, DemoConfig
from tools.demo.results import read_json
from tools.demo.runner import RECIPE_VERSION, Stage, StageFailed, StageResult, StageRunner, config_key, say

# The recipe of the evaluation episodes only (2: LIBERO-PRO lan/task episodes carry their BDDL instruction).
SIM_RECIPE_VERSION = 2


class Demo(StageRunner):
    """Runs the stages of one configuration into ``config.out_path``."""

    def __init__(self, config: DemoConfig, *, python: str = sys.executable) -> None:
        super().__init__(
            config.out_path,
            [
                Stage("checkpoint", self.stage_checkpoint),
                Stage("demos", self.stage_demos, ("checkpoint",)),
                Stage("collect", self.stage_collect, ("demos",)),
                Stage("calibrate", self.stage_calibrate, ("collect",)),
                Stage("sim", self.stage_sim, ("calibrate",)),
                Stage("evaluate", self.stage_evaluate, ("calibrate",)),
                Stage("ablate", self.stage_ablate, ("collect",)),
            ],
        )
        self.config = config
        self.python = python
        self.checkpoint = ""
        self.image_size = 0
        self.max_steps = 0  # resolved cap passed to att sim (0: the suite limits)
        self._stack: Any = None

    def att(self, result: StageResult, *args: str, log_name: str | None = None) -> None:
        self.command(result, [self.python, "-m", "tools.cli", *args], log_name)

    def release(self) -> None:
        self._stop_stack()

    @contextlib.contextmanager
    def stack(self, result: StageResult, bundle: str) -> Iterator[Any]:
        """The five services with the retrieval policy on free ports; always stopped on exit."""
        from tools.stack.config import StackConfig, StackError
        from tools.stack.supervisor import describe, stack_up

        ports = {n: 0 for n in ("gateway", "embedding", "scoring", "router", "policy")}
        config = StackConfig(
            run_dir=str(self.path("stack")),
            ports=dict(ports),
            metrics_ports=dict(ports),
            bundle=bundle,
            extra_args={"policy": ["--backend", "retrieval", "--retrieval-library", str(self.path("demos"))]},
        )
        try:
            self._stack = stack_up(config)
        except (StackError, ValueError) as exc:
            raise StageFailed(f"the stack did not start: {exc}") from exc
        text = describe(self._stack)
        say(text)
        with open(self.path("logs", f"{result.name}.stack.log"), "a") as handle:
            handle.write(text + "\n")
        result.outputs["stack_logs"] = str(self.path("stack", "logs"))
        try:
            yield self._stack
        finally:
            self._stop_stack()

    def _stop_stack(self) -> None:
        stack, self._stack = self._stack, None
        if stack is not None:
            from tools.stack.supervisor import clear_state, stop_processes

            stop_processes(stack.services, 10.0)
            clear_state(stack.run_dir, stack.services)
            say("   stack stopped")

    def _sim_args(
        self, stack: Any, suites: Sequence[str], variants: Sequence[str], mode: str, report: Path, tasks: str
    ) -> list[str]:
        c = self.config
        args = [
            "sim",
            "--suite",
            ",".join(suites),
            "--variants",
            ",".join(variants),
            "--episodes",
            str(c.init_states),
            "--seeds",
            str(c.seeds),
            "--tasks",
            tasks,
            "--mode",
            mode,
            "--report",
            str(report),
            "--workers",
            str(c.workers),
            "--image-size",
            str(self.image_size),
            "--timeout",
            str(c.timeout_s),
            "--gateway",
            stack.target("gateway"),
            "--policy",
            stack.target("policy"),
            "--embedding",
            stack.target("embedding"),
        ]
        if self.max_steps:
            args += ["--max-steps", str(self.max_steps)]
        return args

    def stage_checkpoint(self, result: StageResult) -> None:
        from services.common.config import cache_dir
        from testing.checkpoints import tiny_smolvla_checkpoint

        try:
            self.checkpoint = str(tiny_smolvla_checkpoint(cache_dir() / "checkpoints"))
        except Exception as exc:  # whatever broke the builder, the demo cannot go on without a backbone
            raise StageFailed(f"tiny SmolVLA checkpoint: {type(exc).__name__}: {exc}") from exc
        self.image_size = self.config.image_size or backbone_image_size(Path(self.checkpoint))
        key = config_key([RECIPE_VERSION, self.checkpoint, _fingerprint(Path(self.checkpoint))])
        # The builder caches the checkpoint itself; "cached" here means the same files as the last run.
        cached = self.cached(result, key, {"checkpoint": self.checkpoint})
        result.message = (
            f"{'cached: ' if cached else ''}{self.checkpoint} "
            f"(camera images {self.image_size}x{self.image_size})"
        )
        say(f"   {result.message}")

    def stage_demos(self, result: StageResult) -> None:
        c = self.config
        root = self.path("demos")
        key = self.key("demos", [c.suites, c.task_ids, c.demo_init_states, self.image_size])
        meta = root / "meta" / "att_demonstrations.json"
        if self.cached(result, key, {"demos": str(root), "meta": str(meta)}):
            note = result.message
            self._demos_ready(result, meta)
            result.message = f"{note}; {result.message}"
            return
        _remove(root)
        self.command(
            result,
            [
                self.python,
                "-m",
                "tools.expert",
                "--root",
                str(root),
                "--suites",
                ",".join(c.suites),
                "--tasks",
                c.task_ids,
                "--init-states",
                c.demo_init_states,
                "--image-size",
                str(self.image_size),
            ],
        )
        self._demos_ready(result, meta)

    def _demos_ready(self, result: StageResult, meta: Path) -> None:
        """Checks the library and resolves the step cap from its longest demonstration."""
        if not meta.is_file():
            raise StageFailed(f"the expert wrote no {meta}; log {result.log}")
        episodes = json.loads(meta.read_text()).get("episodes", [])
        if self.config.max_steps == -1 and episodes:
            self.max_steps = max(int(e["steps"]) for e in episodes) + HOLD_MARGIN_STEPS
        else:
            self.max_steps = max(self.config.max_steps, 0)
        result.message = (
            f"{len(episodes)} demonstrations; episodes capped at {self.max_steps or 'the suite limit'} steps"
        )
        if not episodes:
            raise StageFailed(
                f"the expert recorded no demonstration (see {meta}); the retrieval policy needs one"
            )

    def stage_collect(self, result: StageResult) -> None:
        from tools.stack.artifacts import demo_bundle_path

        c = self.config
        report = self.path("collect")
        dataset = self.path("D.npz")
        key = self.key(
            "collect",
            [
                c.suites,
                c.unseen_suites,
                c.collect_task_ids,
                c.init_states,
                c.seeds,
                self.image_size,
                self.max_steps,
            ],
        )
        if self.cached(result, key, {"dataset": str(dataset), "report": str(report / "report.json")}):
            return
        _remove(report)
        _remove(dataset)
        # Baseline collection never consults scoring / router; they serve what `att stack up` would.
        bundle = str(demo_bundle_path()) if (demo_bundle_path() / "manifest.json").exists() else ""
        with self.stack(result, bundle) as stack:
            suites = (*c.suites, *c.unseen_suites)
            self.att(
                result,
                *self._sim_args(stack, suites, ["base"], "baseline", report, c.collect_task_ids),
                "--collect",
                str(dataset),
            )
        if not dataset.is_file():
            raise StageFailed(f"att sim wrote no {dataset}; log {result.log}")
        collection = ((read_json(report / "report.json") or {}).get("run") or {}).get("collection") or {}
        result.message = (
            f"{collection.get('rows', '?')} rollouts in D; errored (left out): "
            f"{collection.get('skipped_errored', '?')}"
        )

    def stage_calibrate(self, result: StageResult) -> None:
        c = self.config
        bundle = self.path("bundle")
        key = self.key("calibrate", [c.detector_config, c.calibration_seed])
        if self.cached(result, key, {"bundle": str(bundle), "manifest": str(bundle / "manifest.json")}):
            self._publish(bundle)
            return
        _remove(bundle)
        self.att(
            result,
            "calibrate",
            "--dataset",
            str(self.path("D.npz")),
            "--out",
            str(bundle),
            "--config",
            c.detector_config,
            "--seed",
            str(c.calibration_seed),
        )
        if not (bundle / "manifest.json").is_file():
            raise StageFailed(f"att calibrate wrote no {bundle / 'manifest.json'}; log {result.log}")
        self._publish(bundle)

    def _publish(self, bundle: Path) -> None:
        """For the default output folder the bundle already is $ATT_CACHE_DIR/demo/bundle (`att stack up`)."""
        from tools.stack.artifacts import demo_bundle_path

        if bundle.resolve() == demo_bundle_path().resolve():
            say(f"   `att stack up` now serves this bundle ({bundle})")

    def stage_sim(self, result: StageResult) -> None:
        c = self.config
        report = self.path("sim")
        # The episode cache of att sim stays valid while policy, bundle and rendering are unchanged; the plan
        # (variants, seeds, ...) may grow, and att sim runs only what its cache lacks.
        cache_key = self.key("sim", [self.image_size, self.max_steps, SIM_RECIPE_VERSION])
        key = config_key([cache_key, c.suites, c.variants, c.task_ids, c.init_states, c.seeds])
        if self.cached(
            result, key, {"report": str(report / "report.json"), "markdown": str(report / "report.md")}
        ):
            return
        marker = report / ".demo_cache_key"
        if not marker.is_file() or marker.read_text().strip() != cache_key:
            _remove(report)
            report.mkdir(parents=True)
            marker.write_text(cache_key + "\n")
            # The collected base episodes are this evaluation's baseline base episodes (same policy, same
            # initial states, deterministic): reuse them instead of running them again.
            collected = self.path("collect", "episodes.jsonl")
            if collected.is_file():
                shutil.copyfile(collected, report / "episodes.jsonl")
        with self.stack(result, str(self.path("bundle"))) as stack:
            self.att(
                result, *self._sim_args(stack, c.suites, c.variants, "baseline,routed", report, c.task_ids)
            )
        sim = read_json(report / "report.json")
        if not sim:
            raise StageFailed(f"att sim wrote no report in {report}; log {result.log}")
        totals = sim.get("totals") or {}
        result.message = f"episodes {totals.get('episodes')}, errored {totals.get('errored')}"

    def stage_evaluate(self, result: StageResult) -> None:
        report = self.path("evaluate")
        key = self.key("evaluate", [])
        if self.cached(result, key, {"report": str(report / "report.json")}):
            return
        _remove(report)
        self.att(
            result,
            "evaluate",
            "--bundle",
            str(self.path("bundle")),
            "--dataset",
            str(self.path("D.npz")),
            "--report",
            str(report),
        )

    def stage_ablate(self, result: StageResult) -> None:
        c = self.config
        report = self.path("ablate")
        key = self.key("ablate", [c.ablate_seeds, c.ablate_fractions])
        names = (
            "component_analysis.json",
            "component_analysis.md",
            "data_scaling.png",
            "fused_scores_kde.png",
        )
        if self.cached(result, key, {n: str(report / n) for n in names}):
            return
        _remove(report)
        self.att(
            result,
            "ablate",
            "--dataset",
            str(self.path("D.npz")),
            "--report",
            str(report),
            "--seeds",
            str(c.ablate_seeds),
            "--fractions",
            ",".join(f"{f:g}" for f in c.ablate_fractions),
        )
        lacking = [n for n in names if not (report / n).is_file()]
        if lacking:
            raise StageFailed(f"att ablate did not write {', '.join(lacking)}; log {result.log}")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _fingerprint(checkpoint: Path) -> str:
    """Sizes and mtimes of the checkpoint's files (a rebuilt checkpoint invalidates everything after it)."""
    rows = []
    for p in sorted(checkpoint.rglob("*")):
        if p.is_file():
            st = p.stat()
            rows.append([str(p.relative_to(checkpoint)), st.st_size, int(st.st_mtime)])
    return config_key(rows)


def backbone_image_size(checkpoint: Path) -> int:
    """The square image size the backbone resizes to (lerobot config ``resize_imgs_with_padding``), else 128."""
    try:
        cfg = json.loads((checkpoint / "config.json").read_text())
    except (OSError, ValueError):
        return 128
    size = cfg.get("resize_imgs_with_padding") or cfg.get("image_resolution")
    if isinstance(size, list | tuple) and size and int(size[0]) == int(size[-1]):
        return int(size[0])
    return 128
