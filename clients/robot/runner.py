"""The control loop: a lerobot robot driven through the gateway, one episode at a time.

Per episode: StartEpisode with the instruction and the first observation; on Abstain nothing is sent to the
robot, the reason is printed and the episode ends; on Act the first chunk is executed, then the loop sends
the current observation with Step whenever the chunk is used up, at ``fps`` until ``max_steps`` actions.
The operator then types the outcome (y/n), which EndEpisode records for the next calibration.

Safety: nothing is read or sent unless the robot reports connected and calibrated; every joint target is
clamped to ``current ± max_joint_step_deg``; any gateway error, missed deadline, malformed chunk or robot
error ends the episode with the arm holding its current position (or torque off, if asked); Ctrl-C
(through :func:`stop_on_sigint`) finishes the current step, then holds.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import grpc
import numpy as np
from lerobot.robots.robot import Robot

from att_wire.client import MonitorStopped, TimedChunk
from clients.pipelining import ChunkPipeline
from clients.robot.config import ControlLoopConfig
from clients.robot.mapping import (
    MappingError,
    RobotLayout,
    clamp_joint_step,
    joint_positions,
    to_observation,
    to_robot_action,
)

logger = logging.getLogger(__name__)


class GatewaySession(Protocol):
    """The part of att_wire.client.GatewayClient the loop uses."""

    def start_episode(self, observation: dict, tags: dict[str, str] | None = None) -> Any: ...

    def step(self, episode_id: str, observation: dict) -> np.ndarray: ...

    def end_episode(self, episode_id: str, success: bool) -> Any: ...

    def backbone_info(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class BaselineStart:
    """What a baseline episode starts with: the policy's first chunk, no routing."""

    episode_id: str
    first_chunk: np.ndarray
    decision: str = "act"
    initial_decision: str = "act"
    reason: str = ""


@dataclass(frozen=True)
class BaselineEnd:
    recorded: bool = False
    reason: str = "baseline episodes bypass the gateway: the outcome goes to the robot's --store only"


class BaselineSession:
    """The paper's baseline column: the same loop on the policy service alone (every episode Acts, nothing is
    routed). ``start`` and ``step`` are att_wire PolicyClients with the StartEpisode and the Step deadlines."""

    def __init__(self, start: Any, step: Any) -> None:
        self._start = start
        self._step = step

    def backbone_info(self) -> dict[str, Any]:
        return self._start.backbone_info()

    def start_episode(self, observation: dict, tags: dict[str, str] | None = None) -> BaselineStart:
        episode_id = f"baseline-{uuid.uuid4().hex}"
        return BaselineStart(episode_id, self._start.predict_chunk(episode_id, observation))

    def step(self, episode_id: str, observation: dict) -> np.ndarray:
        return self._step.predict_chunk(episode_id, observation)

    def step_at(self, episode_id: str, observation: dict, timestep: int) -> TimedChunk:
        # The policy keeps no timesteps: its chunk is for the observation it was given.
        return TimedChunk(self._step.predict_chunk(episode_id, observation), timestep, 0)

    def end_episode(self, episode_id: str, success: bool) -> BaselineEnd:
        self._start.reset(episode_id)  # frees what the episode left in the policy
        return BaselineEnd()

    def close(self) -> None:
        self._start.close()
        self._step.close()


class RobotNotReadyError(RuntimeError):
    """The robot is not connected or not calibrated: nothing may move."""


class IncompatiblePolicyError(ValueError):
    """The gateway's policy expects other cameras, state or actions than this robot has."""


# Episode statuses. Only "completed" and "stopped" episodes get an operator outcome.
COMPLETED = "completed"  # ran to max_steps
STOPPED = "stopped"  # the operator pressed Ctrl-C
ABSTAINED = "abstained"
GATEWAY_ERROR = "gateway_error"
DEADLINE_MISSED = "deadline_missed"
ROBOT_ERROR = "robot_error"
MONITOR_STOPPED = (
    "monitor_stopped"  # the gateway's run-time monitor ended it (the arm holds; decision abstain)
)
FAILED_STATUSES = (GATEWAY_ERROR, DEADLINE_MISSED, ROBOT_ERROR)


