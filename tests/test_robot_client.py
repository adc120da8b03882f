"""The SO-101 hardware client without hardware: a fake arm and fake cameras built on lerobot's Robot and
Camera base classes, driven by the real control loop through the real SDK against a gRPC Gateway on
loopback port 0. The in-test Gateway servicer is the remote peer's double; what is under test is the client.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import threading
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from lerobot.cameras.camera import Camera
from lerobot.cameras.configs import CameraConfig
from lerobot.cameras.opencv import OpenCVCamera
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from lerobot.robots.so_follower import SO101Follower
from lerobot.utils.errors import DeviceNotConnectedError

from att_wire.client import GatewayClient
from att_wire.observation import observation_from_proto
from att_wire.pb import gateway_pb2, gateway_pb2_grpc, policy_pb2, policy_pb2_grpc, tensor_pb2
from att_wire.tensors import to_proto
from clients.robot import cli as robot_cli
from clients.robot.config import CameraSpec, ControlLoopConfig, So101HardwareConfig, make_so101_robot
from clients.robot.mapping import MappingError, RobotLayout, clamp_joint_step, to_observation, to_robot_action
from clients.robot.report import RobotEpisode, RobotEpisodeStore, build_report
from clients.robot.runner import (
    ABSTAINED,
    COMPLETED,
    DEADLINE_MISSED,
    GATEWAY_ERROR,
    STOPPED,
    IncompatiblePolicyError,
    RobotNotReadyError,
    RobotRunner,
    stop_on_sigint,
)
from services.common.config import cache_dir
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
)

MOTORS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
ACTION_KEYS = tuple(f"{m}.pos" for m in MOTORS)
START_POSITIONS = np.array([0.0, -40.0, 35.0, 60.0, 0.0, 10.0])


# ---------------------------------------------------------------------------------------------------------
# Fake hardware on lerobot's interfaces
# ---------------------------------------------------------------------------------------------------------
@dataclass(kw_only=True)
class FakeCameraConfig(CameraConfig):
    fps: int | None = 30
    width: int | None = 32
    height: int | None = 24


class FakeCamera(Camera):
    """Frames whose pixels count the reads, so a test can tell fresh frames from stale ones."""

    def __init__(self, config: FakeCameraConfig) -> None:
        super().__init__(config)
        self._connected = False
        self.reads = 0

    @property
    def is_connected(self) -> bool:
        return self._connected

    @staticmethod
    def find_cameras() -> list[dict[str, Any]]:
        return []

    def connect(self, warmup: bool = True) -> None:
        self._connected = True

    def read(self) -> np.ndarray:
        if not self._connected:
            raise DeviceNotConnectedError("FakeCamera is not connected")
        self.reads += 1
        assert self.height is not None and self.width is not None
        return np.full((self.height, self.width, 3), self.reads % 256, dtype=np.uint8)

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        self._connected = False


@dataclass(kw_only=True)
class FakeArmConfig(RobotConfig):
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    calibrated: bool = True


class FakeBus:
    def __init__(self) -> None:
        self.torque = True

    def disable_torque(self) -> None:
        self.torque = False


class FakeArm(Robot):
    """An SO-101-shaped arm: six '<motor>.pos' joints whose servos cover half the distance to the goal per read."""

    config_class = FakeArmConfig
    name = "att_fake_arm"

    def __init__(self, config: FakeArmConfig) -> None:
        super().__init__(config)
        self.config = config
        self.cameras = {name: FakeCamera(cfg) for name, cfg in config.cameras.items()}  # type: ignore[arg-type]
        self.bus = FakeBus()
        self._connected = False
        self.position = START_POSITIONS.copy()
        self.goal = START_POSITIONS.copy()
        self.sent: list[dict[str, float]] = []
        self.observations = 0
        self.on_send: Callable[[FakeArm], None] | None = None

    @property
    def observation_features(self) -> dict:
        cams = {name: (cam.height, cam.width, 3) for name, cam in self.cameras.items()}
        return {**{k: float for k in ACTION_KEYS}, **cams}

    @property
    def action_features(self) -> dict:
        return {k: float for k in ACTION_KEYS}

    @property
    def is_connected(self) -> bool:
        return self._connected and all(c.is_connected for c in self.cameras.values())

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True
        for cam in self.cameras.values():
            cam.connect()

    @property
    def is_calibrated(self) -> bool:
        if not self._connected:  # as lerobot's Feetech bus: calibration is read from the motors
            raise DeviceNotConnectedError("FakeArm is not connected")
        return self.config.calibrated

    def calibrate(self) -> None:
        raise AssertionError("the client must never start a calibration on its own")

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError("FakeArm is not connected")
        if self.bus.torque:
            self.position = self.position + 0.5 * (self.goal - self.position)
        self.observations += 1
        obs: dict[str, Any] = {k: float(v) for k, v in zip(ACTION_KEYS, self.position, strict=True)}
        for name, cam in self.cameras.items():
            obs[name] = cam.read_latest()
        return obs

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        if not self.is_connected:
            raise DeviceNotConnectedError("FakeArm is not connected")
        assert set(action) == set(ACTION_KEYS), action
        self.sent.append(dict(action))
        self.goal = np.array([action[k] for k in ACTION_KEYS])
        if self.on_send is not None:
            self.on_send(self)
        return action

    def disconnect(self) -> None:
        self._connected = False
        for cam in self.cameras.values():
            cam.disconnect()


def make_arm(tmp_path: Path, *, calibrated: bool = True, connect: bool = True) -> FakeArm:
    arm = FakeArm(
        FakeArmConfig(
            id="test_arm",
            calibration_dir=tmp_path / "calibration",
            cameras={"front": FakeCameraConfig(), "wrist": FakeCameraConfig(width=16, height=12)},
            calibrated=calibrated,
        )
    )
    if connect:
        arm.connect(calibrate=False)
    return arm


# ---------------------------------------------------------------------------------------------------------
# The remote peer: a Gateway servicer on a real gRPC server, loopback port 0
# ---------------------------------------------------------------------------------------------------------
ChunkFn = Callable[[np.ndarray], np.ndarray]  # state (6,) -> chunk (T, 6)


def small_moves(state: np.ndarray, length: int = 4) -> np.ndarray:
    """A chunk walking each joint +1 degree per step from the observed state."""
    return np.stack([state + (i + 1) for i in range(length)]).astype(np.float32)


class ScriptedGateway(gateway_pb2_grpc.GatewayServicer):
    def __init__(self, decision: str = "act", chunk_fn: ChunkFn = small_moves, reason: str = "") -> None:
        self.decision = decision
        self.chunk_fn = chunk_fn
        self.reason = reason
        self.starts: list[Any] = []
        self.steps: list[Any] = []
        self.ends: list[tuple[str, int]] = []
        self.block_steps = False
        self.release = threading.Event()
        self.info: tensor_pb2.BackboneInfo | None = None  # None: GetBackboneInfo is UNIMPLEMENTED

    def StartEpisode(self, request: Any, context: grpc.ServicerContext) -> Any:
        obs = observation_from_proto(request.observation)
        self.starts.append((obs, dict(request.tags)))
        resp = gateway_pb2.StartEpisodeResponse(episode_id=f"ep-{len(self.starts)}", bundle_id="test-bundle")
        resp.probabilities.extend([0.8, 0.1, 0.1] if self.decision == "act" else [0.05, 0.15, 0.8])
        if self.decision == "act":
            resp.decision = tensor_pb2.DECISION_ACT
            resp.initial_decision = tensor_pb2.DECISION_ACT
            resp.first_chunk.CopyFrom(to_proto(self.chunk_fn(obs.state)))
        else:
            resp.decision = tensor_pb2.DECISION_ABSTAIN
            resp.initial_decision = tensor_pb2.DECISION_ABSTAIN
            resp.reason = self.reason
        return resp

    def Step(self, request: Any, context: grpc.ServicerContext) -> Any:
        obs = observation_from_proto(request.observation)
        self.steps.append((request.episode_id, obs))
        if self.block_steps:
            # Never answer in time: the client's deadline must fire first (released at teardown).
            self.release.wait()
        return gateway_pb2.StepResponse(
            actions=to_proto(self.chunk_fn(obs.state)), step_index=len(self.steps)
        )

    def GetBackboneInfo(self, request: Any, context: grpc.ServicerContext) -> Any:
        if self.info is None:
            context.abort(grpc.StatusCode.UNIMPLEMENTED, "no backbone info")
        return self.info

    def EndEpisode(self, request: Any, context: grpc.ServicerContext) -> Any:
        self.ends.append((request.episode_id, request.outcome))
        return gateway_pb2.EndEpisodeResponse(
            recorded=self.decision == "act", decision=tensor_pb2.DECISION_ACT
        )


@dataclass
class Stack:
    servicer: ScriptedGateway
    server: grpc.Server
    target: str
    clients: list[GatewayClient] = field(default_factory=list)

    def client(self, timeout_s: float = 10.0) -> GatewayClient:
        c = GatewayClient(self.target, timeout_s=timeout_s)
        self.clients.append(c)
        return c

    def kill(self) -> None:
        self.server.stop(None).wait()


@pytest.fixture
def stack() -> Iterator[Stack]:
    servicer = ScriptedGateway()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    gateway_pb2_grpc.add_GatewayServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    s = Stack(servicer, server, f"127.0.0.1:{port}")
    yield s
    servicer.release.set()
    for c in s.clients:
        c.close()
    server.stop(None).wait()


class Operator:
    """Scripted answers to the runner's prompts; remembers what it was asked."""

    def __init__(self, *answers: str) -> None:
        self.answers = list(answers)
        self.prompts: list[str] = []

    def __call__(self, prompt: str) -> str:
        self.prompts.append(prompt)
        if not self.answers:
            raise EOFError
        return self.answers.pop(0)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def make_runner(arm: Robot, gateway: Any, operator: Operator, lines: list[str], **loop: Any) -> RobotRunner:
    clock = FakeClock()
    runner = RobotRunner(
        arm,
        gateway,
        ControlLoopConfig(**loop),
        tags={"robot": "fake"},
        ask=operator,
        say=lines.append,
        sleep=clock.sleep,
        clock=clock.clock,
    )
    runner.fake_clock = clock  # type: ignore[attr-defined]
    return runner


