"""The clients on a run-time monitor stop: the robot holds, the sim records it, Table III counts it."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from test_robot_client import Operator, ScriptedGateway, Stack, make_arm, make_runner, positions_of

from att_wire.client import MonitorStopped
from att_wire.pb import gateway_pb2, gateway_pb2_grpc, tensor_pb2
from clients.robot.runner import MONITOR_STOPPED
from clients.sim.records import EpisodeRecord, EpisodeSpec, record_for
from clients.sim.report import build_report, to_csv_rows, to_markdown
from clients.sim.worker import monitor_stopped


class MonitoredGateway(ScriptedGateway):
    """The scripted gateway whose monitor stops the episode at its second Step."""

    def Step(self, request: Any, context: grpc.ServicerContext) -> Any:
        if len(self.steps) < 1:
            return super().Step(request, context)
        self.steps.append((request.episode_id, None))
        return gateway_pb2.StepResponse(
            step_index=len(self.steps),
            monitor=gateway_pb2.MonitorVerdict(
                signal_names=["gmm_fused", "knn_vision"],
                scores=[9.0, 1.0],
                thresholds=[4.0, 2.0],
                fired=True,
                fired_signals=["gmm_fused"],
                action="stop",
                decision=tensor_pb2.DECISION_ABSTAIN,
                reason="monitor: monitor alarm (gmm_fused); on_alarm stop",
            ),
        )


@pytest.fixture
def monitored() -> Iterator[Stack]:
    servicer = MonitoredGateway()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    gateway_pb2_grpc.add_GatewayServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    s = Stack(servicer, server, f"127.0.0.1:{port}")
    yield s
    for c in s.clients:
        c.close()
    server.stop(None).wait()


def test_the_robot_holds_position_when_the_monitor_stops_the_episode(
    tmp_path: Path, monitored: Stack
) -> None:
    stack = monitored
    arm = make_arm(tmp_path)
    operator = Operator("y")
    lines: list[str] = []
    runner = make_runner(
        arm, stack.client(timeout_s=5.0), operator, lines, max_steps=40, max_joint_step_deg=30.0
    )

    (result,) = runner.run("stack the cubes")

    # The first chunk (4 actions) and the first Step's chunk (4) ran; the second Step stopped it: a hold.
    assert result.status == MONITOR_STOPPED and result.steps == 8 and result.decision == "abstain"
    assert "gmm_fused" in result.reason and "Step 2" in result.message
    assert len(arm.sent) == 9 and np.allclose(arm.goal, positions_of(arm.sent[-1]))
    assert any("holding the current position" in line for line in lines)
    # Closed on the gateway, and no outcome asked of the operator (a stopped episode abstained).
    assert [e[0] for e in stack.servicer.ends] == ["ep-1"]
    assert all("succeed" not in p for p in operator.prompts) and not result.recorded


def _record(mode: str, init: int, success: bool, stop_at: int = 0) -> EpisodeRecord:
    spec = EpisodeSpec("libero_goal", "base", 0, init, 0, mode)
    rec = record_for(spec, success=success, decision="act", initial_decision="act", steps=100, max_steps=300)
    rec.inference_s, rec.ttfa_s = 10.0, 0.5
    if stop_at:
        stopped = MonitorStopped(rec.episode_id, stop_at, {"reason": "monitor: alarm"})
        rec.steps = 60
        monitor_stopped(rec, stopped, rec.max_steps)
    return rec


def test_the_sim_records_a_monitor_stop_and_table_iii_counts_it() -> None:
    records = [
        _record("baseline", 0, success=False),
        _record("baseline", 1, success=True),
        _record("baseline", 2, success=False),
        _record("routed", 0, success=False, stop_at=3),  # a failure caught
        _record("routed", 1, success=False, stop_at=5),  # a success stopped
        _record("routed", 2, success=False),
    ]
    stopped = records[3]
    assert (
        stopped.monitor_stop_step == 3 and stopped.monitor_stop_env_step == 60 and stopped.saved_steps == 240
    )
    assert not stopped.success and stopped.decision == "act" and stopped.monitor_reason == "monitor: alarm"
    (row,) = build_report(records)
    m = row.routed
    assert m is not None
    assert (m.monitor_stopped, m.monitor_failures_caught, m.monitor_successes_stopped) == (2, 1, 1)
    assert m.monitor_steps_saved == 480 and m.steps_saved == 0  # monitor stops are not start-time abstentions
    text = to_markdown([row])
    assert "### Run-time monitor" in text and "| Goal | base | 2 | 1 | 1 | 480 |" in text
    (csv_row,) = to_csv_rows([row])
    assert csv_row["monitor_stopped"] == 2 and csv_row["monitor_failures_caught"] == 1
    assert "Run-time monitor" not in to_markdown(build_report(records[:3] + records[5:]))