@dataclass
class EpisodeResult:
    index: int
    status: str
    episode_id: str | None = None
    decision: str | None = None
    initial_decision: str | None = None  # "think" when the final decision came through Think
    reason: str = ""
    steps: int = 0  # actions executed (printed, in a dry run)
    clamped_steps: int = 0  # steps where the joint-motion limit changed the policy's target
    success: bool | None = None  # the operator's answer; None when not asked or skipped
    recorded: bool = False  # EndEpisode accepted the outcome
    message: str = ""
    actions: list[dict[str, float]] = field(default_factory=list)  # what was sent (or printed)
    # Seconds on the runner's clock from the episode's first observation read: to the first action sent (or
    # printed), and to the end of the control loop (the paper's inference time, the operator's answer left out);
    # model_s sums the StartEpisode and Step round trips within it.
    ttfa_s: float | None = None
    inference_s: float | None = None
    model_s: float = 0.0

    @property
    def through_think(self) -> bool:
        return self.initial_decision == "think"


class _EpisodeAbort(Exception):
    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _rpc_abort(exc: grpc.RpcError, what: str) -> _EpisodeAbort:
    code = exc.code() if hasattr(exc, "code") else None
    details = exc.details() if hasattr(exc, "details") else str(exc)
    if code == grpc.StatusCode.DEADLINE_EXCEEDED:
        return _EpisodeAbort(DEADLINE_MISSED, f"{what} missed its deadline")
    name = code.name if code is not None else "UNKNOWN"
    return _EpisodeAbort(GATEWAY_ERROR, f"{what} failed: {name}: {details}")


def _format_action(action: Mapping[str, float]) -> str:
    return " ".join(f"{k.removesuffix('.pos')}={v:+8.2f}" for k, v in action.items())