def positions_of(action: dict[str, float]) -> np.ndarray:
    return np.array([action[k] for k in ACTION_KEYS])


# ---------------------------------------------------------------------------------------------------------
# Construction through lerobot's own configuration types
# ---------------------------------------------------------------------------------------------------------
def write_calibration(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    calib = {
        m: {"id": i + 1, "drive_mode": 0, "homing_offset": 0, "range_min": 500, "range_max": 3500}
        for i, m in enumerate(MOTORS)
    }
    path.write_text(json.dumps(calib))


def test_so101_follower_and_opencv_cameras_built_from_lerobot_config(tmp_path: Path, stack: Stack) -> None:
    calib = tmp_path / "calib" / "my_follower.json"
    write_calibration(calib)
    hw = So101HardwareConfig(
        port="/dev/ttyACM7", calibration=calib, cameras=("front=0:640x480@30", "wrist=/dev/video2@15")
    )
    lr = hw.to_lerobot()
    assert (lr.port, lr.id, lr.calibration_dir, lr.use_degrees) == (
        "/dev/ttyACM7",
        "my_follower",
        calib.parent,
        True,
    )
    assert lr.cameras["front"].index_or_path == 0 and (
        lr.cameras["front"].width,
        lr.cameras["front"].fps,
    ) == (640, 30)
    assert lr.cameras["wrist"].index_or_path == Path("/dev/video2") and lr.cameras["wrist"].fps == 15

    robot = make_so101_robot(hw)
    assert isinstance(robot, SO101Follower)
    assert robot.calibration_fpath == calib and set(robot.calibration) == set(MOTORS)
    assert robot.calibration["gripper"].id == 6 and robot.calibration["gripper"].range_max == 3500
    assert isinstance(robot.cameras["front"], OpenCVCamera) and isinstance(
        robot.cameras["wrist"], OpenCVCamera
    )
    assert RobotLayout.of(robot) == RobotLayout(ACTION_KEYS, ACTION_KEYS, ("front", "wrist"))

    # Never connected: the loop refuses before touching the bus or the gateway.
    runner = RobotRunner(robot, stack.client(), ControlLoopConfig(), ask=Operator(""), say=lambda s: None)
    with pytest.raises(RobotNotReadyError, match="not connected"):
        runner.run("pick up the cube")
    assert stack.servicer.starts == []


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"port": "/dev/ttyACM0", "cameras": ("front:0",), "robot_id": "a"}, "cameras"),
        ({"port": "/dev/ttyACM0", "cameras": ("front=0", "front=1"), "robot_id": "a"}, "duplicate"),
        ({"port": "/dev/ttyACM0"}, "robot_id"),
        ({"port": " ", "robot_id": "a"}, "port"),
        ({"port": "/dev/ttyACM0", "calibration": "missing/arm.json"}, "does not exist"),
    ],
)
def test_hardware_config_errors_name_the_field(kwargs: dict, match: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=match):
        So101HardwareConfig(**kwargs)


