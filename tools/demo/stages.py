"""The demo's stages: checkpoint, demonstrations, collection (D, the LIBERO-PRO and the perturbed test sets),
calibration, evaluation runs, evaluate, the run-time monitor (offline comparison, then through the gateway), ablate.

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

from att_wire.options import to_argv
from tools.demo.config import HOLD_MARGIN_STEPS, DemoConfig
from tools.demo.results import read_json
from tools.demo.runner import RECIPE_VERSION, Stage, StageFailed, StageResult, StageRunner, config_key, say

# The recipe of the evaluation episodes only (2: LIBERO-PRO lan/task episodes carry their BDDL instruction).
SIM_RECIPE_VERSION = 2
# The test datasets of `att evaluate`, as Table II's column names (the perturbed one: the monitor's comparison).
LIBERO_TEST, LIBERO_PRO_TEST, PERTURBED_TEST = "LIBERO", "LIBERO-PRO", "LIBERO-perturbed"


class Demo(StageRunner):
    """Runs the stages of one configuration into ``config.out_path``."""

    def __init__(self, config: DemoConfig, *, python: str = sys.executable) -> None:
        super().__init__(
            config.out_path,
            [
                Stage("checkpoint", self.stage_checkpoint),
                Stage("demos", self.stage_demos, ("checkpoint",)),
                Stage("collect", self.stage_collect, ("demos",)),
                Stage("collect_pro", self.stage_collect_pro, ("demos",)),
                Stage("collect_perturbed", self.stage_collect_perturbed, ("demos",)),
                Stage("calibrate", self.stage_calibrate, ("collect",)),
                Stage("sim", self.stage_sim, ("calibrate",)),
                Stage("sim_rule", self.stage_sim_rule, ("sim",)),
                Stage("evaluate", self.stage_evaluate, ("calibrate", "collect_pro")),
                Stage("monitor", self.stage_monitor, ("calibrate", "collect_pro", "collect_perturbed")),
                Stage("sim_monitor", self.stage_sim_monitor, ("monitor",)),
                Stage("sim_monitor_perturbed", self.stage_sim_monitor_perturbed, ("monitor",)),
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
    def stack(self, result: StageResult, bundle: str, monitor_bundle: str = "") -> Iterator[Any]:
        """The five services, the retrieval policy in a process of its own, on free ports; always stopped on exit.
        With ``monitor_bundle`` the gateway watches every Step of an acting episode (--on-alarm stop)."""
        from tools.stack.config import StackConfig, StackError
        from tools.stack.supervisor import describe, stack_up

        ports = {n: 0 for n in ("gateway", "embedding", "scoring", "router", "policy")}
        config = StackConfig(
            run_dir=str(self.path("stack")),
            ports=dict(ports),
            metrics_ports=dict(ports),
            bundle=bundle,
            # The retrieval policy is a backend of its own, not the embedding process's backbone: its own process.
            topology="separate",
            extra_args={
                "policy": [
                    "--backend",
                    "retrieval",
                    "--retrieval-library",
                    str(self.path("demos")),
                    # The monitor scores each chunk's z_vis: the retrieval policy then sends it (a vision pass).
                    *(["--retrieval-vision"] if monitor_bundle else []),
                ],
                **({"gateway": ["--monitor-bundle", monitor_bundle]} if monitor_bundle else {}),
            },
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
            "--suites",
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
            "--timeout-s",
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
        return args + to_argv(c.frames)

    @property
    def frames_key(self) -> list[str]:
        """How att sim sends frames: part of every key of a stage that runs it (its embeddings depend on it)."""
        return to_argv(self.config.frames)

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
                self.frames_key,
                "think_offline",
            ],
        )
        if self.cached(result, key, {"dataset": str(dataset), "report": str(report / "report.json")}):
            return
        suites = (*c.suites, *c.unseen_suites)
        self._collect(result, report, dataset, suites, ["base"], c.collect_task_ids)
        result.message = f"D: {self._collected(report)}"

    def stage_collect_pro(self, result: StageResult) -> None:
        """The LIBERO-PRO test set (Table II's second column): the baseline runs of the evaluated shifted variants,
        with their embeddings and outcomes; never part of D. The sim stage reuses these baseline episodes."""
        c = self.config
        report = self.path("collect_pro")
        dataset = self.path("pro_test.npz")
        shifted = [v for v in c.variants if v != "base"]
        if not shifted:
            result.key = self.key("collect_pro", [])
            result.message = "no LIBERO-PRO variant evaluated (--variants base): LIBERO column only"
            _remove(report)
            _remove(dataset)
            return
        key = self.key(
            "collect_pro",
            [
                c.suites,
                shifted,
                c.task_ids,
                c.init_states,
                c.seeds,
                self.image_size,
                self.max_steps,
                self.frames_key,
                SIM_RECIPE_VERSION,
            ],
        )
        if self.cached(result, key, {"dataset": str(dataset), "report": str(report / "report.json")}):
            return
        self._collect(result, report, dataset, c.suites, shifted, c.task_ids)
        result.message = f"LIBERO-PRO test set ({', '.join(shifted)}): {self._collected(report)}"

    def stage_collect_perturbed(self, result: StageResult) -> None:
        """The perturbed test set: the baseline runs of the evaluated base tasks with --perturb (a scene change
        mid-episode, unseen by the first frame), with their per-step arrays; never part of D."""
        c = self.config
        report = self.path("collect_perturbed")
        dataset = self.path("perturbed_test.npz")
        if self._monitor_not_asked(result, True, report, dataset):
            return
        key = self.key(
            "collect_perturbed",
            [
                c.suites,
                c.perturb,
                c.task_ids,
                c.init_states,
                c.seeds,
                self.image_size,
                self.max_steps,
                self.frames_key,
            ],
        )
        if self.cached(result, key, {"dataset": str(dataset), "report": str(report / "report.json")}):
            return
        self._collect(result, report, dataset, c.suites, ["base"], c.task_ids, "--perturb", c.perturb)
        result.message = f"perturbed test set ({c.perturb}): {self._collected(report)}"

    def _collect(
        self,
        result: StageResult,
        report: Path,
        dataset: Path,
        suites: Sequence[str],
        variants: Sequence[str],
        tasks: str,
        *flags: str,
    ) -> None:
        """Baseline episodes into ``dataset``, Think run offline on each first frame (z_text_think)."""
        from tools.stack.artifacts import demo_bundle_path

        _remove(report)
        _remove(dataset)
        # Baseline collection never consults scoring / router; they serve what `att stack up` would.
        bundle = str(demo_bundle_path()) if (demo_bundle_path() / "manifest.json").exists() else ""
        with self.stack(result, bundle) as stack:
            self.att(
                result,
                *self._sim_args(stack, suites, variants, "baseline", report, tasks),
                "--collect",
                str(dataset),
                "--think-offline",
                *flags,
            )
        if not dataset.is_file():
            raise StageFailed(f"att sim wrote no {dataset}; log {result.log}")

    @staticmethod
    def _collected(report: Path) -> str:
        collection = ((read_json(report / "report.json") or {}).get("run") or {}).get("collection") or {}
        return (
            f"{collection.get('rows', '?')} rollouts, errored (left out): {collection.get('skipped_errored', '?')}; "
            f"Think offline parsed on {collection.get('think_rows', '?')}, "
            f"unparsed on {collection.get('think_unparsed', '?')}"
        )

    def stage_calibrate(self, result: StageResult) -> None:
        c = self.config
        bundle = self.path("bundle")
        key = self.key("calibrate", [c.detector_config, c.calibration_seed, c.decision, c.alpha])
        if self.cached(result, key, {"bundle": str(bundle), "manifest": str(bundle / "manifest.json")}):
            self._publish(bundle)
            result.message += f"; {self._decision(bundle)}"
            return
        self._calibrate(
            result, bundle, c.detector_config, "--decision", c.decision, "--alpha", f"{c.alpha:g}"
        )
        if not (bundle / "manifest.json").is_file():
            raise StageFailed(f"att calibrate wrote no {bundle / 'manifest.json'}; log {result.log}")
        self._publish(bundle)
        result.message = self._decision(bundle)
        say(f"   {result.message}")

    @staticmethod
    def _decision(bundle: Path) -> str:
        """Which decision rule the bundle serves and, when the demo let the validation split choose, why."""
        decision = (read_json(bundle / "manifest.json") or {}).get("decision") or {}
        reason = (decision.get("chosen") or {}).get("reason")
        return f"decision rule {decision.get('rule', 'mlp')}" + (f": {reason}" if reason else "")

    def _calibrate(
        self, result: StageResult, bundle: Path, config: str, *flags: str, log_name: str | None = None
    ) -> None:
        """`att calibrate` of ``config`` on D into a fresh ``bundle`` folder, on the demo's calibration seed."""
        _remove(bundle)
        seed = str(self.config.calibration_seed)
        argv = [
            "--dataset",
            str(self.path("D.npz")),
            "--out",
            str(bundle),
            "--config",
            config,
            "--seed",
            seed,
        ]
        self.att(result, "calibrate", *argv, *flags, log_name=log_name)

    def _publish(self, bundle: Path) -> None:
        """For the default output folder the bundle already is $ATT_CACHE_DIR/demo/bundle (`att stack up`)."""
        from tools.stack.artifacts import demo_bundle_path

        if bundle.resolve() == demo_bundle_path().resolve():
            say(f"   `att stack up` now serves this bundle ({bundle})")

    def stage_sim(self, result: StageResult) -> None:
        self._routed_runs(result, self.path("sim"), self.path("bundle"), "sim")

    def stage_sim_rule(self, result: StageResult) -> None:
        """Table III with the bundle's other decision rule (sim/<rule>/), beside the served one's: the same
        detectors and MLP, the same episodes. Skipped when the bundle has one rule only (a small D gives the
        conformal rule too few held-out successes)."""
        from detector.bundle import BundleError, CalibrationBundle
        from detector.decision import with_decision_rule

        try:
            bundle = CalibrationBundle.load(self.path("bundle"))
        except BundleError as exc:
            raise StageFailed(f"bundle: {exc}") from exc
        others = [rule for rule in bundle.available_rules if rule != bundle.decision_rule]
        if not self.config.compare_rules or not others:
            if self.cached(result, self.key("sim_rule", [self.config.compare_rules, bundle.bundle_id]), {}):
                return
            result.message = (
                "not asked (--compare-rules false)"
                if not self.config.compare_rules
                else f"skipped: the bundle serves {bundle.decision_rule} only ({bundle.conformal_unavailable})"
            )
            return
        rule = others[0]
        variant = self.path(f"bundle-{rule}")
        _remove(variant)
        with_decision_rule(bundle, rule).save(variant)  # a second, cheap to write: same arrays, other rule
        self._routed_runs(result, self.path("sim", rule), variant, "sim_rule")
        result.message = f"{rule} rule: {result.message}"

    def _routed_runs(
        self,
        result: StageResult,
        report: Path,
        bundle: Path,
        recipe: str,
        *,
        variants: Sequence[str] | None = None,
        baselines: Sequence[str] = ("collect", "collect_pro"),
        monitor: bool = False,
        flags: Sequence[str] = (),
    ) -> None:
        """att sim baseline + routed on the evaluated suites and ``variants`` (default: the evaluated ones) into
        ``report``, with ``bundle``; the baseline episodes come from the ``baselines`` stages' collections.
        ``monitor``: the gateway watches the routed episodes with the bundle's run-time monitor."""
        c = self.config
        variants = tuple(variants or c.variants)
        # The episode cache of att sim stays valid while policy, bundle and rendering are unchanged; the plan
        # (variants, seeds, ...) may grow, and att sim runs only what its cache lacks.
        cache_key = self.key(
            recipe, [self.image_size, self.max_steps, self.frames_key, SIM_RECIPE_VERSION, *flags]
        )
        key = config_key([cache_key, c.suites, variants, c.task_ids, c.init_states, c.seeds])
        if self.cached(
            result, key, {"report": str(report / "report.json"), "markdown": str(report / "report.md")}
        ):
            return
        marker = report / ".demo_cache_key"
        if not marker.is_file() or marker.read_text().strip() != cache_key:
            _remove(report)
            report.mkdir(parents=True)
            marker.write_text(cache_key + "\n")
            # The collected base and LIBERO-PRO episodes are this evaluation's baseline episodes (same policy,
            # same initial states, deterministic): reuse them instead of running them again.
            with open(report / "episodes.jsonl", "wb") as cache:
                for name in baselines:
                    collected = self.path(name, "episodes.jsonl")
                    if collected.is_file():
                        cache.write(collected.read_bytes())
        with self.stack(result, str(bundle), str(bundle) if monitor else "") as stack:
            self.att(
                result,
                *self._sim_args(stack, c.suites, variants, "baseline,routed", report, c.task_ids),
                *flags,
            )
        sim = read_json(report / "report.json")
        if not sim:
            raise StageFailed(f"att sim wrote no report in {report}; log {result.log}")
        totals = sim.get("totals") or {}
        result.message = f"episodes {totals.get('episodes')}, errored {totals.get('errored')}"

    def stage_evaluate(self, result: StageResult) -> None:
        """Table II's columns: D's validation episodes (LIBERO) and the LIBERO-PRO test set, when there is one."""
        report = self.path("evaluate")
        columns = [(LIBERO_TEST, self.path("D.npz"))]
        if self.path("pro_test.npz").is_file():
            columns.append((LIBERO_PRO_TEST, self.path("pro_test.npz")))
        c = self.config
        key = self.key("evaluate", [[name for name, _ in columns], c.baselines])
        outputs = {"report": str(report / "report.json"), "table": str(report / "report.md")}
        outputs |= {name: str(report / name) for name in c.baselines}  # report.json, or skipped.json
        if self.cached(result, key, outputs):
            return
        _remove(report)
        datasets = [arg for name, path in columns for arg in ("--dataset", f"{name}={path}")]
        self.att(result, "evaluate", "--bundle", str(self.path("bundle")), *datasets, "--report", str(report))
        log = result.log
        skipped = [
            name for name in c.baselines if not self._evaluate_baseline(result, name, datasets, report)
        ]
        result.log = log
        result.message = f"Table II columns: {', '.join(name for name, _ in columns)}" + (
            f"; baselines beside ours: {', '.join(c.baselines)}" if c.baselines else ""
        )
        if skipped:
            result.message += f" (not fitted on this D: {', '.join(skipped)}; see evaluate/NAME/skipped.json)"

    def _evaluate_baseline(self, result: StageResult, name: str, datasets: list[str], report: Path) -> bool:
        """A Table II baseline on the same split (same D, same seed) as ours, a row of its own in evaluate/NAME/.
        One that cannot be fitted on this D (a small D may lack an outcome in a split) is recorded as skipped,
        with the reason, and the stage goes on: ours does not depend on it."""
        bundle = self.path("baselines", name)
        try:
            self._calibrate(result, bundle, name, log_name=f"evaluate-{name}")
            self.att(
                result,
                "evaluate",
                "--bundle",
                str(bundle),
                *datasets,
                "--report",
                str(report / name),
                log_name=f"evaluate-{name}",
            )
        except StageFailed as exc:
            say(f"   baseline {name} skipped: {exc}")
            (report / name).mkdir(parents=True, exist_ok=True)
            (report / name / "skipped.json").write_text(
                json.dumps({"baseline": name, "reason": str(exc)}) + "\n"
            )
            return False
        return True

    def _monitor_columns(self) -> list[tuple[str, Path]]:
        """The monitor's test sets: D's validation episodes, the LIBERO-PRO and the perturbed test sets."""
        columns = [(LIBERO_TEST, self.path("D.npz"))]
        for name, file in ((LIBERO_PRO_TEST, "pro_test.npz"), (PERTURBED_TEST, "perturbed_test.npz")):
            if self.path(file).is_file():
                columns.append((name, self.path(file)))
        return columns

    def stage_monitor(self, result: StageResult) -> None:
        """The run-time monitor fitted into a bundle of its own (bundle-monitor/: the served bundle's detector,
        router and decision rule, the same D, split and seed, plus the monitor), then `att evaluate --monitor`:
        its coverage check and start-only vs monitor-only vs both on every test set (monitor/report.md)."""
        c = self.config
        bundle, report = self.path("bundle-monitor"), self.path("monitor")
        if self._monitor_not_asked(result, False, bundle, report):
            return
        columns = self._monitor_columns()
        key = self.key(
            "monitor",
            [
                c.detector_config,
                c.calibration_seed,
                c.decision,
                c.alpha,
                c.monitor_alpha,
                [name for name, _ in columns],
            ],
        )
        outputs = {
            "bundle": str(bundle / "manifest.json"),
            "report": str(report / "report.json"),
            "table": str(report / "report.md"),
        }
        if self.cached(result, key, outputs):
            return
        flags = ("--decision", c.decision, "--alpha", f"{c.alpha:g}", "--monitor")
        flags += ("--monitor-alpha", f"{c.monitor_alpha:g}")
        self._calibrate(result, bundle, c.detector_config, *flags)
        _remove(report)
        datasets = [arg for name, path in columns for arg in ("--dataset", f"{name}={path}")]
        self.att(result, "evaluate", "--bundle", str(bundle), *datasets, "--report", str(report), "--monitor")
        if not (report / "report.json").is_file():
            raise StageFailed(f"att evaluate wrote no {report / 'report.json'}; log {result.log}")
        result.message = f"start-only vs monitor-only vs both on {', '.join(name for name, _ in columns)}"

    def stage_sim_monitor(self, result: StageResult) -> None:
        """The routed episodes of the evaluated variants again (sim_monitor/), the gateway watching every Step with
        bundle-monitor's monitor (--on-alarm stop); their baseline runs are the collected ones."""
        if self._monitor_not_asked(result, False, self.path("sim_monitor")):
            return
        self._routed_runs(
            result, self.path("sim_monitor"), self.path("bundle-monitor"), "sim_monitor", monitor=True
        )

    def stage_sim_monitor_perturbed(self, result: StageResult) -> None:
        """The same with --perturb on the evaluated base tasks (sim_monitor_perturbed/): a scene change the first
        frame cannot show; the baseline runs are the perturbed test set's."""
        c = self.config
        report = self.path("sim_monitor_perturbed")
        if self._monitor_not_asked(result, True, report):
            return
        self._routed_runs(
            result,
            report,
            self.path("bundle-monitor"),
            "sim_monitor_perturbed",
            variants=("base",),
            baselines=("collect_perturbed",),
            monitor=True,
            flags=("--perturb", c.perturb),
        )
        result.message = f"{c.perturb}: {result.message}"

    def _monitor_not_asked(self, result: StageResult, needs_perturb: bool, *outputs: Path) -> bool:
        """True (the stage done, its old ``outputs`` removed) when --monitor false, or, for a stage of the perturbed
        set (``needs_perturb``), --perturb none."""
        c = self.config
        if c.monitor and not (needs_perturb and not c.perturb):
            return False
        result.key = self.key(result.name, [c.monitor, c.perturb])
        result.message = "not asked (--monitor false or --perturb none)"
        for path in outputs:
            _remove(path)
        return True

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
