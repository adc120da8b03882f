"""`att robot`: drive an SO-ARM 101 follower through the gateway.

    att robot --port /dev/ttyACM0 --robot-id my_follower --cameras front=0 wrist=2 \\
        --instruction "put the red cube in the bowl" --episodes 3 --gateway 127.0.0.1:50051

The paper's Table IV protocol: run each task in both modes and tag its regime, then report::

    att robot ... --mode baseline --policy 127.0.0.1:50055 --regime partial --store runs/arm
    att robot ... --mode routed --regime partial --store runs/arm
    att robot report runs/arm          # runs/arm/report.md, report.json
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from lerobot.robots.robot import Robot

from att_wire.client import GatewayClient, PolicyClient
from att_wire.frames import FrameEncoding
from att_wire.options import ConfigError, add_dataclass_arguments, dataclass_from_args, deprecated
from clients.connection import SECURITY_GROUP, Connection
from clients.robot.config import ControlLoopConfig, So101HardwareConfig, make_so101_robot
from clients.robot.metrics import PipelineMetrics
from clients.robot.report import MODES, REGIMES, RobotEpisode, RobotEpisodeStore, write_report
from clients.robot.runner import (
    FAILED_STATUSES,
    BaselineSession,
    EpisodeResult,
    IncompatiblePolicyError,
    RobotNotReadyError,
    RobotRunner,
    stop_on_sigint,
)

logger = logging.getLogger(__name__)


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"expected HxW, e.g. 256x256, got {text!r}") from None
    return h, w


@dataclass
class RobotClientConfig:
    """Everything `att robot` needs (its fields, the arm's and the loop's are the command's options)."""

    hardware: So101HardwareConfig = field(
        metadata={"help": "the arm, its calibration and cameras", "flatten": True}
    )
    # not for argparse to require: `att robot report` runs no episode
    instruction: str = field(
        metadata={"help": "the task, in words, as the policy was trained on", "required": False}
    )
    loop: ControlLoopConfig = field(
        default_factory=ControlLoopConfig, metadata={"help": "rate and safety", "flatten": True}
    )
    episodes: int = field(default=1, metadata={"help": "episodes to run with this instruction"})
    gateway: str = field(
        default="127.0.0.1:50051", metadata={"help": "HOST:PORT of the gateway", "metavar": "HOST:PORT"}
    )
    start_timeout_s: float = field(
        default=120.0, metadata={"help": "deadline of StartEpisode (embedding, routing and a possible Think)"}
    )
    step_timeout_s: float = field(
        default=5.0, metadata={"help": "deadline of each Step; a missed deadline ends the episode, holding"}
    )
    image_size: tuple[int, int] | None = field(
        default=None,
        metadata={
            "help": "HxW to resize camera frames to before sending",
            "parse": _image_size,
            "format": lambda size: f"{size[0]}x{size[1]}",
            "metavar": "HxW",
            "default_text": "the size the gateway asks for",
        },
    )
    frames: FrameEncoding = field(
        default_factory=FrameEncoding, metadata={"help": "how camera frames travel", "flatten": True}
    )
    tags: dict[str, str] = field(
        default_factory=dict,
        metadata={
            "help": "an extra episode tag, repeatable",
            "flag": "tag",
            "append": True,
            "metavar": "KEY=VALUE",
            "default_text": None,
        },
    )
    # The Table IV protocol (clients/robot/report.py).
    mode: str = field(
        default="routed",
        metadata={
            "help": "routed: through the gateway; baseline: the policy service alone (--policy)",
            "choices": MODES,
        },
    )
    regime: str = field(
        default="id",
        metadata={
            "help": "id | partial (unseen distractors) | full (unseen objects, ambiguous instructions)",
            "choices": REGIMES,
        },
    )
    policy: str = field(
        default="127.0.0.1:50055",
        metadata={"help": "HOST:PORT of the policy service (--mode baseline)", "metavar": "HOST:PORT"},
    )
    store: Path | None = field(
        default=None,
        metadata={
            "help": "append each episode (both modes, timings) to DIR/episodes.jsonl for `att robot report`",
            "metavar": "DIR",
            "default_text": None,
        },
    )
    connection: Connection = field(
        default_factory=Connection,
        metadata={
            "help": "TLS files and token for the gateway or the policy service (never printed)",
            "flatten": True,
            "group": SECURITY_GROUP,
        },
    )
    metrics_port: int | None = field(
        default=None,
        metadata={
            "help": "serve the pipelining metrics (queue length at each request, ticks without an action, "
            "chunk age on arrival) for Prometheus on 127.0.0.1:PORT",
            "default_text": "none",
        },
    )

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.regime not in REGIMES:
            raise ValueError(f"regime must be one of {', '.join(REGIMES)}, got {self.regime!r}")
        if self.mode == "baseline" and ":" not in self.policy:
            raise ValueError(f"policy must be HOST:PORT, got {self.policy!r}")
        if self.mode == "baseline" and self.loop.rtc:
            raise ValueError(
                "rtc: needs the gateway (--mode routed): it keeps the chunks handed out that RTC is conditioned on"
            )
        if not self.instruction.strip():
            raise ValueError("instruction must not be empty")
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        if ":" not in self.gateway:
            raise ValueError(f"gateway must be HOST:PORT, got {self.gateway!r}")
        if not (self.start_timeout_s > 0 and self.step_timeout_s > 0):
            raise ValueError("start_timeout_s and step_timeout_s must be positive")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) <= 0):
            raise ValueError(f"image_size must be (height, width) > 0, got {self.image_size}")