def test_calibration_file_must_match_robot_id(tmp_path: Path) -> None:
    calib = tmp_path / "arm.json"
    write_calibration(calib)
    with pytest.raises(ValueError, match="robot_id 'other'"):
        So101HardwareConfig(port="/dev/ttyACM0", calibration=calib, robot_id="other")
    hw = So101HardwareConfig(port="/dev/ttyACM0", calibration=tmp_path, robot_id="arm")
    assert hw.to_lerobot().calibration_dir == tmp_path and hw.to_lerobot().id == "arm"


def test_camera_spec_parse() -> None:
    assert CameraSpec.parse("top=3") == CameraSpec("top", 3, 640, 480, 30)
    assert CameraSpec.parse("wrist=/dev/video4:320x240@60") == CameraSpec(
        "wrist", Path("/dev/video4"), 320, 240, 60
    )
    with pytest.raises(ValueError, match="cameras"):
        CameraSpec.parse("3=front")


# ---------------------------------------------------------------------------------------------------------
# Mapping between lerobot dicts and our observation / actions
# ---------------------------------------------------------------------------------------------------------
def test_observation_and_action_mapping(tmp_path: Path) -> None:
    arm = make_arm(tmp_path)
    layout = RobotLayout.of(arm)
    raw = arm.get_observation()
    obs = to_observation(raw, layout, "stack the cubes")
    assert set(obs["images"]) == {"front", "wrist"}
    assert obs["images"]["front"].shape == (24, 32, 3) and obs["images"]["front"].dtype == np.uint8
    assert obs["state"].dtype == np.float32 and np.allclose(obs["state"], START_POSITIONS)
    assert obs["instruction"] == "stack the cubes"
    resized = to_observation(raw, layout, "x", image_size=(8, 10))
    assert resized["images"]["wrist"].shape == (8, 10, 3)

    action = to_robot_action(np.arange(6, dtype=np.float32), layout)
    assert list(action) == list(ACTION_KEYS) and action["gripper.pos"] == 5.0
    with pytest.raises(MappingError, match="6"):
        to_robot_action(np.zeros(7), layout)
    with pytest.raises(MappingError, match="elbow_flex.pos"):
        to_robot_action(np.array([0, 0, np.nan, 0, 0, 0]), layout)
    del raw["wrist"]
    with pytest.raises(MappingError, match="'wrist'"):
        to_observation(raw, layout, "x")


def test_clamp_joint_step() -> None:
    safe, clamped = clamp_joint_step(np.array([100.0, -3.0, -50.0]), np.array([0.0, 0.0, 0.0]), 5.0)
    assert safe.tolist() == [5.0, -3.0, -5.0] and clamped.tolist() == [True, False, True]


# ---------------------------------------------------------------------------------------------------------
# The loop against the gateway
# ---------------------------------------------------------------------------------------------------------
def test_act_runs_at_fps_and_stops_at_the_step_limit(tmp_path: Path, stack: Stack) -> None:
    arm = make_arm(tmp_path)
    operator = Operator("", "maybe", "y")  # ENTER to start; a bad answer is asked again
    lines: list[str] = []
    runner = make_runner(
        arm, stack.client(), operator, lines, fps=20.0, max_steps=10, max_joint_step_deg=30.0
    )

    (result,) = runner.run("put the cube in the bowl", episodes=1)

    assert result.status == COMPLETED and result.decision == "act" and result.steps == 10
    assert len(arm.sent) == 10 and result.actions == arm.sent
    # first chunk (4) + two Steps (4 each) cover 10 actions
    assert len(stack.servicer.steps) == 2
    first_obs, tags = stack.servicer.starts[0]
    assert tags == {"robot": "fake"} and first_obs.instruction == "put the cube in the bowl"
    assert {k: v.shape for k, v in first_obs.images.items()} == {"front": (24, 32, 3), "wrist": (12, 16, 3)}
    assert np.allclose(first_obs.state, START_POSITIONS)
    # Step carries the observation current when the chunk ran out, and the actions follow the chunks
    _, step_obs = stack.servicer.steps[0]
    assert not np.allclose(step_obs.state, START_POSITIONS)
    assert np.allclose(positions_of(arm.sent[0]), START_POSITIONS + 1.0)  # small_moves' first row
    # paced at 20 Hz on the injected clock
    assert sum(runner.fake_clock.sleeps) == pytest.approx(10 / 20.0)  # type: ignore[attr-defined]
    assert stack.servicer.ends == [("ep-1", gateway_pb2.EPISODE_OUTCOME_SUCCESS)]
    assert result.success is True and result.recorded
    assert len(operator.prompts) == 3 and "succeed" in operator.prompts[-1]


