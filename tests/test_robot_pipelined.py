"""The robot client's pipelined loop against the fake SO-101 arm and a scripted gateway on a real
gRPC server (loopback, port 0): the next chunk is asked in the background with the observation's timestep; a
gateway stall mid-chunk leaves the arm holding once the queue runs dry, and the late chunk's actions for
timesteps already executed are dropped, never replayed. Control ticks run on a fake clock."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from metrics_page import metrics_text
from test_robot_client import (
    START_POSITIONS,
    Operator,
    ScriptedGateway,
    make_arm,
    make_runner,
    parse_robot_args,
    positions_of,
)

from att_wire.client import GatewayClient
from att_wire.pb import gateway_pb2, gateway_pb2_grpc
from att_wire.tensors import to_proto
from clients.robot import cli as robot_cli
from clients.robot.config import ControlLoopConfig
from clients.robot.metrics import PipelineMetrics
from clients.robot.runner import COMPLETED, DEADLINE_MISSED, GATEWAY_ERROR

CHUNK = 8
STEP_DEG = 0.5  # joint 1 moves this much per timestep: the sent targets say which timestep they were for


def timed_chunk(from_timestep: int, chunk_no: int) -> np.ndarray:
    """Targets for timesteps from_timestep .. +CHUNK-1; joint 0 carries the chunk's number (0.01 deg each)."""
    t = np.arange(from_timestep, from_timestep + CHUNK, dtype=np.float64)
    rows = np.tile(START_POSITIONS, (CHUNK, 1))
    rows[:, 1] += STEP_DEG * t
    rows[:, 0] += 0.01 * chunk_no
    return rows.astype(np.float32)


class TimedGateway(ScriptedGateway):
    """Answers each Step with the chunk for its timestep; ``stall`` holds the first Step until released."""

    def __init__(self) -> None:
        super().__init__(chunk_fn=lambda state: timed_chunk(0, 0))
        self.timesteps: list[int] = []
        self.stall = threading.Event()
        self.stall.set()
        self.stalled = threading.Event()
        self.rtc_seen: list[tuple[bool, int]] = []  # (rtc, inference_delay_steps) of every Step
        self.refuse_rtc = False

    def Step(self, request: Any, context: grpc.ServicerContext) -> Any:
        self.rtc_seen.append((request.rtc, request.inference_delay_steps))
        if request.rtc and self.refuse_rtc:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION, "rtc: the policy cannot: no real-time chunking"
            )
        self.timesteps.append(request.timestep)
        if len(self.timesteps) == 1 and not self.stall.is_set():
            self.stalled.set()
            self.stall.wait(timeout=30)
        return gateway_pb2.StepResponse(
            actions=to_proto(timed_chunk(request.timestep, len(self.timesteps))),
            step_index=len(self.timesteps),
            actions_from_timestep=request.timestep,
        )


@pytest.fixture
def gateway() -> Iterator[tuple[TimedGateway, GatewayClient]]:
    servicer = TimedGateway()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    gateway_pb2_grpc.add_GatewayServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    client = GatewayClient(f"127.0.0.1:{port}", timeout_s=10.0)
    yield servicer, client
    servicer.stall.set()
    client.close()
    server.stop(None).wait()


def sent_timesteps(arm) -> list[int]:
    return [round((positions_of(a)[1] - START_POSITIONS[1]) / STEP_DEG) for a in arm.sent]


def chunk_numbers(arm) -> list[int]:
    return [round((positions_of(a)[0] - START_POSITIONS[0]) / 0.01) for a in arm.sent]


def test_a_gateway_stall_mid_chunk_holds_the_arm_and_never_replays_stale_actions(tmp_path: Path, gateway):
    servicer, client = gateway
    servicer.stall.clear()
    arm = make_arm(tmp_path)
    metrics = PipelineMetrics()
    runner = make_runner(
        arm,
        client,
        Operator("", "y"),
        [],
        max_steps=16,
        pipelined=True,
        chunk_threshold=0.5,
        max_joint_step_deg=30,
    )
    runner.metrics = metrics
    sends_while_dry: list[int] = []
    sleep = runner.sleep

    def tick_done(seconds: float) -> None:  # after each control tick
        sleep(seconds)
        pipe = runner.pipeline
        if pipe.in_flight and len(pipe.queue) == 0:  # the queue is dry: this tick held
            sends_while_dry.append(len(arm.sent))
            if pipe.stats.ticks_without_action >= 3 and not servicer.stall.is_set():
                # Three ticks held: the gateway answers, once the stalled Step has reached it (the fake clock's
                # ticks are instant, so the arm can run dry before the call is even on the server).
                assert servicer.stalled.wait(timeout=10)
                servicer.stall.set()
            if servicer.stall.is_set():
                assert pipe.wait(timeout_s=10)  # the chunk's arrival, taken by the next tick

    runner.sleep = tick_done
    (result,) = runner.run("stack the cubes")

    assert result.status == COMPLETED and result.steps == 16, result.message
    assert servicer.stalled.is_set() and servicer.timesteps[0] == 4  # asked with 4 of 8 queued, at timestep 4
    # The arm went on through timesteps 4-7 while the Step was stalled, then held: nothing was sent while dry.
    assert sends_while_dry[:3] == [8, 8, 8]
    # Every timestep once, in order: the stalled chunk's actions for 4-7 were dropped, its 8-11 executed.
    assert sent_timesteps(arm) == list(range(16))
    assert chunk_numbers(arm)[:12] == [0] * 8 + [1] * 4
    stats = runner.pipeline.stats
    assert stats.stale_actions_dropped >= 4 and stats.ticks_without_action >= 3
    assert servicer.timesteps == sorted(servicer.timesteps)
    text = metrics_text(metrics.serve(0))
    assert f"att_robot_ticks_without_action_total {float(stats.ticks_without_action)}" in text
    assert f"att_robot_action_queue_length_at_request_count {float(len(stats.queue_at_request))}" in text
    assert f"att_robot_chunk_age_on_arrival_seconds_count {float(len(stats.chunk_ages_s))}" in text
    assert (
        'att_robot_action_queue_length_at_request_bucket{le="4.0"} ' + f"{float(len(stats.queue_at_request))}"
        in text
    )