class DeadlineGateway:
    """One GatewayClient per deadline: a generous one for StartEpisode / EndEpisode, a tight one for Step."""

    def __init__(
        self,
        target: str,
        start_timeout_s: float,
        step_timeout_s: float,
        encoding: FrameEncoding | None = None,
        connection: Connection | None = None,
    ) -> None:
        security = (connection or Connection()).security
        self._start = GatewayClient(target, timeout_s=start_timeout_s, encoding=encoding, **security)
        self._step = GatewayClient(target, timeout_s=step_timeout_s, encoding=encoding, **security)

    def backbone_info(self) -> dict[str, Any]:
        return self._start.backbone_info()

    def start_episode(self, observation: dict, tags: dict[str, str] | None = None) -> Any:
        return self._start.start_episode(observation, tags=tags)

    def step(self, episode_id: str, observation: dict) -> np.ndarray:
        return self._step.step(episode_id, observation)

    def step_at(self, episode_id: str, observation: dict, timestep: int, **rtc: Any) -> Any:
        return self._step.step_at(episode_id, observation, timestep, **rtc)

    def end_episode(self, episode_id: str, success: bool) -> Any:
        return self._start.end_episode(episode_id, success)

    def close(self) -> None:
        self._start.close()
        self._step.close()


def _serve_metrics(config: RobotClientConfig, say: Callable[[str], None]) -> PipelineMetrics | None:
    if config.metrics_port is None:
        return None
    metrics = PipelineMetrics()
    port = metrics.serve(config.metrics_port)
    say(f"Pipelining metrics on http://127.0.0.1:{port}/metrics")
    return metrics


@dataclass(frozen=True)
class RobotReportOptions:
    """`att robot report STORE`: the episode store, and where its report goes."""

    store_dir: Path = field(
        metadata={"help": "the directory given to --store", "positional": True, "metavar": "STORE"}
    )
    out: Path | None = field(default=None, metadata={"help": "output directory", "default_text": "STORE"})


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "robot",
        help="drive an SO-ARM 101 through the gateway",
        description="Run routed episodes on an SO-ARM 101 follower (lerobot, Feetech bus, OpenCV cameras).",
    )
    add_dataclass_arguments(p, RobotClientConfig)
    p.set_defaults(func=main)
    sub = p.add_subparsers(dest="robot_command", metavar="report")
    report = sub.add_parser(
        "report",
        help="write the Table IV report of an episode store (report.md, report.json)",
        description="Success rate, decisions, inference time and TTFA per regime and mode, from the episodes "
        "`att robot --store STORE` recorded.",
    )
    add_dataclass_arguments(report, RobotReportOptions)
    report.set_defaults(func=report_main)


def report_main(args: argparse.Namespace) -> int:
    options = dataclass_from_args(RobotReportOptions, args)
    try:
        paths = write_report(RobotEpisodeStore(options.store_dir), options.out)
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    print(paths["markdown"].read_text(encoding="utf-8"))
    print(f"wrote {paths['markdown']} and {paths['json']}")
    return 0


def baseline_session(config: RobotClientConfig) -> BaselineSession:
    """The policy service alone, with the StartEpisode and the Step deadlines (its calls need a service token)."""
    security = config.connection.security
    return BaselineSession(
        PolicyClient(config.policy, timeout_s=config.start_timeout_s, encoding=config.frames, **security),
        PolicyClient(config.policy, timeout_s=config.step_timeout_s, encoding=config.frames, **security),
    )