def test_a_late_control_tick_is_caught_up_and_a_far_late_one_restarts_the_schedule(
    tmp_path: Path, stack: Stack
) -> None:
    runner = make_runner(make_arm(tmp_path), stack.client(), Operator("", ""), [], fps=20)
    clock = runner.fake_clock  # type: ignore[attr-defined]
    clock.now = 10.0
    assert runner._wait_for_tick(10.02, 0.05) == 10.02  # early: sleeps until the tick
    assert clock.sleeps == [pytest.approx(0.02)]
    assert runner._wait_for_tick(10.0, 0.05) == 10.0  # late by less than a period: the next tick comes sooner
    assert runner._wait_for_tick(9.9, 0.05) == clock.now  # later than a period: the schedule starts again now
    assert len(clock.sleeps) == 1


def test_abstain_never_sends_an_action(tmp_path: Path, stack: Stack) -> None:
    stack.servicer.decision = "abstain"
    stack.servicer.reason = "fully OOD: unseen object"
    arm = make_arm(tmp_path)
    operator = Operator("", "")
    lines: list[str] = []
    runner = make_runner(arm, stack.client(), operator, lines, max_steps=50)

    results = runner.run("pick up the dragon", episodes=2)

    assert [r.status for r in results] == [ABSTAINED, ABSTAINED]
    assert arm.sent == [] and stack.servicer.steps == []
    assert np.array_equal(arm.goal, START_POSITIONS)
    assert any("ABSTAIN: fully OOD: unseen object" in line for line in lines)
    # closed at the gateway (which records acted episodes only); the operator is never asked an outcome
    assert [e[0] for e in stack.servicer.ends] == ["ep-1", "ep-2"]
    assert all("succeed" not in p for p in operator.prompts)


def test_gateway_dying_mid_episode_leaves_the_robot_holding(tmp_path: Path, stack: Stack) -> None:
    arm = make_arm(tmp_path)

    def kill_after_six(a: FakeArm) -> None:
        if len(a.sent) == 6:
            stack.kill()

    arm.on_send = kill_after_six
    operator = Operator("")
    lines: list[str] = []
    runner = make_runner(
        arm, stack.client(timeout_s=5.0), operator, lines, max_steps=40, max_joint_step_deg=30.0
    )

    results = runner.run("stack the cubes", episodes=3)

    assert len(results) == 1  # no further episode after a gateway failure
    (result,) = results
    assert result.status == GATEWAY_ERROR and result.steps == 8 and "Step at step 8" in result.message
    # 8 policy actions, then one hold command: the position the arm was at, not the last target
    assert len(arm.sent) == 9
    hold = positions_of(arm.sent[-1])
    assert not np.allclose(hold, positions_of(arm.sent[-2]))
    position_before = arm.position.copy()
    for _ in range(5):
        arm.get_observation()
    assert np.allclose(arm.position, position_before) and np.allclose(arm.goal, hold)
    assert arm.is_connected and arm.bus.torque
    assert result.recorded is False and all("succeed" not in p for p in operator.prompts)


def test_missed_deadline_holds(tmp_path: Path, stack: Stack) -> None:
    stack.servicer.block_steps = True
    arm = make_arm(tmp_path)
    lines: list[str] = []
    runner = make_runner(arm, stack.client(timeout_s=1.0), Operator(""), lines, max_steps=40)

    (result,) = runner.run("stack the cubes")

    assert result.status == DEADLINE_MISSED and result.steps == 4
    assert len(arm.sent) == 5 and np.allclose(arm.goal, positions_of(arm.sent[-1]))
    assert any("holding the current position" in line for line in lines)
    assert stack.servicer.ends == []


def test_joint_motion_limit_clamps_a_large_action(tmp_path: Path, stack: Stack) -> None:
    def lunge(state: np.ndarray) -> np.ndarray:
        target = state.copy()
        target[0] += 90.0  # shoulder_pan
        target[2] -= 120.0  # elbow_flex
        return np.stack([target] * 3).astype(np.float32)

    stack.servicer.chunk_fn = lunge
    arm = make_arm(tmp_path)
    positions: list[np.ndarray] = []
    arm.on_send = lambda a: positions.append(a.position.copy())
    runner = make_runner(arm, stack.client(), Operator("", "n"), [], max_steps=6, max_joint_step_deg=5.0)

    (result,) = runner.run("push the box")

    assert result.status == COMPLETED and result.clamped_steps == 6
    first = positions_of(arm.sent[0])
    assert first[0] == pytest.approx(START_POSITIONS[0] + 5.0)
    assert first[2] == pytest.approx(START_POSITIONS[2] - 5.0)
    assert np.allclose(first[[1, 3, 4, 5]], START_POSITIONS[[1, 3, 4, 5]])
    for sent, pos in zip(arm.sent, positions, strict=True):
        # never more than 5 degrees from where the arm was when this step read it
        assert np.max(np.abs(positions_of(sent) - pos)) <= 5.0 + 1e-6
    assert stack.servicer.ends == [("ep-1", gateway_pb2.EPISODE_OUTCOME_FAILURE)]


def test_nothing_moves_unless_connected_and_calibrated(tmp_path: Path, stack: Stack) -> None:
    uncalibrated = make_arm(tmp_path, calibrated=False)
    runner = make_runner(uncalibrated, stack.client(), Operator(""), [])
    with pytest.raises(RobotNotReadyError, match="lerobot-calibrate"):
        runner.run("pick up the cube")
    disconnected = make_arm(tmp_path, connect=False)
    runner = make_runner(disconnected, stack.client(), Operator(""), [])
    with pytest.raises(RobotNotReadyError, match="not connected"):
        runner.run_episode("pick up the cube")
    assert uncalibrated.sent == [] and disconnected.sent == [] and stack.servicer.starts == []


