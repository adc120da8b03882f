"""The router's answer for an episode's first timestep (no gRPC here): what the router core decides and what the
gateway reads, in process or from the wire (``services.common.messages``: ``route_verdict_to_proto`` and
``route_verdict_from_proto``, the one conversion each way)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from detector.constants import Decision
from services.common.peers import PeerFailure
from services.common.think import ThinkTrace


@dataclass
class StageTimings:
    """Seconds per stage of one request (0 for a stage it did not run): a route fills score, route, think and
    total; the gateway's calls add embed and policy (att.v1.StageTimings)."""

    embed: float = 0.0
    score: float = 0.0
    route: float = 0.0
    think: float = 0.0
    policy: float = 0.0
    total: float = 0.0


@dataclass(frozen=True)
class RouteVerdict:
    """The router's decision and what it rests on; the vectors are float32, 1-D."""

    # ACT or ABSTAIN; THINK with observation_needed; None only from a router that said neither on the wire.
    decision: Decision | None
    initial_decision: Decision | None  # the MLP's, before Think; None when nothing was classified
    reason: str
    bundle_id: str = ""
    score_vector: np.ndarray | None = None
    score_vector_names: tuple[str, ...] = ()
    probabilities: np.ndarray | None = None
    detector_scores: np.ndarray | None = None
    detector_names: tuple[str, ...] = ()
    think: ThinkTrace = field(default_factory=ThinkTrace)
    timings: StageTimings = field(default_factory=StageTimings)
    # Set when a failure decided (e.g. scoring unavailable), not the detectors.
    failure: PeerFailure | None = None
    # Phase 1 of a two-phase Route said Think: the router needs the observation (ContinueRoute) to decide.
    observation_needed: bool = False
