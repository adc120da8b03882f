"""`att demo` (`make demo`): the whole loop on this machine, measured, into one folder with an index page.

Stages (each one skipped when its output exists for the same configuration, so a second run is fast):

1. ``checkpoint``  the offline tiny SmolVLA (testing.checkpoints, cached under $ATT_CACHE_DIR).
2. ``demos``       scripted-expert demonstrations on the seen suites (``python -m tools.expert``), recorded
                   on exactly the initial states the simulation visits, at the backbone's image size.
3. ``collect``     the stack with the retrieval policy (``--backend retrieval``); ``att sim --mode baseline
                   --collect``: the seen suites' first N base tasks (demonstrated) and their next K base tasks
                   (not demonstrated: the policy replays a wrong demonstration), plus any unseen suites, into
                   D.npz. LIBERO-PRO stays out of D, as in the paper.
4. ``calibrate``   ``att calibrate`` on D (the bundle; published as $ATT_CACHE_DIR/demo/bundle for the
                   default output folder, which ``att stack up`` then serves).
5. ``sim``         the stack restarted with that bundle; ``att sim --mode baseline,routed`` on the seen suites'
                   LIBERO base and LIBERO-PRO variants (the base baseline episodes are the collected ones:
                   LIBERO and the open-loop retrieval policy are deterministic from an initial state).
6. ``evaluate``    ``att evaluate`` (the bundle's validation episodes of D).
7. ``ablate``      ``att ablate`` on D: Table I component analysis, data scaling, fused-score KDE.
8. ``index``       index.md / index.html linking everything, with the timings of each stage.

The stack always stops at the end (also on error and Ctrl-C). A failed stage is marked in the index, later
stages that need it are marked as not run, and the command exits non-zero. No figure is ever filled in.

    att demo [--suites libero_object] [--tasks-per-suite 3] [--unseen-tasks 4] [--unseen-suites '']
             [--init-states 2] [--seeds 3] [--variants base,swap] [--max-steps 0] [--workers 2] [--out DIR]

The default size (18 demonstrations, D of 42 rollouts, 54 evaluation episodes) finishes within 30 minutes on
2 CPU cores, also from nothing; the cameras render only for the frames a service gets, so an episode costs a few
seconds and the demonstrations (rendered on every step, as a dataset must be) are the longest stage. Scale up
with e.g. ``--variants base,lan,object,swap,task`` (all LIBERO-PRO variants, ~10 more minutes) or
``--tasks-per-suite 5 --unseen-tasks 5 --suites libero_object,libero_spatial``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import html
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

STAGES = ("checkpoint", "demos", "collect", "calibrate", "sim", "evaluate", "ablate")
STATE_FILE = "stages.json"
# Bump when a stage's recipe changes in a way its configuration does not capture, so caches rebuild.
RECIPE_VERSION = 1
# The same for the evaluation episodes only (2: LIBERO-PRO lan/task episodes carry their BDDL instruction).
SIM_RECIPE_VERSION = 2
# Steps an episode may run past the longest demonstration (max_steps=-1): objects settle, then nothing moves.
HOLD_MARGIN_STEPS = 30
DEFAULT_MAX_STEPS = 0


def _csv(value: str | Sequence[str]) -> tuple[str, ...]:
    items = value.split(",") if isinstance(value, str) else list(value)
    return tuple(s.strip() for s in items if s.strip())


def default_out() -> Path:
    from services.common.config import cache_dir

    return cache_dir() / "demo"


@dataclass
class DemoConfig:
    """What the demo runs. Lists are comma-separated on the command line."""

    suites: tuple[str, ...] = field(
        default=("libero_object",),
        metadata={"help": "seen suites: demonstrations recorded, base + LIBERO-PRO variants evaluated"},
    )
    tasks_per_suite: int = field(
        default=3, metadata={"help": "first N tasks of every seen suite: demonstrated and evaluated"}
    )
    unseen_tasks: int = field(
        default=4,
        metadata={"help": "the next K tasks of every seen suite go into D without demonstrations (failures)"},
    )
    unseen_suites: tuple[str, ...] = field(
        default=(),
        metadata={"help": "whole suites without demonstrations whose first N+K base tasks also go into D"},
    )
    init_states: int = field(default=2, metadata={"help": "episodes (initial states) per task and seed"})
    seeds: int = field(default=3, metadata={"help": "seeds S; seed s visits init states s*N .. s*N+N-1"})
    variants: tuple[str, ...] = field(
        default=("base", "swap"),
        metadata={"help": "evaluated variants: base and LIBERO-PRO lan, object, swap, task"},
    )
    workers: int = field(default=2, metadata={"help": "parallel environment processes of att sim"})
    image_size: int = field(default=0, metadata={"help": "camera pixels (square); 0: the backbone's size"})
    max_steps: int = field(
        default=DEFAULT_MAX_STEPS,
        metadata={
            "help": "cap on env steps per episode; 0: the suite limit (LIBERO's protocol; some expert "
            "demonstrations of libero_object take 250 steps, so a lower cap fails seen scenes); -1: the longest "
            f"demonstration + {HOLD_MARGIN_STEPS} (past its demonstration the retrieval policy holds still)"
        },
    )
    detector_config: str = field(default="gmm_fused", metadata={"help": "att calibrate --config"})
    calibration_seed: int = field(default=0, metadata={"help": "att calibrate --seed"})
    ablate_seeds: int = field(default=3, metadata={"help": "att ablate --seeds"})
    ablate_fractions: tuple[float, ...] = field(
        default=(0.25, 0.5, 0.75),
        metadata={
            "help": "att ablate --fractions (of D; D is small here, the paper's 0.1%% would be 0 rows)"
        },
    )
    timeout_s: float = field(default=120.0, metadata={"help": "deadline of each policy / gateway call"})
    out: str = field(default="", metadata={"help": "output folder (default $ATT_CACHE_DIR/demo)"})

    def __post_init__(self) -> None:
        from clients.sim.libero_env import SUITES, VARIANTS

        self.suites = _csv(self.suites)
        self.unseen_suites = _csv(self.unseen_suites)
        self.variants = _csv(self.variants)
        self.ablate_fractions = tuple(float(f) for f in self.ablate_fractions)
        if not self.suites:
            raise ValueError("suites: at least one seen suite is required")
        for name in ("suites", "unseen_suites"):
            bad = [s for s in getattr(self, name) if s not in SUITES]
            if bad:
                raise ValueError(f"{name}: unknown suite(s) {bad}; expected some of {', '.join(SUITES)}")
        overlap = set(self.suites) & set(self.unseen_suites)
        if overlap:
            raise ValueError(
                f"unseen_suites: {sorted(overlap)} also seen; a suite is either demonstrated or not"
            )
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise ValueError(f"variants: {bad or 'none'}; expected some of {', '.join(VARIANTS)}")
        if self.unseen_tasks < 0:
            raise ValueError(f"unseen_tasks: must be >= 0, got {self.unseen_tasks}")
        for name in ("tasks_per_suite", "init_states", "seeds", "ablate_seeds"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"workers: must be >= 0, got {self.workers}")
        if self.image_size != 0 and not 16 <= self.image_size <= 512:
            raise ValueError(f"image_size: {self.image_size} outside [16, 512] (0: the backbone's)")
        if self.max_steps < -1:
            raise ValueError(f"max_steps: must be >= -1 (-1: auto, 0: suite limit), got {self.max_steps}")
        if not self.ablate_fractions or any(not 0.0 < f <= 1.0 for f in self.ablate_fractions):
            raise ValueError(f"ablate_fractions: each in (0, 1], got {self.ablate_fractions}")
        if self.timeout_s <= 0:
            raise ValueError(f"timeout_s: must be > 0, got {self.timeout_s}")

    @property
    def out_path(self) -> Path:
        return Path(self.out) if self.out else default_out()

    @property
    def task_ids(self) -> str:
        return ",".join(str(t) for t in range(self.tasks_per_suite))

    @property
    def collect_task_ids(self) -> str:
        return ",".join(str(t) for t in range(self.tasks_per_suite + self.unseen_tasks))

    @property
    def demo_init_states(self) -> str:
        """Every init state the simulation visits (att sim: seed s runs s*N .. s*N+N-1)."""
        return ",".join(str(i) for i in range(self.init_states * self.seeds))


# ---------------------------------------------------------------------------------------------------------------
# Stage bookkeeping


def config_key(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class StageResult:
    name: str
    status: str = "pending"  # pending | done | cached | failed | not run
    key: str = ""
    wall_s: float | None = None
    message: str = ""
    log: str = ""
    outputs: dict[str, str] = field(default_factory=dict)


class StageFailed(RuntimeError):
    """A stage could not produce its output; the message says why and where its log is."""


class Demo:
    """Runs the stages of one configuration into ``config.out_path``."""

    def __init__(self, config: DemoConfig, *, python: str = sys.executable) -> None:
        self.config = config
        self.out = config.out_path
        self.python = python
        self.results: dict[str, StageResult] = {name: StageResult(name) for name in STAGES}
        self.state: dict[str, Any] = {}
        self.checkpoint = ""
        self.image_size = 0
        self.max_steps = 0  # resolved cap passed to att sim (0: the suite limits)
        self._child: subprocess.Popen[bytes] | None = None
        self._stack: Any = None
        self.started = time.time()

    # paths ------------------------------------------------------------------------------------------------
    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    @property
    def state_path(self) -> Path:
        return self.path(STATE_FILE)

    def _load_state(self) -> None:
        try:
            self.state = json.loads(self.state_path.read_text())
        except (OSError, ValueError):
            self.state = {}

    def _save_state(self) -> None:
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=2, sort_keys=True) + "\n")
        tmp.replace(self.state_path)

    # running ------------------------------------------------------------------------------------------------
    def run(self) -> int:
        """All stages, then the index. 0 when every stage is done or cached."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.path("logs").mkdir(exist_ok=True)
        self._load_state()
        stages: list[tuple[str, Callable[[StageResult], None]]] = [
            ("checkpoint", self.stage_checkpoint),
            ("demos", self.stage_demos),
            ("collect", self.stage_collect),
            ("calibrate", self.stage_calibrate),
            ("sim", self.stage_sim),
            ("evaluate", self.stage_evaluate),
            ("ablate", self.stage_ablate),
        ]
        needs = {
            "demos": ["checkpoint"],
            "collect": ["demos"],
            "calibrate": ["collect"],
            "sim": ["calibrate"],
            "evaluate": ["calibrate"],
            "ablate": ["collect"],
        }
        interrupted = False
        try:
            for i, (name, fn) in enumerate(stages, 1):
                result = self.results[name]
                missing = [n for n in needs.get(name, []) if self.results[n].status not in ("done", "cached")]
                if missing:
                    result.status, result.message = "not run", f"needs {', '.join(missing)}"
                    continue
                _say(f"\n== att demo [{i}/{len(stages)}] {name}")
                t0 = time.perf_counter()
                try:
                    fn(result)
                except StageFailed as exc:
                    result.status, result.message = "failed", str(exc)
                    logger.error("stage %s failed: %s", name, exc)
                finally:
                    self._stop_stack()
                    if result.wall_s is None:
                        result.wall_s = time.perf_counter() - t0
                if result.status == "pending":
                    result.status = "done"
                if result.status in ("done", "cached"):
                    self.state[name] = {
                        "key": result.key,
                        "outputs": result.outputs,
                        "wall_s": result.wall_s,
                        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                    }
                else:
                    self.state.pop(name, None)
                self._save_state()
        except KeyboardInterrupt:
            interrupted = True
            for r in self.results.values():
                if r.status == "pending":
                    r.status, r.message = "not run", "interrupted (Ctrl-C / SIGTERM)"
            logger.error("interrupted; stopping")
        finally:
            self._kill_child()
            self._stop_stack()
        index = write_index(self)
        failed = [r.name for r in self.results.values() if r.status not in ("done", "cached")]
        _say(
            f"\natt demo: {'FAILED stages: ' + ', '.join(failed) if failed else 'all stages ok'}; "
            f"wall time {time.time() - self.started:.0f} s"
        )
        _say(f"att demo: index at {index} (and {index.with_suffix('.html')})", stream=sys.stdout)
        if interrupted:
            return 130
        return 1 if failed else 0

    def cached(self, result: StageResult, key: str, outputs: dict[str, str]) -> bool:
        """Whether the stage already ran with this key and its outputs still exist (then it is marked cached)."""
        result.key = key
        result.outputs = outputs
        prev = self.state.get(result.name)
        if prev and prev.get("key") == key and all(Path(p).exists() for p in outputs.values()):
            result.status = "cached"
            result.wall_s = 0.0
            result.message = f"cached (ran {prev.get('finished', '?')} in {prev.get('wall_s') or 0:.0f} s)"
            _say(f"   {result.message}")
            return True
        return False

    def command(self, result: StageResult, argv: list[str], log_name: str | None = None) -> None:
        """Runs a child process, its output both on the terminal (progress bars) and in logs/<stage>.log."""
        log_path = self.path("logs", f"{log_name or result.name}.log")
        result.log = str(log_path)
        env = dict(os.environ)
        env.setdefault("HF_HUB_OFFLINE", "1")
        env.setdefault("MUJOCO_GL", "egl")
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        env.setdefault("TOKENIZERS_PARALLELISM", "false")
        env["PYTHONUNBUFFERED"] = "1"
        with open(log_path, "ab") as log:
            log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n".encode())
            log.flush()
            # A process group of its own: on Ctrl-C / SIGTERM / failure the whole group (att sim and its env
            # worker processes) is stopped by _kill_child, not just its leader.
            self._child = subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
            assert self._child.stdout is not None
            while chunk := os.read(self._child.stdout.fileno(), 65536):
                log.write(chunk)
                log.flush()
                # The terminal may be gone (closed pipe): the log still gets everything.
                with contextlib.suppress(OSError, ValueError):
                    sys.stderr.buffer.write(chunk)
                    sys.stderr.flush()
            code = self._child.wait()
            self._child = None
        if code != 0:
            reason = _last_error(log_path)
            raise StageFailed(
                f"`{' '.join(argv[2:5])} ...` exited with code {code}{': ' + reason if reason else ''}; "
                f"log {log_path}"
            )

    def att(self, result: StageResult, *args: str, log_name: str | None = None) -> None:
        self.command(result, [self.python, "-m", "tools.cli", *args], log_name)

    def _kill_child(self) -> None:
        child, self._child = self._child, None
        if child is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.wait(timeout=15)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)  # what is left of the group (e.g. pool workers)
        child.wait()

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
        _say(text)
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
            _say("   stack stopped")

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

    # stages ------------------------------------------------------------------------------------------------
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
        _say(f"   {result.message}")

    def _key(self, name: str, payload: Any) -> str:
        upstream = {
            "checkpoint": [],
            "demos": ["checkpoint"],
            "collect": ["demos"],
            "calibrate": ["collect"],
            "sim": ["calibrate"],
            "evaluate": ["calibrate"],
            "ablate": ["collect"],
        }[name]
        return config_key([RECIPE_VERSION, name, payload, [self.results[u].key for u in upstream]])

    def stage_demos(self, result: StageResult) -> None:
        c = self.config
        root = self.path("demos")
        key = self._key("demos", [c.suites, c.task_ids, c.demo_init_states, self.image_size])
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
        key = self._key(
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
        collection = ((_read_json(report / "report.json") or {}).get("run") or {}).get("collection") or {}
        result.message = (
            f"{collection.get('rows', '?')} rollouts in D; errored (left out): "
            f"{collection.get('skipped_errored', '?')}"
        )

    def stage_calibrate(self, result: StageResult) -> None:
        c = self.config
        bundle = self.path("bundle")
        key = self._key("calibrate", [c.detector_config, c.calibration_seed])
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
            _say(f"   `att stack up` now serves this bundle ({bundle})")

    def stage_sim(self, result: StageResult) -> None:
        c = self.config
        report = self.path("sim")
        # The episode cache of att sim stays valid while policy, bundle and rendering are unchanged; the plan
        # (variants, seeds, ...) may grow, and att sim runs only what its cache lacks.
        cache_key = self._key("sim", [self.image_size, self.max_steps, SIM_RECIPE_VERSION])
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
        sim = _read_json(report / "report.json")
        if not sim:
            raise StageFailed(f"att sim wrote no report in {report}; log {result.log}")
        totals = sim.get("totals") or {}
        result.message = f"episodes {totals.get('episodes')}, errored {totals.get('errored')}"

    def stage_evaluate(self, result: StageResult) -> None:
        report = self.path("evaluate")
        key = self._key("evaluate", [])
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
        key = self._key("ablate", [c.ablate_seeds, c.ablate_fractions])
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


def _say(text: str, stream: Any = None) -> None:
    """A line for the terminal; a closed terminal (broken pipe) must not stop the cleanup."""
    with contextlib.suppress(OSError, ValueError):
        print(text, file=stream or sys.stderr, flush=True)


def _last_error(log_path: Path) -> str:
    """The last ERROR line (or traceback's last line) a child logged, for the index."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").replace("\r", "\n").splitlines()]
    except OSError:
        return ""
    for ln in reversed(lines):
        if " ERROR " in ln:
            return ln.split(" ERROR ", 1)[1].split(": ", 1)[-1][:300]
        if ln.split(":", 1)[0].endswith(("Error", "Exception", "error")):
            return ln[:300]
    return ""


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


# ---------------------------------------------------------------------------------------------------------------
# Figures for the index (read from the stages' own outputs; nothing here is computed twice or filled in)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def expert_summary(root: Path) -> list[dict[str, Any]]:
    """Per suite: demonstrations recorded / attempted (init states of supported tasks), unsupported tasks."""
    meta = _read_json(root / "meta" / "att_demonstrations.json")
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


def routing_rows(report: Any) -> list[dict[str, Any]]:
    """Per suite and variant, from att sim's report.json: SR without / with routing, PF, unnecessary abstentions."""
    out = []
    for row in (report or {}).get("rows", []):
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
            }
        )
    return out