def test_dry_run_reads_and_prints_but_never_moves(tmp_path: Path, stack: Stack) -> None:
    arm = make_arm(tmp_path)
    lines: list[str] = []
    runner = make_runner(arm, stack.client(), Operator(""), lines, max_steps=6, dry_run=True)

    (result,) = runner.run("open the drawer")

    assert result.status == COMPLETED and result.steps == 6 and arm.sent == []
    printed = [line for line in lines if line.startswith("[dry run] step")]
    assert len(printed) == 6 and "shoulder_pan=" in printed[0]
    assert arm.observations >= 6 and arm.cameras["front"].reads >= 6
    assert stack.servicer.ends == [] and result.recorded is False


def test_ctrl_c_stops_holds_asks_and_can_disable_torque(tmp_path: Path, stack: Stack) -> None:
    arm = make_arm(tmp_path)
    operator = Operator("", "n")
    lines: list[str] = []
    runner = make_runner(arm, stack.client(), operator, lines, max_steps=40, disable_torque_on_stop=True)
    arm.on_send = lambda a: runner.request_stop() if len(a.sent) == 3 else None

    results = runner.run("stack the cubes", episodes=2)

    assert [r.status for r in results] == [STOPPED] and results[0].steps == 3
    assert len(arm.sent) == 3 and arm.bus.torque is False
    assert stack.servicer.ends == [("ep-1", gateway_pb2.EPISODE_OUTCOME_FAILURE)]


def test_ctrl_c_in_an_episode_finishes_the_step_then_holds(tmp_path: Path, stack: Stack) -> None:
    arm = make_arm(tmp_path)
    operator = Operator("", "y")
    lines: list[str] = []
    runner = make_runner(arm, stack.client(), operator, lines, max_steps=40)
    arm.on_send = lambda a: signal.raise_signal(signal.SIGINT) if len(a.sent) == 5 else None
    before = signal.getsignal(signal.SIGINT)
    with stop_on_sigint(runner):
        results = runner.run("stack the cubes", episodes=2)
        assert not runner.in_episode
        with pytest.raises(KeyboardInterrupt):  # outside an episode Ctrl-C interrupts at once
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
    assert [(r.status, r.steps) for r in results] == [(STOPPED, 5)]
    # the fifth action completed, then one hold at the current position; torque stays on
    assert len(arm.sent) == 6 and np.allclose(arm.goal, positions_of(arm.sent[-1])) and arm.bus.torque
    assert any("holding the current position" in line for line in lines)
    assert stack.servicer.ends == [("ep-1", gateway_pb2.EPISODE_OUTCOME_SUCCESS)]


@pytest.mark.parametrize(
    ("info", "match"),
    [
        (dict(action_dim=7, state_dim=6, cameras=["front", "wrist"]), "outputs 7 actions"),
        (dict(action_dim=6, state_dim=8, cameras=["front", "wrist"]), "8-dim state"),
        (dict(action_dim=6, state_dim=6, cameras=["image", "wrist_image"]), "--cameras"),
    ],
)
def test_incompatible_policy_is_refused_before_anything_moves(
    info: dict, match: str, tmp_path: Path, stack: Stack
) -> None:
    stack.servicer.info = tensor_pb2.BackboneInfo(backbone_id="other", **info)
    arm = make_arm(tmp_path)
    runner = make_runner(arm, stack.client(), Operator(""), [])
    with pytest.raises(IncompatiblePolicyError, match=match):
        runner.run("pick up the cube")
    assert stack.servicer.starts == [] and arm.sent == []


def test_compatible_policy_sets_the_image_size(tmp_path: Path, stack: Stack) -> None:
    stack.servicer.info = tensor_pb2.BackboneInfo(
        action_dim=6, state_dim=6, cameras=["front", "wrist"], image_height=20, image_width=20
    )
    arm = make_arm(tmp_path)
    lines: list[str] = []
    (result,) = make_runner(arm, stack.client(), Operator("", "s"), lines, max_steps=2).run(
        "pick up the cube"
    )
    obs, _ = stack.servicer.starts[0]
    assert {k: v.shape for k, v in obs.images.items()} == {"front": (20, 20, 3), "wrist": (20, 20, 3)}
    assert result.status == COMPLETED and result.success is None and stack.servicer.ends == []
    assert "Outcome not recorded." in lines


def test_malformed_chunk_holds(tmp_path: Path, stack: Stack) -> None:
    stack.servicer.chunk_fn = lambda state: np.zeros((2, 7), dtype=np.float32)
    arm = make_arm(tmp_path)
    (result,) = make_runner(arm, stack.client(), Operator(""), [], max_steps=5).run("x")
    assert result.status == GATEWAY_ERROR and "[2, 7]" in result.message and arm.sent == []


# ---------------------------------------------------------------------------------------------------------
# The `att robot` command
# ---------------------------------------------------------------------------------------------------------
def parse_robot_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="att")
    robot_cli.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["robot", *argv])


def test_cli_parses_into_configs(tmp_path: Path) -> None:
    args = parse_robot_args(
        [
            "--port",
            "/dev/ttyACM0",
            "--robot-id",
            "arm",
            "--cameras",
            "front=0",
            "wrist=2:320x240",
            "--instruction",
            "pick up the cube",
            "--episodes",
            "3",
            "--gateway",
            "10.0.0.2:50051",
            "--fps",
            "15",
            "--max-steps",
            "100",
            "--max-joint-step-deg",
            "3",
            "--dry-run",
        ]
    )
    config = robot_cli.config_from_args(args)
    assert config.hardware.port == "/dev/ttyACM0" and [c.name for c in config.hardware.cameras] == [
        "front",
        "wrist",
    ]
    assert config.hardware.cameras[1].width == 320
    assert (config.loop.fps, config.loop.max_steps, config.loop.max_joint_step_deg) == (15.0, 100, 3.0)
    assert config.loop.dry_run and config.episodes == 3 and config.gateway == "10.0.0.2:50051"
    assert args.func is robot_cli.main


