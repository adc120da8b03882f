"""Gateway servicer: StartEpisode / Step / EndEpisode / GetBackboneInfo, the robot controller's one API, with
its metrics and the conversions of the core's results to their answers."""

from __future__ import annotations

import functools
import logging
import math

import grpc
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from att_wire.frames import ENCODINGS
from att_wire.pb import gateway_pb2, gateway_pb2_grpc, tensor_pb2
from att_wire.tensors import to_proto
from detector.constants import Decision
from services.common.bundles import BundleMismatch, BundleMissing, NoBundle
from services.common.errors import handle_errors
from services.common.messages import decision_to_proto, floats, think_trace_to_proto, timings_to_proto
from services.common.observations import ObservationMetrics, observation_encoding
from services.common.peers import Deadline, failure_labels
from services.common.security import client_of, current_caller
from services.common.server import LATENCY_BUCKETS_S
from services.common.verdict import StageTimings
from services.gateway.core import Gateway
from services.gateway.errors import (
    DownstreamFailure,
    EpisodeNotFound,
    EpisodeStateError,
    PolicyFailure,
    TimestepOutOfOrder,
    TooManyEpisodes,
)
from services.gateway.frames import BundleFrames, encoding_mismatch
from services.gateway.monitoring import MonitorVerdict
from services.gateway.results import StartResult

logger = logging.getLogger(__name__)

STAGES = ("embed", "score", "route", "think", "policy", "total")
PEER_STATUS = {"unavailable": grpc.StatusCode.UNAVAILABLE, "deadline": grpc.StatusCode.DEADLINE_EXCEEDED}
ERRORS = {
    NoBundle: grpc.StatusCode.FAILED_PRECONDITION,  # collection mode: the message names the next command
    EpisodeNotFound: grpc.StatusCode.NOT_FOUND,
    EpisodeStateError: grpc.StatusCode.FAILED_PRECONDITION,
    TooManyEpisodes: grpc.StatusCode.RESOURCE_EXHAUSTED,
    TimestepOutOfOrder: grpc.StatusCode.OUT_OF_RANGE,
}
SHADOW_ERRORS = {
    BundleMissing: grpc.StatusCode.NOT_FOUND,
    BundleMismatch: grpc.StatusCode.FAILED_PRECONDITION,
}
OUTCOMES = {gateway_pb2.EPISODE_OUTCOME_SUCCESS: True, gateway_pb2.EPISODE_OUTCOME_FAILURE: False}
# The label values the gateway's metrics can take, each series exported at zero from startup (rate() and the
# dashboard work before the first episode). Failures: the gateway's peers, and those the router relays.
EPISODE_OUTCOMES = ("success", "failure", "abstained", "policy_failed", "monitor_stopped", "expired")
MONITOR_SIGNALS = ("gmm_fused", "knn_vision", "action_disagreement")
MONITOR_ACTIONS = ("log", "think", "stop")
# The monitor's standardised score (s - c) / sigma of its band: q (the alarm level) sits near 2 to 4.
MONITOR_SCORE_BUCKETS = (-2.0, -1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0)
THINK_RESOLUTIONS = (Decision.ACT, Decision.ABSTAIN)
SPECULATION_RESULTS = ("used", "discarded")
FAILSAFE_PEERS = ("embedding", "router", "policy", "scoring", "think")


def start_result_to_proto(result: StartResult) -> gateway_pb2.StartEpisodeResponse:
    response = gateway_pb2.StartEpisodeResponse(
        episode_id=result.episode_id,
        decision=decision_to_proto(result.decision),
        initial_decision=decision_to_proto(result.initial_decision),
        reason=result.reason,
        timings=timings_to_proto(result.timings),
    )
    verdict = result.verdict
    if verdict is not None:
        response.score_vector.extend(floats(verdict.score_vector))
        response.score_vector_names.extend(verdict.score_vector_names)
        response.probabilities.extend(floats(verdict.probabilities))
        response.detector_scores.extend(floats(verdict.detector_scores))
        response.detector_names.extend(verdict.detector_names)
        response.think.CopyFrom(think_trace_to_proto(verdict.think))
        response.bundle_id = verdict.bundle_id
    if result.first_chunk is not None:
        to_proto(result.first_chunk, out=response.first_chunk)
    response.monitored = result.monitored
    return response