def _f(value: Any, digits: int = 1) -> str:
    if value is None or value == "":
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _sr(mean: Any, std: Any) -> str:
    return "–" if mean is None else f"{mean:.1f} ± {_f(std)}"


# ---------------------------------------------------------------------------------------------------------------
# The index page: one list of blocks rendered as markdown and as HTML


# ("h1" | "h2", text) | ("p", text) | ("pre", text) | ("table", (header, rows)) | ("img", (alt, path))
Block = tuple[str, Any]


def index_blocks(demo: Demo) -> list[Block]:
    c, out = demo.config, demo.out
    rel = lambda p: os.path.relpath(p, out)  # noqa: E731
    failed = [r for r in demo.results.values() if r.status not in ("done", "cached")]
    wall = time.time() - demo.started
    blocks: list[Block] = [("h1", "att demo: Act, Think or Abstain on LIBERO / LIBERO-PRO")]
    blocks.append(
        (
            "p",
            f"**Status: {'FAILED (' + ', '.join(r.name for r in failed) + ')' if failed else 'complete'}**"
            f" · finished {time.strftime('%Y-%m-%d %H:%M:%S')} · wall time {wall:.0f} s "
            f"({wall / 60:.1f} min) on {os.cpu_count()} CPU cores.",
        )
    )
    blocks.append(("pre", "att demo " + " ".join(_argv_of(c))))
    blocks.append(
        (
            "p",
            f"Backbone: offline tiny SmolVLA with random weights (`{demo.checkpoint or '?'}`), camera "
            f"images {demo.image_size}x{demo.image_size}. Policy: the retrieval backend (nearest "
            "scripted demonstration by the backbone's fused first-frame embedding, replayed open loop). "
            f"Seen suites: {', '.join(c.suites)}, tasks 0..{c.tasks_per_suite - 1} demonstrated and "
            f"evaluated, tasks {c.tasks_per_suite}..{c.tasks_per_suite + c.unseen_tasks - 1} in D without "
            f"demonstrations; unseen suites in D: {', '.join(c.unseen_suites) or 'none'}; {c.init_states} episode(s) per task and seed, {c.seeds} seed(s); episodes capped at "
            f"{demo.max_steps or 'the suite limits of'} steps"
            + (
                " (the longest demonstration + "
                f"{HOLD_MARGIN_STEPS}: past its demonstration the retrieval policy holds still)."
                if c.max_steps == -1 and demo.max_steps
                else "."
            ),
        )
    )
    rows = []
    for r in demo.results.values():
        links = ", ".join(
            f"[{k}]({rel(v)})" for k, v in r.outputs.items() if Path(v).exists() and k != "checkpoint"
        )
        log = f"[log]({rel(r.log)})" if r.log and Path(r.log).exists() else ""
        rows.append([r.name, r.status, _f(r.wall_s, 0), r.message.replace("|", "/"), links, log])
    blocks += [
        ("h2", "Stages and timings"),
        ("table", (["stage", "status", "wall (s)", "note", "outputs", "log"], rows)),
    ]

    experts = expert_summary(demo.path("demos"))
    blocks.append(("h2", "Scripted expert (demonstrations)"))
    if experts:
        blocks.append(
            (
                "table",
                (
                    ["suite", "recorded", "expert failed", "unsupported tasks", "expert success (%)"],
                    [
                        [e["suite"], e["recorded"], e["failed"], e["unsupported"], _f(e["success_pct"])]
                        for e in experts
                    ],
                ),
            )
        )
        blocks.append(
            (
                "p",
                "Success judged by LIBERO's own predicate, on the initial states the simulation visits "
                f"({c.demo_init_states}); a demonstration is kept only if its rendered replay succeeds "
                "too. Details: [att_demonstrations.json](demos/meta/att_demonstrations.json).",
            )
        )
    else:
        blocks.append(("p", "No demonstrations (stage did not complete)."))

    blocks.append(("h2", "Rollout dataset D"))
    ds = dataset_summary(demo.path("D.npz"))
    if ds:
        blocks.append(
            (
                "p",
                f"[D.npz](D.npz): {ds['rows']} rollouts, {ds['successes']} successful; "
                f"z_vis {ds['dims'][0]}-d, z_text {ds['dims'][1]}-d. LIBERO-PRO is not in D. "
                "Collection report: [collect/report.md](collect/report.md).",
            )
        )
        blocks.append(
            (
                "table",
                (
                    ["suite/variant", "successes", "rollouts"],
                    [[k, v[0], v[1]] for k, v in sorted(ds["groups"].items())],
                ),
            )
        )
    else:
        blocks.append(("p", "No D.npz (stage did not complete)."))

    blocks.append(("h2", "Calibration bundle"))
    manifest = _read_json(demo.path("bundle", "manifest.json"))
    if manifest:
        metrics = manifest.get("metrics", {})
        blocks.append(
            (
                "p",
                f"[manifest.json](bundle/manifest.json): bundle `{manifest.get('bundle_id', '?')}`, "
                f"config `{manifest.get('config', '?')}`, splits {json.dumps(manifest.get('splits'))}.",
            )
        )
        if metrics:
            blocks.append(("pre", json.dumps(metrics, indent=1)))
    else:
        blocks.append(("p", "No bundle (stage did not complete)."))

    blocks.append(("h2", "Simulation: retrieval policy with and without routing"))
    sim = _read_json(demo.path("sim", "report.json"))
    if sim:
        table = [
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
        blocks.append(
            (
                "table",
                (
                    [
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
                    ],
                    table,
                ),
            )
        )
        blocks.append(
            (
                "p",
                f"Totals: `{json.dumps(sim.get('totals'), sort_keys=True)}`. SR mean ± std over seeds; "
                "prevented failures = final abstentions on episodes whose baseline failed; unnecessary "
                "abstentions = abstentions on episodes whose baseline succeeded. The base baseline "
                "episodes are the collected rollouts of D (the same deterministic episodes). Full "
                "Table III layout: [sim/report.md](sim/report.md) ([json](sim/report.json), "
                "[csv](sim/report.csv)).",
            )
        )
    else:
        blocks.append(("p", "No simulation report (stage did not complete)."))

    blocks.append(("h2", "Detector metrics (att evaluate, validation episodes of D)"))
    ev = _read_json(demo.path("evaluate", "report.json"))
    if ev:
        blocks.append(
            ("pre", json.dumps({k: ev.get(k) for k in ("scope", "three_class", "binary")}, indent=1))
        )
    else:
        blocks.append(("p", "No evaluation (stage did not complete)."))

    blocks.append(("h2", "Component analysis, data scaling, fused scores (att ablate on D)"))
    ca = _read_json(demo.path("ablate", "component_analysis.json"))
    if ca and isinstance(ca.get("configs"), dict):
        metrics = ("precision", "recall", "macro_f1", "balanced_accuracy", "roc_auc")
        table = []
        for name, vals in ca["configs"].items():
            table.append([name] + [_pm(vals.get(m)) for m in metrics])
        blocks.append(("table", (["config", *metrics], table)))
        blocks.append(
            (
                "p",
                "Mean ± std over seeds on the validation split (in %, as the detector reports them). "
                "[component_analysis.md](ablate/component_analysis.md), "
                "[data_scaling.json](ablate/data_scaling.json).",
            )
        )
        for name in ("data_scaling.png", "fused_scores_kde.png"):
            if demo.path("ablate", name).is_file():
                blocks.append(("img", (name, f"ablate/{name}")))
    else:
        blocks.append(("p", "No component analysis (stage did not complete)."))
    blocks.append(("h2", "Caveats"))
    blocks.append(
        (
            "p",
            "Random-weight tiny backbone and a retrieval policy, not a pretrained VLA: the figures measure "
            "the loop (collection, calibration, routing, reporting) on this machine, not the paper's "
            "models. D is small; its base scenes are the evaluation's base scenes, and the detector "
            "never saw a LIBERO-PRO scene.",
        )
    )
    return blocks


def _pm(value: Any) -> str:
    if not isinstance(value, dict) or value.get("mean") is None:
        return "–"
    return f"{value['mean']:.2f} ± {_f(value.get('std'), 2)}"


def _argv_of(c: DemoConfig) -> list[str]:
    out = []
    for f in dataclasses.fields(c):
        value = getattr(c, f.name)
        text = (
            ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
            if isinstance(value, tuple)
            else str(value)
        )
        if f.name == "out":
            text = str(c.out_path)
        out += [f"--{f.name.replace('_', '-')}", text or "''"]
    return out


def to_markdown(blocks: Sequence[Block]) -> str:
    lines: list[str] = []
    for kind, value in blocks:
        if kind in ("h1", "h2"):
            lines += [("# " if kind == "h1" else "## ") + value, ""]
        elif kind == "p":
            lines += [value, ""]
        elif kind == "pre":
            lines += ["```", value, "```", ""]
        elif kind == "img":
            lines += [f"![{value[0]}]({value[1]})", ""]
        elif kind == "table":
            header, rows = value
            lines.append("| " + " | ".join(header) + " |")
            lines.append("|" + "---|" * len(header))
            lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
            lines.append("")
    return "\n".join(lines)


def _inline_html(text: str) -> str:
    """Markdown links, **bold** and `code` of the index's own paragraphs, escaped."""
    import re

    out = html.escape(str(text), quote=False)
    out = re.sub(r"\[([^\]]+)\]\(([^)]+)\)", lambda m: f'<a href="{html.escape(m[2])}">{m[1]}</a>', out)
    out = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", out)
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", out)


def to_html(blocks: Sequence[Block]) -> str:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>att demo</title><style>"
        "body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
        "text-align:left}pre{background:#f4f4f4;padding:.6em;overflow-x:auto}img{max-width:100%}"
        "</style></head><body>"
    ]
    for kind, value in blocks:
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{_inline_html(value)}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{_inline_html(value)}</p>")
        elif kind == "pre":
            parts.append(f"<pre>{html.escape(value)}</pre>")
        elif kind == "img":
            parts.append(f"<p><img alt='{html.escape(value[0])}' src='{html.escape(value[1])}'></p>")
        elif kind == "table":
            header, rows = value
            parts.append("<table><tr>" + "".join(f"<th>{_inline_html(h)}</th>" for h in header) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in row) + "</tr>" for row in rows]
            parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_index(demo: Demo) -> Path:
    blocks = index_blocks(demo)
    index = demo.path("index.md")
    index.write_text(to_markdown(blocks), encoding="utf-8")
    index.with_suffix(".html").write_text(to_html(blocks), encoding="utf-8")
    summary = {
        "status": "failed"
        if any(r.status not in ("done", "cached") for r in demo.results.values())
        else "ok",
        "wall_s": time.time() - demo.started,
        "config": dataclasses.asdict(demo.config),
        "stages": {r.name: dataclasses.asdict(r) for r in demo.results.values()},
        "expert": expert_summary(demo.path("demos")),
        "dataset": dataset_summary(demo.path("D.npz")),
        "routing": routing_rows(_read_json(demo.path("sim", "report.json"))),
    }
    demo.path("summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return index


# ---------------------------------------------------------------------------------------------------------------
# CLI


def _arg_type(f: dataclasses.Field[Any]) -> Callable[[str], Any]:
    default = f.default
    if isinstance(default, tuple):
        inner = float if default and isinstance(default[0], float) else str
        return lambda text: tuple(inner(v) for v in _csv(text))
    if isinstance(default, bool):
        return lambda text: text.strip().lower() in ("1", "true", "yes", "on")
    return type(default)


def register(subparsers: Any) -> None:
    """Adds `att demo`."""
    p = subparsers.add_parser(
        "demo",
        help="the whole loop on this machine: demonstrations, rollouts, calibration, report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    for f in dataclasses.fields(DemoConfig):
        default = f.default
        shown = (
            ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default)
            if isinstance(default, tuple)
            else default
        )
        p.add_argument(
            f"--{f.name.replace('_', '-')}",
            dest=f.name,
            type=_arg_type(f),
            default=argparse.SUPPRESS,
            help=f"{f.metadata['help']} (default: {shown if shown != '' else 'see help'})",
        )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(DemoConfig) if hasattr(args, f.name)}
    try:
        config = DemoConfig(**values)
    except ValueError as exc:
        print(f"att demo: {exc}", file=sys.stderr)
        return 2
    # SIGTERM behaves like Ctrl-C: stages stop, the stack goes down, the index says so.
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return Demo(config).run()
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def cli(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.demo")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["demo", *(argv if argv is not None else sys.argv[1:])])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(cli())