def test_cli_runs_a_dry_run_episode_end_to_end(
    tmp_path: Path, stack: Stack, capsys: pytest.CaptureFixture
) -> None:
    arm = make_arm(tmp_path, connect=False)
    args = parse_robot_args(
        [
            "--port",
            "/dev/ttyACM0",
            "--robot-id",
            "arm",
            "--cameras",
            "front=0",
            "--instruction",
            "pick",
            "--gateway",
            stack.target,
            "--max-steps",
            "3",
            "--fps",
            "1000",
            "--dry-run",
            "--no-confirm",
        ]
    )
    code = robot_cli.run(robot_cli.config_from_args(args), robot_factory=lambda hw: arm, ask=Operator())
    out = capsys.readouterr().out
    assert code == 0 and arm.sent == [] and out.count("[dry run] step") == 3
    assert not arm.is_connected  # disconnected on the way out


# ---------------------------------------------------------------------------------------------------------
# The same loop against the real gateway, router and scoring services (synthetic embedding / policy peers)
# ---------------------------------------------------------------------------------------------------------
ROBOT_BACKBONE = SyntheticBackbone(
    cameras=("front", "wrist"), image_shape=(24, 32), state_dim=6, action_dim=6, chunk_length=4
)
# The synthetic bundle depends only on the embedding sizes: shared with the other service tests' cache.
CACHE = cache_dir()
ACT_INSTRUCTION = "put the red cube in the bowl"
ABSTAIN_INSTRUCTION = "hand me the dragon"


@dataclass
class RealStack:
    target: str
    gateway: Any  # services.gateway.server.GatewayServer
    policy: Any  # SyntheticPeer
    stoppers: list[Callable[[], None]]


@pytest.fixture(scope="module")
def robot_bundle(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, dict[int, tuple[np.ndarray, np.ndarray]]]:
    from detector import CalibrationBundle

    path = cached_synthetic_bundle(CACHE, ROBOT_BACKBONE)
    found = embeddings_by_decision(CalibrationBundle.load(path), ROBOT_BACKBONE)
    assert 0 in found and 2 in found, "the synthetic bundle must yield an Act and an Abstain embedding"
    return path, dict(found)


@pytest.fixture
def real_stack(robot_bundle: tuple[Path, dict], tmp_path: Path) -> Iterator[RealStack]:
    bundle, found = robot_bundle
    backbone = dataclasses.replace(
        ROBOT_BACKBONE, embeddings={ACT_INSTRUCTION: found[0], ABSTAIN_INSTRUCTION: found[2]}
    )
    chain = start_chain(backbone, bundle, episode_store=tmp_path / "episodes")
    stoppers: list[Callable[[], None]] = [chain.stop]
    try:
        yield RealStack(chain.target, chain.gateway, chain.policy, stoppers)
    finally:
        for stop in reversed(stoppers):
            stop()


def real_runner(
    stack: RealStack, arm: FakeArm, operator: Operator, lines: list[str], **loop: Any
) -> RobotRunner:
    gateway = GatewayClient(stack.target, timeout_s=10.0)
    stack.stoppers.append(gateway.close)
    clock = FakeClock()
    # no image_size: the runner adopts the gateway's (24x32) and resizes the 12x16 wrist frames
    return RobotRunner(
        arm,
        gateway,
        ControlLoopConfig(**loop),
        ask=operator,
        say=lines.append,
        sleep=clock.sleep,
        clock=clock.clock,
    )


def test_real_stack_act_stops_at_step_limit_with_clamped_moves(tmp_path: Path, real_stack: RealStack) -> None:
    arm = make_arm(tmp_path)
    positions: list[np.ndarray] = []
    arm.on_send = lambda a: positions.append(a.position.copy())
    lines: list[str] = []
    runner = real_runner(real_stack, arm, Operator("", "y"), lines, max_steps=9, max_joint_step_deg=4.0)

    (result,) = runner.run(ACT_INSTRUCTION)

    assert result.status == COMPLETED and result.decision == "act" and result.steps == 9
    assert len(arm.sent) == 9
    # the synthetic policy asks for all joints at 0 (gripper -1): far from START, so every step is clamped
    assert result.clamped_steps == 9
    for sent, pos in zip(arm.sent, positions, strict=True):
        assert np.max(np.abs(positions_of(sent) - pos)) <= 4.0 + 1e-6
    assert positions_of(arm.sent[0])[1] == pytest.approx(START_POSITIONS[1] + 4.0)  # shoulder_lift -40 -> -36
    # chunks of 4: the first from StartEpisode, then two Steps
    assert real_stack.policy.controls.calls["PredictChunk"] == 3
    assert result.recorded and len(list((tmp_path / "episodes").glob("*.npz"))) == 1


def test_real_stack_abstain_never_sends_an_action(tmp_path: Path, real_stack: RealStack) -> None:
    arm = make_arm(tmp_path)
    lines: list[str] = []
    runner = real_runner(real_stack, arm, Operator(""), lines, max_steps=20)

    (result,) = runner.run(ABSTAIN_INSTRUCTION)

    assert result.status == ABSTAINED and arm.sent == []
    assert real_stack.policy.controls.calls.get("PredictChunk", 0) == 0
    assert any(line.startswith("ABSTAIN") for line in lines)
    assert list((tmp_path / "episodes").glob("*.npz")) == []  # nothing recorded for an abstained episode


def test_real_gateway_dying_mid_episode_leaves_the_robot_holding(
    tmp_path: Path, real_stack: RealStack
) -> None:
    arm = make_arm(tmp_path)

    def kill_after_five(a: FakeArm) -> None:
        if len(a.sent) == 5:
            real_stack.gateway.stop(None)

    arm.on_send = kill_after_five
    runner = real_runner(real_stack, arm, Operator(""), [], max_steps=40)

    (result,) = runner.run(ACT_INSTRUCTION, episodes=2)

    assert result.status == GATEWAY_ERROR and result.steps == 8
    assert len(arm.sent) == 9  # 8 actions + the hold
    held = positions_of(arm.sent[-1])
    for _ in range(3):
        arm.get_observation()
    assert np.allclose(arm.goal, held) and np.allclose(arm.position, held) and arm.bus.torque


