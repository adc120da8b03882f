"""What the gateway's calls answer (no gRPC): the servicer turns each into its response message."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.constants import Decision
from services.common.peers import PeerFailure
from services.common.verdict import RouteVerdict, StageTimings
from services.gateway.monitoring import MonitorVerdict


@dataclass
class StartResult:
    episode_id: str
    decision: Decision  # ACT or ABSTAIN
    initial_decision: Decision | None
    reason: str
    verdict: RouteVerdict | None  # None when no verdict came (embedding or router failed)
    first_chunk: np.ndarray | None
    timings: StageTimings
    failure: PeerFailure | None = None  # embedding unavailable, policy deadline, ... when a failure decided
    # The speculative first chunk: "" (none started), "used" (it is first_chunk), "discarded".
    speculation: str = ""
    monitored: bool = False  # the run-time monitor watches its Steps


@dataclass
class StepResult:
    actions: np.ndarray | None  # None when the monitor stopped the episode at this Step
    step_index: int
    timings: StageTimings
    monitor: MonitorVerdict | None = None
    actions_from_timestep: int | None = None  # actions[i] is for this timestep + i (when the request had one)


@dataclass
class EndResult:
    recorded: bool
    decision: Decision
    reason: str
    steps: int
    outcome: str  # success | failure | abstained | policy_failed | monitor_stopped
    timings: StageTimings
