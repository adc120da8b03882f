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
import dataclasses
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
from clients.connection import Connection, add_connection_arguments, connection_from_args
from clients.robot.config import CameraSpec, ControlLoopConfig, So101HardwareConfig, make_so101_robot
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


@dataclass
class RobotClientConfig:
    """Everything `att robot` needs."""

    hardware: So101HardwareConfig = field(metadata={"help": "the arm, its calibration and cameras"})
    instruction: str = field(metadata={"help": "the task, in words, as the policy was trained on"})
    loop: ControlLoopConfig = field(default_factory=ControlLoopConfig, metadata={"help": "rate and safety"})
    episodes: int = field(default=1, metadata={"help": "episodes to run with this instruction"})
    gateway: str = field(default="127.0.0.1:50051", metadata={"help": "HOST:PORT of the gateway"})
    start_timeout_s: float = field(
        default=120.0, metadata={"help": "deadline of StartEpisode (embedding, routing and a possible Think)"}
    )
    step_timeout_s: float = field(
        default=5.0, metadata={"help": "deadline of each Step; a missed deadline ends the episode, holding"}
    )
    image_size: tuple[int, int] | None = field(
        default=None,
        metadata={
            "help": "HxW to resize camera frames to before sending; default: the size the gateway asks for"
        },
    )
    jpeg_quality: int | None = field(
        default=None, metadata={"help": "send frames as JPEG of this quality (1-100); default: raw pixels"}
    )
    tags: dict[str, str] = field(default_factory=dict, metadata={"help": "extra episode tags (key=value)"})
    # The Table IV protocol (clients/robot/report.py).
    mode: str = field(
        default="routed",
        metadata={"help": "routed: through the gateway; baseline: the policy service alone (--policy)"},
    )
    regime: str = field(
        default="id",
        metadata={
            "help": "id | partial (unseen distractors) | full (unseen objects, ambiguous instructions)"
        },
    )
    policy: str = field(
        default="127.0.0.1:50055", metadata={"help": "HOST:PORT of the policy service (--mode baseline)"}
    )
    store: Path | None = field(
        default=None,
        metadata={
            "help": "append each episode (both modes, timings) to DIR/episodes.jsonl for `att robot report`"
        },
    )
    connection: Connection = field(
        default_factory=Connection,
        metadata={"help": "TLS files and token for the gateway or the policy service (never printed)"},
    )
    metrics_port: int | None = field(
        default=None,
        metadata={
            "help": "serve the pipelining metrics (queue length at each request, ticks without an action, "
            "chunk age on arrival) for Prometheus on 127.0.0.1:PORT; unset = none"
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
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) <= 0):
            raise ValueError(f"image_size must be (height, width) > 0, got {self.image_size}")


class DeadlineGateway:
    """One GatewayClient per deadline: a generous one for StartEpisode / EndEpisode, a tight one for Step."""

    def __init__(
        self,
        target: str,
        start_timeout_s: float,
        step_timeout_s: float,
        jpeg_quality: int | None = None,
        connection: Connection | None = None,
    ) -> None:
        security = (connection or Connection()).security
        self._start = GatewayClient(target, timeout_s=start_timeout_s, jpeg_quality=jpeg_quality, **security)
        self._step = GatewayClient(target, timeout_s=step_timeout_s, jpeg_quality=jpeg_quality, **security)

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


def _help(cls: type, name: str) -> str:
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    default = f.default if f.default is not dataclasses.MISSING else None
    text = f.metadata.get("help", "")
    return f"{text} (default: {default})" if default not in (None, False, ()) else text


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image-size: expected HxW, e.g. 256x256, got {text!r}") from None
    return h, w