def test_a_step_that_misses_its_deadline_holds_as_in_the_synchronous_loop(tmp_path: Path, gateway):
    servicer, _ = gateway
    servicer.stall.clear()
    short = GatewayClient(gateway[1].target, timeout_s=0.5)
    arm = make_arm(tmp_path)
    runner = make_runner(arm, short, Operator(""), [], max_steps=40, pipelined=True, max_joint_step_deg=30)
    sleep = runner.sleep

    def tick_done(seconds: float) -> None:
        sleep(seconds)
        if runner.pipeline.in_flight and len(runner.pipeline.queue) == 0:
            runner.pipeline.wait(timeout_s=10)  # until the deadline fails the Step

    runner.sleep = tick_done
    try:
        (result,) = runner.run("stack the cubes")
    finally:
        short.close()
    assert result.status == DEADLINE_MISSED and result.steps == CHUNK, result.message
    assert sent_timesteps(arm)[:CHUNK] == list(range(CHUNK))
    assert np.allclose(arm.goal, positions_of(arm.sent[-1]))  # the hold: the last goal, nothing new


def test_pipelining_options_are_checked():
    with pytest.raises(ValueError, match="chunk_threshold: must be in"):
        ControlLoopConfig(pipelined=True, chunk_threshold=-0.1)
    with pytest.raises(ValueError, match="aggregate: must be one of"):
        ControlLoopConfig(pipelined=True, aggregate="conservative")


def test_cli_flags_reach_the_loop_and_the_metrics_port():
    base = ["--port", "/dev/ttyACM0", "--robot-id", "arm", "--instruction", "pick up the cube"]
    config = robot_cli.config_from_args(
        parse_robot_args(
            [
                *base,
                "--pipelined",
                "--chunk-threshold",
                "0.3",
                "--aggregate",
                "weighted",
                "--metrics-port",
                "0",
            ]
        )
    )
    assert (
        config.loop.pipelined and config.loop.chunk_threshold == 0.3 and config.loop.aggregate == "weighted"
    )
    assert config.metrics_port == 0
    plain = robot_cli.config_from_args(parse_robot_args(base))
    assert not plain.loop.pipelined and plain.metrics_port is None
    with pytest.raises(ValueError, match="chunk_threshold: must be in"):
        robot_cli.config_from_args(parse_robot_args([*base, "--pipelined", "--chunk-threshold", "3"]))


def test_rtc_steps_tell_the_gateway_the_delay_measured_and_a_refusal_ends_with_the_reason(
    tmp_path: Path, gateway
):
    servicer, client = gateway
    arm = make_arm(tmp_path)
    runner = make_runner(
        arm, client, Operator(""), [], max_steps=16, pipelined=True, rtc=True, max_joint_step_deg=30
    )
    sleep = runner.sleep

    def tick_done(seconds: float) -> None:  # each chunk arrives one tick after it was asked
        sleep(seconds)
        if runner.pipeline.in_flight:
            assert runner.pipeline.wait(timeout_s=10)

    runner.sleep = tick_done
    (result,) = runner.run("stack the cubes")
    assert result.status == COMPLETED and result.steps == 16, result.message
    # No chunk measured before the first Step; then one action ran while each was in flight.
    assert servicer.rtc_seen[0] == (True, 0) and set(servicer.rtc_seen[1:]) == {(True, 1)}
    assert sent_timesteps(arm) == list(range(16))

    servicer.refuse_rtc = True
    arm = make_arm(tmp_path / "again")
    runner = make_runner(
        arm, client, Operator(""), [], max_steps=16, pipelined=True, rtc=True, max_joint_step_deg=30
    )
    runner.sleep = tick_done
    (result,) = runner.run("stack the cubes")
    assert result.status == GATEWAY_ERROR
    assert "FAILED_PRECONDITION: rtc: the policy cannot: no real-time chunking" in result.message


def test_rtc_options_are_checked():
    with pytest.raises(ValueError, match="rtc: needs pipelining"):
        ControlLoopConfig(rtc=True)
    with pytest.raises(ValueError, match="rtc: the new chunk already continues the committed actions"):
        ControlLoopConfig(pipelined=True, rtc=True, aggregate="weighted")
    base = ["--port", "/dev/ttyACM0", "--robot-id", "arm", "--instruction", "pick up the cube"]
    assert robot_cli.config_from_args(parse_robot_args([*base, "--pipelined", "--rtc"])).loop.rtc
    with pytest.raises(ValueError, match="rtc: needs the gateway"):
        robot_cli.config_from_args(
            parse_robot_args([*base, "--pipelined", "--rtc", "--mode", "baseline", "--policy", "127.0.0.1:1"])
        )