def test_cli_without_the_arm_plugged_in_says_so(
    tmp_path: Path, stack: Stack, capsys: pytest.CaptureFixture
) -> None:
    calib = tmp_path / "my_follower.json"
    write_calibration(calib)
    args = parse_robot_args(
        [
            "--port",
            str(tmp_path / "ttyACM-missing"),
            "--calibration",
            str(calib),
            "--cameras",
            "front=0",
            "--instruction",
            "pick",
            "--gateway",
            stack.target,
            "--no-confirm",
        ]
    )
    code = robot_cli.run(robot_cli.config_from_args(args), ask=Operator())  # the real SO101Follower
    assert code == 2 and "Could not connect the robot" in capsys.readouterr().out
    assert stack.servicer.starts == []


# ---------------------------------------------------------------------------------------------------------
# The Table IV protocol: --mode / --regime tags, the robot's episode store, `att robot report STORE`
# ---------------------------------------------------------------------------------------------------------
class ScriptedPolicy(policy_pb2_grpc.PolicyServicer):
    """The policy service's double for baseline runs (no routing): chunks from the observed state."""

    def __init__(self) -> None:
        self.chunks: list[str] = []
        self.resets: list[str] = []

    def PredictChunk(self, request: Any, context: grpc.ServicerContext) -> Any:
        self.chunks.append(request.episode_id)
        obs = observation_from_proto(request.observation)
        return policy_pb2.PredictChunkResponse(actions=to_proto(small_moves(obs.state)))

    def Reset(self, request: Any, context: grpc.ServicerContext) -> Any:
        self.resets.append(request.episode_id)
        return policy_pb2.ResetResponse()

    def GetBackboneInfo(self, request: Any, context: grpc.ServicerContext) -> Any:
        context.abort(grpc.StatusCode.UNIMPLEMENTED, "no backbone info")


@pytest.fixture
def policy_service() -> Iterator[tuple[ScriptedPolicy, str]]:
    servicer = ScriptedPolicy()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    policy_pb2_grpc.add_PolicyServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield servicer, f"127.0.0.1:{port}"
    server.stop(None).wait()


def protocol_args(target: str, store: Path, *extra: str) -> list[str]:
    return [
        "--port",
        "/dev/ttyACM0",
        "--robot-id",
        "arm",
        "--cameras",
        "front=0",
        "--instruction",
        "pick up the cube",
        "--gateway",
        target,
        "--max-steps",
        "6",
        "--fps",
        "1000",
        "--no-confirm",
        "--store",
        str(store),
        *extra,
    ]


def stored(store: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (store / "episodes.jsonl").read_text().splitlines()]


def test_routed_run_tags_mode_and_regime_and_stores_every_episode(tmp_path: Path, stack: Stack) -> None:
    arm = make_arm(tmp_path, connect=False)
    args = parse_robot_args(
        protocol_args(stack.target, tmp_path / "store", "--regime", "partial", "--episodes", "2")
    )
    code = robot_cli.run(
        robot_cli.config_from_args(args), robot_factory=lambda hw: arm, ask=Operator("y", "n")
    )
    assert code == 0
    assert [tags for _, tags in stack.servicer.starts] == [
        {
            "client": "att-robot",
            "robot": "att_fake_arm",
            "robot_id": "test_arm",
            "mode": "routed",
            "regime": "partial",
        }
    ] * 2
    rows = stored(tmp_path / "store")
    assert [(r["mode"], r["regime"], r["trial"], r["success"]) for r in rows] == [
        ("routed", "partial", 1, True),
        ("routed", "partial", 2, False),
    ]
    for r in rows:
        assert r["decision"] == "act" and r["initial_decision"] == "act" and r["steps"] == 6
        assert r["task"] == "pick up the cube" and r["episode_id"].startswith("ep-")
        assert 0 < r["ttfa_s"] <= r["inference_s"] and 0 < r["model_s"] <= r["inference_s"]


def test_an_abstained_episode_is_stored_without_an_outcome_or_a_first_action(
    tmp_path: Path, stack: Stack
) -> None:
    stack.servicer.decision = "abstain"
    arm = make_arm(tmp_path, connect=False)
    args = parse_robot_args(protocol_args(stack.target, tmp_path / "store", "--regime", "full"))
    assert robot_cli.run(robot_cli.config_from_args(args), robot_factory=lambda hw: arm, ask=Operator()) == 0
    (row,) = stored(tmp_path / "store")
    assert (row["status"], row["decision"], row["success"], row["ttfa_s"], row["steps"]) == (
        "abstained",
        "abstain",
        None,
        None,
        0,
    )
    assert row["inference_s"] > 0 and arm.sent == []


def test_baseline_mode_runs_on_the_policy_service_alone(
    tmp_path: Path, stack: Stack, policy_service: tuple[ScriptedPolicy, str]
) -> None:
    policy, target = policy_service
    arm = make_arm(tmp_path, connect=False)
    args = parse_robot_args(
        protocol_args(
            stack.target, tmp_path / "store", "--mode", "baseline", "--policy", target, "--max-steps", "9"
        )
    )
    code = robot_cli.run(robot_cli.config_from_args(args), robot_factory=lambda hw: arm, ask=Operator("y"))
    assert code == 0 and len(arm.sent) == 9
    assert stack.servicer.starts == []  # the gateway never saw it
    assert len(policy.chunks) == 3 and len(set(policy.chunks)) == 1  # chunks of 4: first + two Steps
    assert policy.resets == policy.chunks[:1]  # freed at the end
    (row,) = stored(tmp_path / "store")
    assert (row["mode"], row["decision"], row["success"], row["steps"]) == ("baseline", "act", True, 9)


def test_protocol_flags_are_checked(capsys: pytest.CaptureFixture) -> None:
    for flag, value in (("--mode", "shadow"), ("--regime", "ood")):
        with pytest.raises(SystemExit):
            parse_robot_args(["--port", "p", "--robot-id", "a", "--instruction", "x", flag, value])
        assert f"argument {flag}: invalid choice: '{value}'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="policy must be HOST:PORT"):
        robot_cli.config_from_args(
            parse_robot_args(
                [
                    "--port",
                    "p",
                    "--robot-id",
                    "a",
                    "--instruction",
                    "x",
                    "--mode",
                    "baseline",
                    "--policy",
                    "x",
                ]
            )
        )
    assert robot_cli.main(parse_robot_args(["--robot-id", "a", "--instruction", "x"])) == 2  # --port missing