def monitor_verdict_to_proto(verdict: MonitorVerdict) -> gateway_pb2.MonitorVerdict:
    stopped = verdict.stopped
    return gateway_pb2.MonitorVerdict(
        signal_names=verdict.signal_names,
        scores=verdict.scores,
        thresholds=verdict.thresholds,
        fired=verdict.fired,
        fired_signals=verdict.fired_signals,
        action=verdict.action,
        decision=decision_to_proto(Decision.ABSTAIN if stopped else Decision.ACT),
        reason=verdict.reason,
        progress=verdict.progress,
    )


class GatewayMetrics:
    def __init__(self, registry: CollectorRegistry):
        self.decisions = Counter(
            "att_decisions_total", "Final episode decisions.", ["decision"], registry=registry
        )
        self.initial_decisions = Counter(
            "att_initial_decisions_total",
            "The router MLP's first decisions (before Think).",
            ["decision"],
            registry=registry,
        )
        self.think = Counter(
            "att_think_resolutions_total", "How Think resolved.", ["resolution"], registry=registry
        )
        self.failsafe = Counter(
            "att_failsafe_abstains_total",
            "Abstains caused by an unavailable or late downstream service.",
            ["reason"],
            registry=registry,
        )
        self.stage = Histogram(
            "att_stage_duration_seconds",
            "Time per stage of gateway requests.",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.ttfa = Histogram(
            "att_time_to_first_action_seconds",
            "StartEpisode latency of acting episodes, up to the first chunk.",
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        self.episodes = Counter(
            "att_episodes_total",
            f"Closed episodes by outcome ({', '.join(EPISODE_OUTCOMES)}).",
            ["outcome"],
            registry=registry,
        )
        self.steps = Counter("att_steps_total", "Action chunks served by Step.", registry=registry)
        self.speculative = Counter(
            "att_speculative_first_chunks_total",
            "First chunks started together with Embed: used (the episode acted on it) or discarded.",
            ["result"],
            registry=registry,
        )
        self.frames = ObservationMetrics(registry).of("gateway")
        self.open = Gauge("att_open_episodes", "Episodes currently open.", registry=registry)
        # Per bundle, so that a promotion's effect on the abstain rate shows (deploy/grafana); "" = no bundle
        # decided (a fail-safe abstain before routing). Few series: one per bundle ever served by this process.
        self.bundle_decisions = Counter(
            "att_bundle_decisions_total",
            "Final episode decisions by the bundle that routed them.",
            ["bundle_id", "decision"],
            registry=registry,
        )
        self.bundle_episodes = Counter(
            "att_bundle_episodes_total",
            f"Closed episodes by the bundle that routed them and outcome ({', '.join(EPISODE_OUTCOMES)}).",
            ["bundle_id", "outcome"],
            registry=registry,
        )
        self.monitor_alarms = Counter(
            "att_monitor_alarms_total",
            "Run-time monitor alarms, by the signal that fired (one per fired signal) and what the gateway did.",
            ["signal", "action"],
            registry=registry,
        )
        # Episodes whose frames are not the kind (raw / jpeg / png) the serving bundle was calibrated on.
        self.encoding_mismatches = Counter(
            "att_encoding_mismatch_total",
            "Episodes whose camera frames differ in encoding from the frames the routing bundle was calibrated "
            "on (its manifest's frame_encoding; raw, jpeg or png, a JPEG's quality not told apart).",
            ["bundle_encoding", "episode_encoding"],
            registry=registry,
        )
        self.monitor_score = Histogram(
            "att_monitor_score",
            "The run-time monitor's standardised score per Step, by signal ((s - c) / sigma of its band).",
            ["signal"],
            buckets=MONITOR_SCORE_BUCKETS,
            registry=registry,
        )

        # labels() takes a lock and builds a key per call; every request asks for the same few children.
        self.stage_of = functools.cache(self.stage.labels)
        self.decision_of = functools.cache(self.decisions.labels)
        self.initial_decision_of = functools.cache(self.initial_decisions.labels)
        self.episodes_of = functools.cache(self.episodes.labels)
        for decision in Decision:
            self.decision_of(decision.label)
            self.initial_decision_of(decision.label)
        for resolution in THINK_RESOLUTIONS:
            self.think.labels(resolution.label)
        for reason in failure_labels(FAILSAFE_PEERS):
            self.failsafe.labels(reason)
        for stage in STAGES:
            self.stage_of(stage)
        for outcome in EPISODE_OUTCOMES:
            self.episodes_of(outcome)
        for speculation in SPECULATION_RESULTS:
            self.speculative.labels(speculation)
        for signal in MONITOR_SIGNALS:
            self.monitor_score.labels(signal)
            for action in MONITOR_ACTIONS:
                self.monitor_alarms.labels(signal, action)
        for bundle_kind in ENCODINGS:
            for episode_kind in ENCODINGS:
                if bundle_kind != episode_kind:
                    self.encoding_mismatches.labels(bundle_kind, episode_kind)

    def observe_monitor(self, verdict: MonitorVerdict) -> None:
        """One Step's monitor verdict: the standardised score of each signal, and an alarm's signals."""
        for name, value in zip(verdict.signal_names, verdict.standardised, strict=True):
            if math.isfinite(value):
                self.monitor_score.labels(name).observe(value)
        if verdict.fired:
            for name in verdict.fired_signals:
                self.monitor_alarms.labels(name, verdict.action).inc()

    def episode_closed(self, outcome: str, bundle_id: str) -> None:
        self.episodes_of(outcome).inc()
        self.bundle_episodes.labels(bundle_id, outcome).inc()

    def observe_stages(self, timings: StageTimings, stages: tuple[str, ...]) -> None:
        for stage in stages:
            seconds = getattr(timings, stage)
            if seconds:
                self.stage_of(stage).observe(seconds)


def _token_owner() -> str | None:
    """With tokens on, the caller's token name: an episode is stepped and ended only by the token that started
    it. Without tokens, None (anyone who may reach the port may reach every episode, as before)."""
    caller = current_caller()
    return caller.client if caller is not None and caller.role is not None else None


class GatewayServicer(gateway_pb2_grpc.GatewayServicer):
    """``bundle_frames``: what each routing bundle was calibrated on, to count episodes sent otherwise (None:
    not compared)."""

    def __init__(
        self,
        gateway: Gateway,
        metrics: GatewayMetrics,
        backbone_info: tensor_pb2.BackboneInfo,
        bundle_frames: BundleFrames | None = None,
    ):
        self.gateway = gateway
        self.metrics = metrics
        self.backbone_info = backbone_info
        self.bundle_frames = bundle_frames
        metrics.open.set_function(gateway.open_episodes)

    @handle_errors(extra=ERRORS)
    def StartEpisode(
        self, request: gateway_pb2.StartEpisodeRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.StartEpisodeResponse:
        if not request.HasField("observation"):
            raise ValueError("observation: required")
        try:
            result = self.gateway.start_episode(
                request.observation, request.tags, Deadline(context.time_remaining()), client_of(context)
            )
        except DownstreamFailure as exc:
            self.metrics.failsafe.labels(exc.error.failure.label).inc()
            context.abort(PEER_STATUS.get(exc.error.kind, grpc.StatusCode.UNAVAILABLE), str(exc))
        self.metrics.frames.received(request.observation)
        self._observe_start(result)
        self._compare_frames(request.observation, result)
        return start_result_to_proto(result)

    def _compare_frames(self, observation: tensor_pb2.Observation, result: StartResult) -> None:
        """Counts (and logs) an episode whose frames are not the kind its bundle was calibrated on."""
        if self.bundle_frames is None or result.verdict is None or not result.verdict.bundle_id:
            return
        bundle_id = result.verdict.bundle_id
        episode = observation_encoding(observation)  # start_episode has checked the frames already
        mismatch = encoding_mismatch(self.bundle_frames.encoding_of(bundle_id), episode)
        if mismatch is None:
            return
        self.metrics.encoding_mismatches.labels(*mismatch).inc()
        logger.warning(
            "episode %s: %s frames, but bundle %s was calibrated on %s frames (its scores may be off; calibrate "
            "on frames sent as this client sends them)",
            result.episode_id,
            mismatch[1],
            bundle_id,
            mismatch[0],
        )

    def _observe_start(self, result: StartResult) -> None:
        m = self.metrics
        m.decision_of(result.decision.label).inc()
        m.bundle_decisions.labels(
            result.verdict.bundle_id if result.verdict else "", result.decision.label
        ).inc()
        if result.initial_decision is not None:
            m.initial_decision_of(result.initial_decision.label).inc()
        if result.failure is not None:
            m.failsafe.labels(result.failure.label).inc()
        if result.verdict is not None and result.verdict.think.ran:
            resolution = (
                Decision.ACT if result.verdict.think.decision_after is Decision.ACT else Decision.ABSTAIN
            )
            m.think.labels(resolution.label).inc()
        m.observe_stages(result.timings, STAGES)
        if result.decision is Decision.ACT:
            m.ttfa.observe(result.timings.total)
        if result.speculation:
            m.speculative.labels(result.speculation).inc()

    @handle_errors(extra=ERRORS)
    def Step(
        self, request: gateway_pb2.StepRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.StepResponse:
        if not request.HasField("observation"):
            raise ValueError("observation: required")
        try:
            result = self.gateway.step(
                request.episode_id,
                request.observation,
                Deadline(context.time_remaining()),
                _token_owner(),
                timestep=request.timestep if request.HasField("timestep") else None,
                rtc=request.rtc,
                inference_delay_steps=int(request.inference_delay_steps),
            )
        except PolicyFailure as exc:
            context.abort(PEER_STATUS.get(exc.error.kind, grpc.StatusCode.INTERNAL), f"policy failed: {exc}")
        self.metrics.steps.inc()
        self.metrics.frames.received(request.observation)
        self.metrics.observe_stages(result.timings, ("policy",))
        response = gateway_pb2.StepResponse(
            timings=timings_to_proto(result.timings), step_index=result.step_index
        )
        if result.actions is not None:
            to_proto(result.actions, out=response.actions)
        if result.actions_from_timestep is not None:
            response.actions_from_timestep = result.actions_from_timestep
        if result.monitor is not None:
            self.metrics.observe_monitor(result.monitor)
            response.monitor.CopyFrom(monitor_verdict_to_proto(result.monitor))
        return response

    @handle_errors(extra=ERRORS)
    def EndEpisode(
        self, request: gateway_pb2.EndEpisodeRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.EndEpisodeResponse:
        if request.outcome not in OUTCOMES and request.outcome != gateway_pb2.EPISODE_OUTCOME_UNSPECIFIED:
            raise ValueError(f"outcome: unknown value {request.outcome}")
        result = self.gateway.end_episode(
            request.episode_id,
            OUTCOMES.get(request.outcome),
            Deadline(context.time_remaining()),
            _token_owner(),
        )
        return gateway_pb2.EndEpisodeResponse(
            recorded=result.recorded,
            decision=decision_to_proto(result.decision),
            timings=timings_to_proto(result.timings),
            reason=result.reason,
            steps=result.steps,
        )

    @handle_errors(extra=SHADOW_ERRORS)
    def ShadowBundle(
        self, request: gateway_pb2.ShadowBundleRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.ShadowBundleResponse:
        if self.gateway.shadow is None:
            context.abort(grpc.StatusCode.UNIMPLEMENTED, "shadow mode is not available in this gateway")
        bundle_id = self.gateway.shadow.set(request.name)
        message = f"shadowing {bundle_id} beside the bundle in service" if bundle_id else "shadow mode off"
        return gateway_pb2.ShadowBundleResponse(bundle_id=bundle_id, message=message)

    @handle_errors()
    def GetBackboneInfo(
        self, request: tensor_pb2.GetBackboneInfoRequest, context: grpc.ServicerContext
    ) -> tensor_pb2.BackboneInfo:
        return self.backbone_info