def episode_writer(config: RobotClientConfig, robot: Robot) -> Callable[[EpisodeResult], None] | None:
    """What appends each finished episode to the store (None without --store)."""
    if config.store is None:
        return None
    store = RobotEpisodeStore(config.store)
    tags = {"robot": robot.name, "robot_id": str(robot.id), **config.tags}

    def write(result: EpisodeResult) -> None:
        store.append(
            RobotEpisode(
                mode=config.mode,
                regime=config.regime,
                task=config.instruction,
                trial=result.index + 1,
                status=result.status,
                decision=result.decision,
                initial_decision=result.initial_decision,
                success=result.success,
                steps=result.steps,
                ttfa_s=result.ttfa_s,
                inference_s=result.inference_s,
                model_s=result.model_s,
                episode_id=result.episode_id,
                tags=tags,
            )
        )

    return write


def config_from_args(args: argparse.Namespace) -> RobotClientConfig:
    """The configuration the options ask for; ValueError naming what is wrong or missing."""
    given = vars(args)
    if "jpeg_quality" in given and "encoding" not in given:
        # `att robot --jpeg-quality N` alone used to send JPEG: it still does, for one release.
        deprecated(f"--jpeg-quality {given['jpeg_quality']} alone", "--image-encoding jpeg --jpeg-quality N")
        args.encoding = "jpeg"
    return dataclass_from_args(RobotClientConfig, args)


def _summary(results: list[EpisodeResult]) -> str:
    lines = ["episode  status           decision  steps  clamped  outcome"]
    for r in results:
        outcome = {True: "success", False: "failure", None: "-"}[r.success]
        lines.append(
            f"{r.index + 1:7d}  {r.status:15s}  {r.decision or '-':8s}  {r.steps:5d}  {r.clamped_steps:7d}  "
            f"{outcome}{'' if r.recorded or r.success is None else ' (not recorded)'}"
        )
    return "\n".join(lines)


def run(
    config: RobotClientConfig,
    *,
    robot_factory: Callable[[So101HardwareConfig], Robot] = make_so101_robot,
    gateway_factory: Callable[[RobotClientConfig], Any] | None = None,
    ask: Callable[[str], str] = input,
    say: Callable[[str], None] = print,
) -> int:
    """Connects, runs the episodes, disconnects. 0: all went as routed; 1: an episode failed; 2: not ready."""
    if gateway_factory is None and config.mode == "baseline":
        gateway_factory = baseline_session
    gateway = (
        gateway_factory(config)
        if gateway_factory is not None
        else DeadlineGateway(
            config.gateway,
            config.start_timeout_s,
            config.step_timeout_s,
            config.frames,
            config.connection,
        )
    )
    robot = robot_factory(config.hardware)
    tags = {"client": "att-robot", "robot": robot.name, "robot_id": str(robot.id), **config.tags}
    tags |= {"mode": config.mode, "regime": config.regime}  # the gateway's store keeps them with the episode
    try:
        runner = RobotRunner(
            robot,
            gateway,
            config.loop,
            tags=tags,
            image_size=config.image_size,
            ask=ask,
            say=say,
            on_result=episode_writer(config, robot),
            metrics=_serve_metrics(config, say),
        )
        try:
            runner.check_compatible()  # before connecting: a mismatched policy never gets the arm
            say(f"Connecting {robot} on {config.hardware.port} ...")
            robot.connect(calibrate=config.hardware.run_lerobot_calibration)
            runner.check_ready()
        except (RobotNotReadyError, IncompatiblePolicyError) as exc:
            say(f"Refusing to run: {exc}")
            return 2
        except ConnectionError as exc:  # lerobot: port missing / busy, camera not found
            say(f"Could not connect the robot: {str(exc).strip()}")
            return 2
        mode = "DRY RUN (nothing will move)" if config.loop.dry_run else "LIVE"
        say(
            f"{mode}, {config.mode} run, regime {config.regime}: '{config.instruction}' x{config.episodes} via "
            f"{config.policy if config.mode == 'baseline' else config.gateway} ({config.connection.describe()}), "
            f"{config.loop.fps:g} Hz, "
            f"at most {config.loop.max_steps} steps, joint step limit {config.loop.max_joint_step_deg:g} deg. "
            "Ctrl-C stops safely."
        )
        in_main = threading.current_thread() is threading.main_thread()
        if in_main:
            with stop_on_sigint(runner):
                results = runner.run(config.instruction, config.episodes)
        else:
            results = runner.run(config.instruction, config.episodes)
        say(_summary(results))
        return 1 if any(r.status in FAILED_STATUSES for r in results) else 0
    except KeyboardInterrupt:
        say("Interrupted.")
        return 130
    except grpc.RpcError as exc:  # GetBackboneInfo on an unreachable gateway
        say(f"Gateway error: {exc.code().name}: {exc.details()}")
        return 1
    finally:
        if robot.is_connected:
            robot.disconnect()
        close = getattr(gateway, "close", None)
        if close is not None:
            close()


def main(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
    except ConfigError as exc:
        logger.error("att robot: %s (or `att robot report STORE`)", exc)
        return 2
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    return run(config)