def _tag(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--tag: expected key=value, got {text!r}")
    return key, value


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "robot",
        help="drive an SO-ARM 101 through the gateway",
        description="Run routed episodes on an SO-ARM 101 follower (lerobot, Feetech bus, OpenCV cameras).",
    )
    hw, loop, top = So101HardwareConfig, ControlLoopConfig, RobotClientConfig
    # Required unless the command is `att robot report` (checked in main).
    p.add_argument("--port", default=None, help=_help(hw, "port"))
    p.add_argument("--robot-id", default=None, help=_help(hw, "robot_id"))
    p.add_argument("--calibration", type=Path, default=None, help=_help(hw, "calibration"))
    p.add_argument(
        "--cameras",
        nargs="+",
        default=[],
        metavar="NAME=INDEX[:WxH][@FPS]",
        help="OpenCV cameras, e.g. front=0 wrist=/dev/video2:640x480@30; names must match the policy's",
    )
    p.add_argument("--instruction", default=None, help=_help(top, "instruction"))
    p.add_argument("--episodes", type=int, default=1, help=_help(top, "episodes"))
    p.add_argument("--gateway", default="127.0.0.1:50051", metavar="HOST:PORT", help=_help(top, "gateway"))
    p.add_argument("--fps", type=float, default=loop.fps, help=_help(loop, "fps"))
    p.add_argument(
        "--max-steps", type=int, default=ControlLoopConfig.max_steps, help=_help(loop, "max_steps")
    )
    p.add_argument(
        "--max-joint-step-deg",
        type=float,
        default=ControlLoopConfig.max_joint_step_deg,
        help=_help(loop, "max_joint_step_deg"),
    )
    p.add_argument("--chunk-steps", type=int, default=None, help=_help(loop, "chunk_steps"))
    p.add_argument("--dry-run", action="store_true", help=_help(loop, "dry_run"))
    p.add_argument("--pipelined", action="store_true", help=_help(loop, "pipelined"))
    p.add_argument("--rtc", action="store_true", help=_help(loop, "rtc"))
    p.add_argument(
        "--chunk-threshold", type=float, default=loop.chunk_threshold, help=_help(loop, "chunk_threshold")
    )
    p.add_argument(
        "--aggregate",
        choices=("latest", "average", "weighted"),
        default="latest",
        help=_help(loop, "aggregate"),
    )
    p.add_argument("--metrics-port", type=int, default=None, help=_help(top, "metrics_port"))
    p.add_argument(
        "--disable-torque-on-stop", action="store_true", help=_help(loop, "disable_torque_on_stop")
    )
    p.add_argument(
        "--keep-torque-on-exit",
        action="store_true",
        help="leave the motors holding with torque on when the program ends (default: torque off, as lerobot)",
    )
    p.add_argument("--calibrate", action="store_true", help=_help(hw, "run_lerobot_calibration"))
    p.add_argument("--no-confirm", action="store_true", help="start each episode without waiting for ENTER")
    p.add_argument(
        "--start-timeout-s", type=float, default=top.start_timeout_s, help=_help(top, "start_timeout_s")
    )
    p.add_argument(
        "--step-timeout-s", type=float, default=top.step_timeout_s, help=_help(top, "step_timeout_s")
    )
    p.add_argument(
        "--image-size", type=_image_size, default=None, metavar="HxW", help=_help(top, "image_size")
    )
    p.add_argument("--jpeg-quality", type=int, default=None, help=_help(top, "jpeg_quality"))
    p.add_argument(
        "--tag", type=_tag, action="append", default=[], metavar="KEY=VALUE", help=_help(top, "tags")
    )
    _add_protocol_arguments(p)
    add_connection_arguments(p)
    p.set_defaults(func=main)


def _add_protocol_arguments(p: argparse.ArgumentParser) -> None:
    """Table IV: --mode, --regime, --policy, --store and `att robot report STORE`."""
    top = RobotClientConfig
    p.add_argument("--mode", choices=MODES, default=top.mode, help=_help(top, "mode"))
    p.add_argument("--regime", choices=REGIMES, default=top.regime, help=_help(top, "regime"))
    p.add_argument("--policy", default=top.policy, metavar="HOST:PORT", help=_help(top, "policy"))
    p.add_argument("--store", type=Path, default=None, metavar="DIR", help=_help(top, "store"))
    sub = p.add_subparsers(dest="robot_command", metavar="report")
    report = sub.add_parser(
        "report",
        help="write the Table IV report of an episode store (report.md, report.json)",
        description="Success rate, decisions, inference time and TTFA per regime and mode, from the episodes "
        "`att robot --store STORE` recorded.",
    )
    report.add_argument("store_dir", type=Path, metavar="STORE", help="the directory given to --store")
    report.add_argument("--out", type=Path, default=None, help="output directory (default: STORE)")
    report.set_defaults(func=report_main)


def report_main(args: argparse.Namespace) -> int:
    try:
        paths = write_report(RobotEpisodeStore(args.store_dir), args.out)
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
        PolicyClient(config.policy, timeout_s=config.start_timeout_s, **security),
        PolicyClient(config.policy, timeout_s=config.step_timeout_s, **security),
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
    hardware = So101HardwareConfig(
        port=args.port,
        cameras=tuple(CameraSpec.parse(c) for c in args.cameras),
        robot_id=args.robot_id,
        calibration=args.calibration,
        run_lerobot_calibration=args.calibrate,
        disable_torque_on_disconnect=not args.keep_torque_on_exit,
    )
    loop = ControlLoopConfig(
        fps=args.fps,
        max_steps=args.max_steps,
        max_joint_step_deg=args.max_joint_step_deg,
        chunk_steps=args.chunk_steps,
        dry_run=args.dry_run,
        pipelined=args.pipelined,
        rtc=args.rtc,
        chunk_threshold=args.chunk_threshold,
        aggregate=args.aggregate,
        disable_torque_on_stop=args.disable_torque_on_stop,
        confirm_start=not args.no_confirm,
    )
    return RobotClientConfig(
        hardware=hardware,
        instruction=args.instruction,
        loop=loop,
        episodes=args.episodes,
        gateway=args.gateway,
        start_timeout_s=args.start_timeout_s,
        step_timeout_s=args.step_timeout_s,
        image_size=args.image_size,
        jpeg_quality=args.jpeg_quality,
        metrics_port=args.metrics_port,
        tags=dict(args.tag),
        mode=args.mode,
        regime=args.regime,
        policy=args.policy,
        store=args.store,
        connection=connection_from_args(args),
    )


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
            config.jpeg_quality,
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
    missing = [
        flag for flag, value in (("--port", args.port), ("--instruction", args.instruction)) if not value
    ]
    if missing:
        logger.error("att robot: %s required (or `att robot report STORE`)", " and ".join(missing))
        return 2
    try:
        config = config_from_args(args)
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    return run(config)