class RobotRunner:
    """Runs routed episodes on ``robot`` through ``gateway``.

    ``ask(prompt) -> str`` reads the operator's answers (``input`` by default), ``say`` prints;
    ``sleep`` and ``clock`` pace the loop. ``image_size`` = (H, W) resizes camera frames for the gateway.
    ``on_result`` gets each episode's result as soon as it is over (e.g. to append it to an episode store).
    """

    def __init__(
        self,
        robot: Robot,
        gateway: GatewaySession,
        loop: ControlLoopConfig,
        *,
        tags: Mapping[str, str] | None = None,
        image_size: tuple[int, int] | None = None,
        ask: Callable[[str], str] = input,
        say: Callable[[str], None] = print,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.perf_counter,
        on_result: Callable[[EpisodeResult], None] | None = None,
        metrics: Any = None,
    ) -> None:
        self.metrics = metrics  # clients.robot.metrics.PipelineMetrics of pipelined episodes, or None
        self.pipeline: ChunkPipeline | None = None  # the current (or last) pipelined episode's
        self.robot = robot
        self.gateway = gateway
        self.loop = loop
        self.tags = dict(tags or {})
        self.image_size = image_size
        self.ask = ask
        self.say = say
        self.sleep = sleep
        self.clock = clock
        self.on_result = on_result
        self.layout = RobotLayout.of(robot)
        self._stop = False
        self._in_episode = False

    # -- stopping ---------------------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ends the current episode after the step in progress (what Ctrl-C does)."""
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        return self._stop

    @property
    def in_episode(self) -> bool:
        """True from StartEpisode to the end of the control loop (where Ctrl-C must not cut a bus write)."""
        return self._in_episode

    # -- checks -----------------------------------------------------------------------------------------
    def check_ready(self) -> None:
        """Raises RobotNotReadyError unless the robot is connected and calibrated."""
        if not self.robot.is_connected:
            raise RobotNotReadyError(f"{self.robot} is not connected: connect it before running episodes")
        if not self.robot.is_calibrated:
            raise RobotNotReadyError(
                f"{self.robot} is not calibrated: run lerobot-calibrate for this robot id, then try again"
            )

    def check_compatible(self) -> None:
        """Compares the gateway's BackboneInfo with the robot; adopts its image size unless one was given.

        Raises IncompatiblePolicyError on a mismatch. A gateway without GetBackboneInfo is trusted (warning).
        """
        try:
            info = self.gateway.backbone_info()
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.UNIMPLEMENTED:
                logger.warning("the gateway does not tell its backbone; cameras and sizes are not checked")
                return
            raise
        problems = []
        action_dim, state_dim = int(info.get("action_dim") or 0), int(info.get("state_dim") or 0)
        if action_dim and action_dim != self.layout.action_dim:
            problems.append(
                f"the policy outputs {action_dim} actions, the robot takes {self.layout.action_dim} "
                f"{list(self.layout.action_keys)}"
            )
        if state_dim and state_dim != len(self.layout.state_keys):
            problems.append(
                f"the policy reads a {state_dim}-dim state, the robot has {len(self.layout.state_keys)}"
            )
        cameras = set(info.get("cameras") or ())
        if cameras and cameras != set(self.layout.camera_keys):
            problems.append(
                f"the policy expects cameras {sorted(cameras)}, the robot has {sorted(self.layout.camera_keys)} "
                "(name them with --cameras NAME=INDEX)"
            )
        if problems:
            raise IncompatiblePolicyError(
                f"gateway backbone {info.get('backbone_id', '?')!r}: " + "; ".join(problems)
            )
        height, width = int(info.get("image_height") or 0), int(info.get("image_width") or 0)
        if self.image_size is None and height and width:
            self.image_size = (height, width)
            self.say(f"Camera frames are resized to {height}x{width}, as the gateway expects.")

    # -- episodes ---------------------------------------------------------------------------------------
    def run(self, instruction: str, episodes: int = 1) -> list[EpisodeResult]:
        """Up to ``episodes`` episodes; stops early after Ctrl-C or any failure."""
        if not instruction.strip():
            raise ValueError("instruction must not be empty")
        if episodes <= 0:
            raise ValueError(f"episodes must be positive, got {episodes}")
        self.check_ready()
        self.check_compatible()
        results: list[EpisodeResult] = []
        for index in range(episodes):
            if self._stop:
                break
            if self.loop.confirm_start:
                try:
                    self.ask(f"Episode {index + 1}/{episodes}: reset the scene, then press ENTER to start ")
                except EOFError:
                    self.say("No operator input: stopping.")
                    break
                if self._stop:
                    break
            result = self.run_episode(instruction, index)
            results.append(result)
            if self.on_result is not None:
                self.on_result(result)
            if result.status in FAILED_STATUSES or result.status == STOPPED:
                break
        return results

    def run_episode(self, instruction: str, index: int = 0) -> EpisodeResult:
        self.check_ready()
        result = EpisodeResult(index=index, status=COMPLETED)
        begun = self.clock()
        try:
            self._in_episode = True
            try:
                self._run_episode(instruction, result, begun)
            except MappingError as exc:  # the robot's own observation did not fit its features
                raise _EpisodeAbort(ROBOT_ERROR, str(exc)) from None
            finally:
                self._in_episode = False
                result.inference_s = self.clock() - begun
        except _EpisodeAbort as abort:
            result.status, result.message = abort.status, abort.message
            self.say(f"Episode {index + 1}: {abort.message}.")
            if result.steps > 0:
                self._hold(abort.message)
            else:  # no target was ever sent: the arm is where it was
                self.say("Nothing was sent to the robot.")
            return result
        except KeyboardInterrupt:
            # A second Ctrl-C: hold, then let the program end.
            self._hold("interrupted")
            raise
        if result.status == STOPPED:
            self._hold("stopped by the operator")
        if result.decision == "act":
            if result.steps == 0:
                self.say("No action was executed: outcome not recorded.")
            else:
                self._record_outcome(result)
        return result

    def _run_episode(self, instruction: str, result: EpisodeResult, begun: float) -> None:
        raw = self._read()
        first = to_observation(raw, self.layout, instruction, self.image_size)
        asked = self.clock()
        try:
            start = self.gateway.start_episode(first, tags=self.tags)
        except grpc.RpcError as exc:
            raise _rpc_abort(exc, "StartEpisode") from None
        finally:
            result.model_s += self.clock() - asked
        result.episode_id = start.episode_id
        result.decision = start.decision
        result.initial_decision = getattr(start, "initial_decision", None) or start.decision
        result.reason = start.reason
        self._say_decision(result, start)
        if start.decision != "act":
            result.status = ABSTAINED
            self.say(
                f"ABSTAIN: {start.reason or 'no reason given'}. Holding position; nothing was sent to the robot."
            )
            self._close_abstained(result)
            return
        queue = self._chunk_rows(start.first_chunk, "StartEpisode.first_chunk")
        if self.loop.pipelined:
            self._run_pipelined(instruction, result, begun, queue)
            return
        period = 1.0 / self.loop.fps
        next_tick = self.clock()
        while result.steps < self.loop.max_steps:
            if self._stop:
                result.status = STOPPED
                return
            raw = self._read()
            if not queue:
                observation = to_observation(raw, self.layout, instruction, self.image_size)
                asked = self.clock()
                try:
                    chunk = self.gateway.step(result.episode_id, observation)
                except MonitorStopped as stopped:
                    self._monitor_stop(result, stopped)
                    return
                except grpc.RpcError as exc:
                    raise _rpc_abort(exc, f"Step at step {result.steps}") from None
                finally:
                    result.model_s += self.clock() - asked
                queue = self._chunk_rows(chunk, f"Step at step {result.steps}")
                self.say(
                    f"  step {result.steps}/{self.loop.max_steps}: next chunk of {len(queue)} actions in "
                    f"{(self.clock() - asked) * 1e3:.0f} ms ({result.clamped_steps} steps clamped so far)"
                )
                if self._stop:  # Ctrl-C while waiting for the chunk
                    result.status = STOPPED
                    return
            self._execute_target(queue.pop(0), raw, result, begun)
            next_tick = self._wait_for_tick(next_tick + period, period)
        result.status = COMPLETED

    def _wait_for_tick(self, tick: float, period: float) -> float:
        """Sleeps until the control tick at ``tick`` and returns it; far behind (a slow Step), the schedule
        restarts from now rather than rushing to catch up."""
        delay = tick - self.clock()
        if delay > 0:
            self.sleep(delay)
        elif -delay > period:
            tick = self.clock()
        return tick

    def _run_pipelined(
        self, instruction: str, result: EpisodeResult, begun: float, first: list[np.ndarray]
    ) -> None:
        """The control loop with the next chunk asked in the background (clients.pipelining): the arm never
        waits for it. A tick with no action ready sends nothing (the servos keep their last goal: the arm
        holds); the actions of a late chunk for timesteps already executed are dropped, never replayed."""
        assert result.episode_id is not None  # noqa: S101  narrows the type: only started episodes come here
        episode_id = result.episode_id

        def request(observation: dict, timestep: int) -> tuple[np.ndarray, int]:
            asked = self.clock()
            try:
                rtc = (
                    {"rtc": True, "inference_delay_steps": pipe.inference_delay_steps}
                    if self.loop.rtc
                    else {}
                )
                timed = self.gateway.step_at(episode_id, observation, timestep, **rtc)  # type: ignore[attr-defined]
            finally:
                result.model_s += self.clock() - asked
            return np.stack(
                self._chunk_rows(timed.actions, f"Step at timestep {timestep}")
            ), timed.from_timestep

        pipe = ChunkPipeline(
            request,
            chunk_threshold=self.loop.chunk_threshold,
            aggregate=self.loop.aggregate,
            clock=self.clock,
        )
        self.pipeline = pipe
        pipe.begin(np.stack(first))
        if self.metrics is not None:
            self.metrics.begin_episode()
        period = 1.0 / self.loop.fps
        next_tick = self.clock()
        try:
            while result.steps < self.loop.max_steps:
                if self._stop:
                    result.status = STOPPED
                    return
                raw = self._read()
                try:
                    target = pipe.tick(
                        lambda raw=raw: to_observation(raw, self.layout, instruction, self.image_size)
                    )
                except MonitorStopped as stopped:  # the arm holds: nothing more is sent
                    self._monitor_stop(result, stopped)
                    return
                except grpc.RpcError as exc:
                    raise _rpc_abort(exc, f"Step at step {result.steps}") from None
                finally:
                    if self.metrics is not None:
                        self.metrics.observe(pipe.stats)
                if target is not None:
                    self._execute_target(target, raw, result, begun)
                next_tick = self._wait_for_tick(next_tick + period, period)
            result.status = COMPLETED
        finally:
            pipe.close(timeout_s=0)  # a Step still in flight ends on its own deadline; nobody waits for it

    def _execute_target(
        self, target: np.ndarray, raw: dict[str, Any], result: EpisodeResult, begun: float
    ) -> None:
        """Clamps one joint target to the motion limit around the current position and sends (or prints) it."""
        current = joint_positions(raw, self.layout)
        safe, clamped = clamp_joint_step(target, current, self.loop.max_joint_step_deg)
        action = to_robot_action(safe, self.layout)
        if clamped.any():
            result.clamped_steps += 1
            logger.info(
                "step %d: joint-motion limit clamped %s",
                result.steps,
                [k for k, c in zip(self.layout.action_keys, clamped, strict=True) if c],
            )
        if self.loop.dry_run:
            self.say(f"[dry run] step {result.steps:4d}: {_format_action(action)}")
        else:
            self._send(action)
        result.actions.append(action)
        if result.ttfa_s is None:
            result.ttfa_s = self.clock() - begun
        result.steps += 1

    # -- pieces -----------------------------------------------------------------------------------------
    def _read(self) -> dict[str, Any]:
        try:
            return self.robot.get_observation()
        except Exception as exc:  # bus and camera errors come in many types; all end the episode
            raise _EpisodeAbort(
                ROBOT_ERROR, f"reading the robot failed: {type(exc).__name__}: {exc}"
            ) from None

    def _send(self, action: dict[str, float]) -> None:
        try:
            self.robot.send_action(action)
        except Exception as exc:
            raise _EpisodeAbort(
                ROBOT_ERROR, f"sending the action failed: {type(exc).__name__}: {exc}"
            ) from None

    def _chunk_rows(self, chunk: np.ndarray | None, what: str) -> list[np.ndarray]:
        if chunk is None:
            raise _EpisodeAbort(GATEWAY_ERROR, f"{what}: the gateway sent no actions")
        arr = np.asarray(chunk)
        if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] != self.layout.action_dim:
            raise _EpisodeAbort(
                GATEWAY_ERROR,
                f"{what}: actions have shape {list(arr.shape)}, expected [T>0, {self.layout.action_dim}] "
                f"for {self.layout.action_keys}",
            )
        if not np.all(np.isfinite(arr)):
            raise _EpisodeAbort(GATEWAY_ERROR, f"{what}: actions are not finite")
        rows = [row.astype(np.float64) for row in arr]
        return rows[: self.loop.actions_per_chunk] if self.loop.actions_per_chunk else rows

    def _hold(self, why: str) -> None:
        """Keeps the arm where it is: torque off if asked, else its current position as the goal."""
        if self.loop.dry_run:
            self.say("[dry run] nothing was sent; the robot did not move.")
            return
        try:
            if self.loop.disable_torque_on_stop:
                bus = getattr(self.robot, "bus", None)
                if bus is None or not hasattr(bus, "disable_torque"):
                    logger.error("%s has no motor bus to turn the torque off; holding instead", self.robot)
                else:
                    bus.disable_torque()
                    self.say(f"{why}: torque off. Support the arm.")
                    return
            raw = self.robot.get_observation()
            self.robot.send_action({k: float(raw[k]) for k in self.layout.action_keys})
            self.say(f"{why}: holding the current position.")
        except Exception as exc:  # the robot itself failed: nothing more can be commanded
            logger.error("could not hold %s: %s: %s", self.robot, type(exc).__name__, exc)
            self.say(f"{why}: could not command the robot ({type(exc).__name__}); check it.")

    def _say_decision(self, result: EpisodeResult, start: Any) -> None:
        probs = getattr(start, "probabilities", None)
        p = ""
        if probs is not None and len(probs) == 3:
            p = f" p(act, think, abstain) = ({probs[0]:.2f}, {probs[1]:.2f}, {probs[2]:.2f})"
        initial = getattr(start, "initial_decision", None)
        via = f" (first {initial})" if initial and initial != start.decision else ""
        self.say(f"Episode {result.index + 1} [{start.episode_id}]: {str(start.decision).upper()}{via}.{p}")
        think = getattr(start, "think", None)
        if think and think.get("ran"):
            self.say(f"  Think: {think.get('enriched_instruction') or think.get('raw_text') or '(no text)'}")

    def _monitor_stop(self, result: EpisodeResult, stopped: MonitorStopped) -> None:
        """The monitor ended the episode: hold where the arm is, close it; no operator outcome (it abstained)."""
        result.status = MONITOR_STOPPED
        result.decision = "abstain"
        result.message = f"stopped by the monitor at step {result.steps} (Step {stopped.step_index})"
        result.reason = str(stopped.monitor.get("reason", ""))
        self.say(f"MONITOR STOP: {result.reason or 'alarm'}.")
        self._hold(result.message)
        self._close_abstained(result)

    def _close_abstained(self, result: EpisodeResult) -> None:
        # The gateway records acted episodes only; EndEpisode here just closes the episode.
        assert result.episode_id is not None  # noqa: S101  narrows the type: only started episodes come here
        try:
            self.gateway.end_episode(result.episode_id, False)
        except grpc.RpcError as exc:
            logger.warning("EndEpisode for abstained episode %s failed: %s", result.episode_id, exc.code())

    def _ask_outcome(self, result: EpisodeResult) -> bool | None:
        prompt = f"Episode {result.index + 1}: did the robot succeed? [y/n, s = skip recording] "
        while True:
            try:
                answer = self.ask(prompt).strip().lower()
            except EOFError:
                return None
            if answer in ("y", "yes"):
                return True
            if answer in ("n", "no"):
                return False
            if answer in ("s", "skip"):
                return None
            self.say("Please type y or n (or s to skip).")

    def _record_outcome(self, result: EpisodeResult) -> None:
        assert result.episode_id is not None  # noqa: S101  narrows the type: only started episodes come here
        if self.loop.dry_run:
            self.say("[dry run] outcome not recorded.")
            return
        result.success = self._ask_outcome(result)
        if result.success is None:
            self.say("Outcome not recorded.")
            return
        try:
            end = self.gateway.end_episode(result.episode_id, result.success)
        except grpc.RpcError as exc:
            self.say(f"EndEpisode failed ({exc.code().name}): outcome not recorded.")
            return
        result.recorded = bool(getattr(end, "recorded", True))
        word = "success" if result.success else "failure"
        if result.recorded:
            self.say(f"Recorded: {word}.")
        else:
            self.say(
                f"Outcome {word} sent; the gateway did not record it: {getattr(end, 'reason', '') or '?'}"
            )


@contextlib.contextmanager
def stop_on_sigint(runner: RobotRunner) -> Iterator[None]:
    """Ctrl-C in an episode: finish the step, hold, ask the outcome, stop; a second Ctrl-C, or one outside an
    episode (at a prompt), raises KeyboardInterrupt."""

    def handler(signum: int, frame: Any) -> None:
        if runner.stop_requested or not runner.in_episode:
            raise KeyboardInterrupt
        runner.request_stop()
        runner.say("\nCtrl-C: stopping after this step (Ctrl-C again to abort).")

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