def episode(mode: str, regime: str, task: str, trial: int, success: bool | None, **kw: Any) -> RobotEpisode:
    decision = kw.pop("decision", "act")
    return RobotEpisode(
        mode=mode,
        regime=regime,
        task=task,
        trial=trial,
        status=kw.pop("status", "completed" if decision == "act" else "abstained"),
        decision=decision,
        initial_decision=kw.pop("initial_decision", decision),
        success=success,
        steps=kw.pop("steps", 10 if decision == "act" else 0),
        ttfa_s=kw.pop("ttfa_s", 0.5 if decision == "act" else None),
        inference_s=kw.pop("inference_s", 100.0 if decision == "act" else 2.0),
        model_s=kw.pop("model_s", 5.0),
    )


def test_report_builds_table_iv_per_regime(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    store = RobotEpisodeStore(tmp_path / "store")
    for e in [
        # ID, 2 tasks x 2 trials: baseline 3 of 4; routed 4 of 4, one through Think
        episode("baseline", "id", "a", 1, True, ttfa_s=0.4),
        episode("baseline", "id", "a", 2, False, ttfa_s=0.4),
        episode("baseline", "id", "b", 1, True, ttfa_s=0.4),
        episode("baseline", "id", "b", 2, True, ttfa_s=0.4),
        episode("routed", "id", "a", 1, True, ttfa_s=0.9),
        episode("routed", "id", "a", 2, True, ttfa_s=1.9, initial_decision="think"),
        episode("routed", "id", "b", 1, True, ttfa_s=0.9),
        episode("routed", "id", "b", 2, True, ttfa_s=0.9),
        # Fully OOD, 1 task x 2 trials: baseline fails both; routed abstains on both (one after Think)
        episode("baseline", "full", "c", 1, False, inference_s=200.0),
        episode("baseline", "full", "c", 2, True, inference_s=150.0),
        episode("routed", "full", "c", 1, None, decision="abstain", initial_decision="think"),
        episode("routed", "full", "c", 2, None, decision="abstain"),
        # a rerun replaces the earlier episode; an errored one counts apart; a skipped outcome is left out
        episode("routed", "full", "d", 1, None, decision="act", status="gateway_error", inference_s=1.0),
        episode("routed", "full", "e", 1, None, steps=3),
    ]:
        store.append(e)
    store.append(episode("baseline", "id", "a", 2, True, ttfa_s=0.4))  # rerun of (id, a, 2): now a success

    rows = build_report(store.episodes())
    assert [r.regime for r in rows] == ["id", "full"]
    id_row, full = rows
    assert id_row.baseline is not None and id_row.routed is not None
    assert (id_row.baseline.episodes, id_row.baseline.successes, id_row.baseline.sr_mean) == (4, 4, 100.0)
    assert id_row.routed.sr_mean == 100.0 and id_row.routed.sr_std == 0.0 and id_row.routed.trials == 2
    assert (id_row.routed.act, id_row.routed.act_through_think, id_row.routed.abstain) == (4, 1, 0)
    assert id_row.routed.prevented_failures == 0 and id_row.routed.paired_with_baseline == 4
    assert id_row.routed.ttfa_mean_s == pytest.approx(1.15) and id_row.ttfa_overhead_s == pytest.approx(0.75)
    assert full.baseline is not None and full.routed is not None
    assert full.baseline.sr_mean == 50.0 and full.baseline.sr_std == pytest.approx(70.71, abs=0.01)
    assert full.baseline.t_inf_mean_s == 175.0
    rs = full.routed
    assert (rs.episodes, rs.errored, rs.successes) == (3, 1, 0)  # c1, c2, d1; e1 (skipped outcome) left out
    assert (rs.abstain, rs.abstain_through_think, rs.act) == (2, 1, 1)
    assert (rs.prevented_failures, rs.abstain_on_baseline_success, rs.paired_with_baseline) == (1, 1, 2)
    assert rs.t_inf_mean_s == pytest.approx((2.0 + 2.0 + 100.0) / 3)  # the errored episode left out

    code = robot_cli.report_main(
        parse_robot_args(["report", str(tmp_path / "store"), "--out", str(tmp_path / "r")])
    )
    assert code == 0
    markdown = (tmp_path / "r" / "report.md").read_text()
    assert (
        "| ID | 100.0 ± 0.0 (n=4) | 100.0 | 0.400 | 100.0 ± 0.0 (n=4) | 0 of 0 | 4 (1) / 0 (0) |" in markdown
    )
    assert (
        "| Fully OOD | 50.0 ± 70.7 (n=2) | 175.0 |" in markdown and "| 1 of 2 | 1 (0) / 2 (1) |" in markdown
    )
    assert "| Partially OOD | 36.7 | 190.3 | 50.0 | 11 | 78.2 |" in markdown  # the paper's row, for reference
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert [r["regime"] for r in report["rows"]] == ["id", "full"] and report["paper"]["full"]["pf"] == 23
    assert "wrote" in capsys.readouterr().out


def test_report_of_a_bad_store_names_the_file_and_line(tmp_path: Path) -> None:
    store = tmp_path / "store"
    assert robot_cli.report_main(parse_robot_args(["report", str(store)])) == 2  # no store at all
    RobotEpisodeStore(store).append(episode("routed", "id", "a", 1, True))
    with (store / "episodes.jsonl").open("a") as handle:
        handle.write(json.dumps({"version": 1, "mode": "routed", "regime": "mars"}) + "\n")
    with pytest.raises(ValueError, match=r"episodes.jsonl line 2: "):
        list(RobotEpisodeStore(store).episodes())
    assert robot_cli.report_main(parse_robot_args(["report", str(store)])) == 2
