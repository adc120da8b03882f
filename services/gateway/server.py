"""Gateway servicer: StartEpisode / Step / EndEpisode / GetBackboneInfo, the robot controller's one API."""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from att_wire.channel import create_channel
from att_wire.observation import DEFAULT_MAX_INSTRUCTION_CHARS, ObservationSpec
from att_wire.pb import (
    embedding_pb2,
    embedding_pb2_grpc,
    gateway_pb2,
    gateway_pb2_grpc,
    policy_pb2,
    policy_pb2_grpc,
    router_pb2,
    router_pb2_grpc,
    scoring_pb2,
    tensor_pb2,
)
from att_wire.services import (
    EMBEDDING_SERVICE,
    GATEWAY_SERVICE,
    IDEMPOTENT,
    ROUTER_SERVICE,
    SERVICE_BY_ROLE,
)
from att_wire.tensors import from_proto, to_proto
from services.common.errors import handle_errors
from services.common.grpc_peers import call_peer, peer_error
from services.common.peers import Deadline, PeerError, no_time_left
from services.common.server import (
    LATENCY_BUCKETS_S,
    ServerConfig,
    ServerHandle,
    build_server,
    serve_forever,
)
from services.gateway.core import (
    DECISION_NAMES,
    DownstreamFailure,
    EpisodeNotFound,
    EpisodeStateError,
    Gateway,
    GatewaySettings,
    PolicyFailure,
    TooManyEpisodes,
)
from services.gateway.store import EpisodeStore
from services.router.core import (
    AlreadyRouted,
    NoThinkPending,
    RouteResult,
    RouterSettings,
)
from services.router.embedded import EmbeddedRouter, embedded_router
from services.scoring.core import BundleExpectation

logger = logging.getLogger(__name__)

SERVICE_NAME = GATEWAY_SERVICE
PEER_STATUS = {"unavailable": grpc.StatusCode.UNAVAILABLE, "deadline": grpc.StatusCode.DEADLINE_EXCEEDED}
ERRORS = {
    EpisodeNotFound: grpc.StatusCode.NOT_FOUND,
    EpisodeStateError: grpc.StatusCode.FAILED_PRECONDITION,
    TooManyEpisodes: grpc.StatusCode.RESOURCE_EXHAUSTED,
}
OUTCOMES = {gateway_pb2.EPISODE_OUTCOME_SUCCESS: True, gateway_pb2.EPISODE_OUTCOME_FAILURE: False}


@dataclass
class GatewayServiceConfig:
    """The gateway: its four peers, their deadlines, the episode table, the episode store, where to listen."""

    embedding_target: str = field(default="127.0.0.1:50052", metadata={"help": "embedding service host:port"})
    router_target: str = field(
        default="127.0.0.1:50054",
        metadata={"help": "router service host:port (unused with route_in_process)"},
    )
    route_in_process: bool = field(
        default=False,
        metadata={
            "help": "route with a router core in this process, on --bundle (scoring, MLP; Think still calls the "
            "embedding service), instead of calling the router service: the gateway->router and router->scoring "
            "hops go. The gateway then also serves att.v1.Router (ReloadBundle, GetBundleInfo) and exports the "
            "router's and the score metrics"
        },
    )
    bundle: str = field(
        default="", metadata={"help": "calibration bundle path, for route_in_process (required then)"}
    )
    think_timeout_s: float = field(
        default=120.0, metadata={"help": "deadline of a Think call with route_in_process, seconds"}
    )
    think_max_new_tokens: int = field(
        default=0, metadata={"help": "Think generation cap with route_in_process; 0 = the server's default"}
    )
    policy_target: str = field(default="127.0.0.1:50055", metadata={"help": "policy service host:port"})
    scoring_target: str = field(
        default="", metadata={"help": "scoring service host:port; only to wait for it at startup (optional)"}
    )
    embed_timeout_s: float = field(default=30.0, metadata={"help": "deadline of an Embed call, seconds"})
    route_timeout_s: float = field(
        default=180.0, metadata={"help": "deadline of a Route call (scoring, MLP and any Think), seconds"}
    )
    policy_timeout_s: float = field(
        default=60.0, metadata={"help": "deadline of a PredictChunk call, seconds"}
    )
    reset_timeout_s: float = field(default=5.0, metadata={"help": "deadline of a policy Reset call, seconds"})
    on_downstream_failure: str = field(
        default="abstain",
        metadata={
            "help": "at StartEpisode: 'abstain' (answer Abstain with the reason) or 'error' (fail the RPC)"
        },
    )
    episode_ttl_s: float = field(default=600.0, metadata={"help": "an episode idle this long expires"})
    ended_ttl_s: float = field(
        default=600.0, metadata={"help": "ended episodes are remembered this long (then NOT_FOUND)"}
    )
    max_episodes: int = field(default=10_000, metadata={"help": "open episodes at most"})
    chunk_length: int = field(
        default=0, metadata={"help": "actions per chunk asked of the policy; 0 = its own"}
    )
    act_with_enriched_instruction: bool = field(
        default=True,
        metadata={"help": "after Think resolves to Act, run the policy on the enriched instruction"},
    )
    answer_margin_s: float = field(
        default=0.1,
        metadata={"help": "seconds kept from the caller's deadline to answer Abstain if a peer hangs"},
    )
    speculative_first_chunk: bool = field(
        default=False,
        metadata={
            "help": "start the first PredictChunk together with Embed (its chunk is returned only on Act; on "
            "Abstain it is dropped and the policy's episode Reset); off by itself when the policy is served by "
            "the embedding service (its first chunk reuses Embed's vision pass, so it must come after Embed)"
        },
    )
    episode_store: str = field(
        default="", metadata={"help": "directory of the append-only episode store; empty = do not record"}
    )
    max_instruction_chars: int = field(
        default=DEFAULT_MAX_INSTRUCTION_CHARS, metadata={"help": "longest instruction accepted"}
    )
    startup_timeout_s: float = field(
        default=900.0, metadata={"help": "how long to wait for the peers to be SERVING at startup, seconds"}
    )
    # Each request waits on its peers (a Think may take seconds), so more threads than ServerConfig's default.
    server: ServerConfig = field(
        default_factory=lambda: ServerConfig(max_workers=64), metadata={"help": "gRPC server"}
    )

    def __post_init__(self) -> None:
        required = ("embedding_target", "policy_target") + (
            () if self.route_in_process else ("router_target",)
        )
        for name in required:
            if not getattr(self, name):
                raise ValueError(f"{name}: must not be empty")
        if self.route_in_process and not self.bundle:
            raise ValueError("bundle: a calibration bundle path is required with route_in_process")
        if self.think_max_new_tokens < 0:
            raise ValueError(f"think_max_new_tokens: must be >= 0, got {self.think_max_new_tokens}")
        for name in (
            "embed_timeout_s",
            "route_timeout_s",
            "policy_timeout_s",
            "reset_timeout_s",
            "episode_ttl_s",
            "ended_ttl_s",
            "startup_timeout_s",
            "think_timeout_s",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.on_downstream_failure not in ("abstain", "error"):
            raise ValueError(
                f"on_downstream_failure: must be 'abstain' or 'error', got {self.on_downstream_failure!r}"
            )
        if self.max_episodes < 1:
            raise ValueError(f"max_episodes: must be >= 1, got {self.max_episodes}")
        if self.chunk_length < 0:
            raise ValueError(f"chunk_length: must be >= 0, got {self.chunk_length}")
        if not 0 <= self.answer_margin_s < self.embed_timeout_s:
            raise ValueError(f"answer_margin_s: must be in [0, embed_timeout_s), got {self.answer_margin_s}")
        if self.max_instruction_chars < 1:
            raise ValueError(f"max_instruction_chars: must be >= 1, got {self.max_instruction_chars}")


# ---- peers over gRPC ---------------------------------------------------------------------------------------
class GrpcEmbeddingPeer:
    def __init__(self, channel: grpc.Channel):
        self.stub = embedding_pb2_grpc.EmbeddingStub(channel)

    def embed(
        self, observation: tensor_pb2.Observation, episode_id: str, timeout_s: float
    ) -> tuple[np.ndarray, np.ndarray, str]:
        request = embedding_pb2.EmbedRequest(observations=[observation], episode_ids=[episode_id])
        return _embedded(call_peer("embedding", timeout_s, lambda t: self.stub.Embed(request, timeout=t)))

    def start_embed(
        self, observation: tensor_pb2.Observation, episode_id: str, timeout_s: float
    ) -> GrpcPendingEmbed:
        started = time.perf_counter()
        if timeout_s <= 0:
            return GrpcPendingEmbed(started, None, no_time_left("embedding"))
        request = embedding_pb2.EmbedRequest(observations=[observation], episode_ids=[episode_id])
        return GrpcPendingEmbed(started, self.stub.Embed.future(request, timeout=timeout_s), None)


class GrpcPendingEmbed:
    """An Embed future (services.gateway.core.PendingEmbed)."""

    def __init__(self, started: float, future: grpc.Future | None, failure: PeerError | None):
        self.started = started
        self.future = future
        self.failure = failure

    def result(self) -> tuple[np.ndarray, np.ndarray, str]:
        if self.future is None:
            raise self.failure or PeerError("embedding", "failed", "no call was made")
        try:
            return _embedded(self.future.result())
        except grpc.RpcError as exc:
            raise peer_error("embedding", exc) from None


def _embedded(response: embedding_pb2.EmbedResponse) -> tuple[np.ndarray, np.ndarray, str]:
    try:
        z_vis = from_proto(response.z_vis, "z_vis", dtype="float32", shape=(1, None), finite=True)
        z_text = from_proto(response.z_text, "z_text", dtype="float32", shape=(1, None), finite=True)
    except ValueError as exc:
        raise PeerError("embedding", "failed", f"malformed response: {exc}") from None
    return z_vis, z_text, response.backbone_id


class GrpcRouterPeer:
    def __init__(self, channel: grpc.Channel):
        self.stub = router_pb2_grpc.RouterStub(channel)

    def route(
        self,
        episode_id: str,
        observation: tensor_pb2.Observation | None,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        timeout_s: float,
    ) -> router_pb2.RouteResponse:
        request = router_pb2.RouteRequest(
            episode_id=episode_id, z_vis=to_proto(z_vis), z_text=to_proto(z_text)
        )
        if observation is not None:
            request.observation.CopyFrom(observation)
        return call_peer("router", timeout_s, lambda t: self.stub.Route(request, timeout=t))

    def continue_route(
        self, episode_id: str, observation: tensor_pb2.Observation, timeout_s: float
    ) -> router_pb2.RouteResponse:
        request = router_pb2.ContinueRouteRequest(episode_id=episode_id, observation=observation)
        return call_peer("router", timeout_s, lambda t: self.stub.ContinueRoute(request, timeout=t))


class InProcessRouterPeer:
    """The RouterPeer of ``route_in_process``: the router service's own servicer and core, in this process (so
    its decisions, Think orchestration and metrics are the router service's). Its failures become the PeerErrors
    the router service's statuses would, so the gateway abstains on them the same way."""

    def __init__(self, embedded: EmbeddedRouter):
        self.servicer = embedded.servicer
        self.router = embedded.router

    def _answer(
        self, first_phase: bool, timeout_s: float, decide: Callable[[], RouteResult]
    ) -> router_pb2.RouteResponse:
        if timeout_s <= 0:  # as call_peer: the caller's time is up, so nothing is decided for it
            raise no_time_left("router")
        try:
            result = decide()
        except PeerError:  # on_downstream_failure="error": scoring failed, and the gateway fails the call
            raise
        except (AlreadyRouted, NoThinkPending) as exc:
            raise PeerError("router", "failed", str(exc), code="FAILED_PRECONDITION") from None
        except ValueError as exc:
            raise PeerError("router", "invalid", str(exc), code="INVALID_ARGUMENT") from None
        except Exception as exc:  # noqa: BLE001 - like a router that failed: no evidence, so the gateway abstains
            logger.exception("in-process routing failed")
            raise PeerError("router", "failed", f"{type(exc).__name__}: {exc}", code="INTERNAL") from None
        return self.servicer.observe_route(result, first_phase)

    def route(
        self,
        episode_id: str,
        observation: tensor_pb2.Observation | None,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        timeout_s: float,
    ) -> router_pb2.RouteResponse:
        return self._answer(
            True,
            timeout_s,
            lambda: self.router.route(episode_id, observation, z_vis, z_text, Deadline(timeout_s)),
        )

    def continue_route(
        self, episode_id: str, observation: tensor_pb2.Observation, timeout_s: float
    ) -> router_pb2.RouteResponse:
        return self._answer(
            False, timeout_s, lambda: self.router.continue_think(episode_id, observation, Deadline(timeout_s))
        )


def _actions(response: policy_pb2.PredictChunkResponse) -> np.ndarray:
    try:
        return from_proto(response.actions, "actions", ndim=2)
    except ValueError as exc:
        raise PeerError("policy", "failed", f"malformed response: {exc}") from None


class GrpcPendingChunk:
    """A PredictChunk future (services.gateway.core.PendingChunk)."""

    def __init__(
        self,
        peer: GrpcPolicyPeer,
        episode_id: str,
        started: float,
        future: grpc.Future | None,
        failure: PeerError | None,
    ):
        self.peer = peer
        self.episode_id = episode_id
        self.future = future
        self.failure = failure
        self.started = started  # taken before the call, which may well have ended by the time this is built
        self.ended = 0.0
        if future is not None:
            future.add_done_callback(self._on_done)

    def _on_done(self, _future: grpc.Future) -> None:
        self.ended = time.perf_counter()

    def result(self) -> np.ndarray:
        if self.future is None:
            raise self.failure or PeerError("policy", "failed", "no call was made")
        try:
            return _actions(self.future.result())
        except grpc.FutureCancelledError:
            raise PeerError("policy", "failed", "the call was cancelled") from None
        except grpc.RpcError as exc:
            raise peer_error("policy", exc) from None

    def seconds(self) -> float:
        return (self.ended or time.perf_counter()) - self.started

    def cancel(self) -> None:
        if self.future is not None:
            self.future.cancel()

    def discard(self, reset_timeout_s: float) -> None:
        if self.future is None:
            return
        self.future.cancel()
        # The call may have reached the policy before the cancel: Reset once it has ended, whatever its outcome.
        self.future.add_done_callback(
            lambda _f: self.peer.reset_in_background(self.episode_id, reset_timeout_s)
        )


class GrpcPolicyPeer:
    def __init__(self, channel: grpc.Channel):
        self.stub = policy_pb2_grpc.PolicyStub(channel)

    def reset(self, episode_id: str, timeout_s: float) -> None:
        request = policy_pb2.ResetRequest(episode_id=episode_id)
        call_peer("policy", timeout_s, lambda t: self.stub.Reset(request, timeout=t))

    def reset_in_background(self, episode_id: str, timeout_s: float) -> None:
        future = self.stub.Reset.future(policy_pb2.ResetRequest(episode_id=episode_id), timeout=timeout_s)

        def done(f: grpc.Future) -> None:
            if f.exception() is not None:
                logger.warning("episode %s: policy Reset failed: %s", episode_id, f.exception())

        future.add_done_callback(done)

    def predict_chunk(
        self, episode_id: str, observation: tensor_pb2.Observation, chunk_length: int, timeout_s: float
    ) -> np.ndarray:
        request = policy_pb2.PredictChunkRequest(
            episode_id=episode_id, observation=observation, chunk_length=chunk_length
        )
        return _actions(call_peer("policy", timeout_s, lambda t: self.stub.PredictChunk(request, timeout=t)))

    def start_predict_chunk(
        self, episode_id: str, observation: tensor_pb2.Observation, chunk_length: int, timeout_s: float
    ) -> GrpcPendingChunk:
        started = time.perf_counter()
        if timeout_s <= 0:
            return GrpcPendingChunk(self, episode_id, started, None, no_time_left("policy"))
        request = policy_pb2.PredictChunkRequest(
            episode_id=episode_id, observation=observation, chunk_length=chunk_length
        )
        future = self.stub.PredictChunk.future(request, timeout=timeout_s)
        return GrpcPendingChunk(self, episode_id, started, future, None)


def wait_until_serving(channel: grpc.Channel, service: str, timeout_s: float) -> None:
    """Blocks until ``service`` answers SERVING on grpc.health.v1 (Watch), or raises TimeoutError."""
    stub = health_pb2_grpc.HealthStub(channel)
    end = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < end:
        try:
            for response in stub.Watch(
                health_pb2.HealthCheckRequest(service=service),
                timeout=end - time.monotonic(),
                wait_for_ready=True,
            ):
                if response.status == health_pb2.HealthCheckResponse.SERVING:
                    return
                last = health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)
        except grpc.RpcError as exc:
            last = f"{exc.code().name}: {exc.details()}" if isinstance(exc, grpc.Call) else str(exc)
            if isinstance(exc, grpc.Call) and exc.code() == grpc.StatusCode.UNIMPLEMENTED:
                return  # a peer without health checking: GetBackboneInfo below tells whether it works
            if isinstance(exc, grpc.Call) and exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                break
    raise TimeoutError(f"{service} not SERVING after {timeout_s:.0f} s ({last})")


def policy_shares_embedding(
    policy_target: str, embedding_target: str, policy_channel: grpc.Channel, timeout_s: float = 30.0
) -> bool:
    """Whether the policy is served by the embedding service's server (``serve_policy``: one model, whose first
    chunk reuses the vision features of the episode's Embed): the same target, or one whose health service knows
    att.v1.Embedding."""
    if policy_target == embedding_target:
        return True
    request = health_pb2.HealthCheckRequest(service=EMBEDDING_SERVICE)
    try:
        health_pb2_grpc.HealthStub(policy_channel).Check(request, timeout=timeout_s)
    except grpc.RpcError:  # NOT_FOUND: that server does not serve Embedding (UNIMPLEMENTED: it cannot say)
        return False
    return True


def observation_spec(
    embedding: tensor_pb2.BackboneInfo, policy: tensor_pb2.BackboneInfo, max_chars: int
) -> ObservationSpec:
    """What the gateway accepts: the cameras, image size and state the backbone services need."""
    cams_e, cams_p = tuple(sorted(embedding.cameras)), tuple(sorted(policy.cameras))
    if cams_e and cams_p and cams_e != cams_p:
        raise RuntimeError(
            f"cameras: embedding service wants {list(cams_e)} but policy service wants {list(cams_p)}"
        )
    cameras = cams_e or cams_p
    sizes = {(i.image_height, i.image_width) for i in (embedding, policy) if i.image_height and i.image_width}
    if len(sizes) > 1:
        raise RuntimeError(f"image size: the embedding and policy services disagree: {sorted(sizes)}")
    state_dim = policy.state_dim or embedding.state_dim or None
    return ObservationSpec(
        cameras=cameras,
        image_shape=next(iter(sizes)) if sizes else None,
        state_dim=state_dim,
        require_state=bool(policy.state_dim),
        max_instruction_chars=max_chars,
    )


# ---- servicer ----------------------------------------------------------------------------------------------
def _timings(t: dict[str, float]) -> tensor_pb2.StageTimings:
    return tensor_pb2.StageTimings(
        embed_seconds=t.get("embed", 0.0),
        score_seconds=t.get("score", 0.0),
        route_seconds=t.get("route", 0.0),
        think_seconds=t.get("think", 0.0),
        policy_seconds=t.get("policy", 0.0),
        total_seconds=t.get("total", 0.0),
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
            "Closed episodes by outcome (success, failure, abstained, policy_failed, expired).",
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
        self.open = Gauge("att_open_episodes", "Episodes currently open.", registry=registry)

        # labels() takes a lock and builds a key per call; every request asks for the same few children.
        self.stage_of = functools.cache(self.stage.labels)
        self.decision_of = functools.cache(self.decisions.labels)
        self.initial_decision_of = functools.cache(self.initial_decisions.labels)
        self.episodes_of = functools.cache(self.episodes.labels)

    def observe_stages(self, timings: dict[str, float], stages: tuple[str, ...]) -> None:
        for stage in stages:
            if timings.get(stage):
                self.stage_of(stage).observe(timings[stage])


class GatewayServicer(gateway_pb2_grpc.GatewayServicer):
    def __init__(self, gateway: Gateway, metrics: GatewayMetrics, backbone_info: tensor_pb2.BackboneInfo):
        self.gateway = gateway
        self.metrics = metrics
        self.backbone_info = backbone_info
        metrics.open.set_function(gateway.open_episodes)

    @handle_errors(extra=ERRORS)
    def StartEpisode(
        self, request: gateway_pb2.StartEpisodeRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.StartEpisodeResponse:
        if not request.HasField("observation"):
            raise ValueError("observation: required")
        try:
            result = self.gateway.start_episode(
                request.observation, request.tags, Deadline(context.time_remaining())
            )
        except DownstreamFailure as exc:
            self.metrics.failsafe.labels(f"{exc.error.peer} {exc.error.kind}").inc()
            context.abort(PEER_STATUS.get(exc.error.kind, grpc.StatusCode.UNAVAILABLE), str(exc))
        m = self.metrics
        m.decision_of(DECISION_NAMES[result.decision]).inc()
        if result.initial_decision != tensor_pb2.DECISION_UNSPECIFIED:
            m.initial_decision_of(DECISION_NAMES[result.initial_decision]).inc()
        if result.failure:
            m.failsafe.labels(result.failure).inc()
        route = result.route
        if route is not None and route.think.ran:
            m.think.labels(
                "act" if route.think.decision_after == tensor_pb2.DECISION_ACT else "abstain"
            ).inc()
        m.observe_stages(result.timings, ("embed", "score", "route", "think", "policy", "total"))
        if result.decision == tensor_pb2.DECISION_ACT:
            m.ttfa.observe(result.timings["total"])
        if result.speculation:
            m.speculative.labels(result.speculation).inc()
        response = gateway_pb2.StartEpisodeResponse(
            episode_id=result.episode_id,
            decision=result.decision,
            initial_decision=result.initial_decision,
            reason=result.reason,
            timings=_timings(result.timings),
        )
        if route is not None:
            response.score_vector.extend(route.score_vector)
            response.score_vector_names.extend(route.score_vector_names)
            response.probabilities.extend(route.probabilities)
            response.detector_scores.extend(route.detector_scores)
            response.detector_names.extend(route.detector_names)
            response.think.CopyFrom(route.think)
            response.bundle_id = route.bundle_id
        if result.first_chunk is not None:
            to_proto(result.first_chunk, out=response.first_chunk)
        return response

    @handle_errors(extra=ERRORS)
    def Step(
        self, request: gateway_pb2.StepRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.StepResponse:
        if not request.HasField("observation"):
            raise ValueError("observation: required")
        try:
            result = self.gateway.step(
                request.episode_id, request.observation, Deadline(context.time_remaining())
            )
        except PolicyFailure as exc:
            code = {
                "unavailable": grpc.StatusCode.UNAVAILABLE,
                "deadline": grpc.StatusCode.DEADLINE_EXCEEDED,
            }.get(exc.error.kind, grpc.StatusCode.INTERNAL)
            context.abort(code, f"policy failed: {exc}")
        self.metrics.steps.inc()
        self.metrics.observe_stages(result.timings, ("policy",))
        return gateway_pb2.StepResponse(
            actions=to_proto(result.actions), timings=_timings(result.timings), step_index=result.step_index
        )

    @handle_errors(extra=ERRORS)
    def EndEpisode(
        self, request: gateway_pb2.EndEpisodeRequest, context: grpc.ServicerContext
    ) -> gateway_pb2.EndEpisodeResponse:
        if request.outcome not in OUTCOMES and request.outcome != gateway_pb2.EPISODE_OUTCOME_UNSPECIFIED:
            raise ValueError(f"outcome: unknown value {request.outcome}")
        result = self.gateway.end_episode(
            request.episode_id, OUTCOMES.get(request.outcome), Deadline(context.time_remaining())
        )
        return gateway_pb2.EndEpisodeResponse(
            recorded=result.recorded,
            decision=result.decision,
            timings=_timings(result.timings),
            reason=result.reason,
            steps=result.steps,
        )

    @handle_errors()
    def GetBackboneInfo(
        self, request: tensor_pb2.GetBackboneInfoRequest, context: grpc.ServicerContext
    ) -> tensor_pb2.BackboneInfo:
        return self.backbone_info


@dataclass
class GatewayServer:
    server: grpc.Server
    port: int
    handle: ServerHandle
    servicer: GatewayServicer
    channels: tuple[grpc.Channel, ...] = ()

    @property
    def gateway(self) -> Gateway:
        return self.servicer.gateway

    def stop(self, grace_s: float | None = 0.0) -> None:
        self.handle.stop(grace_s)
        for channel in self.channels:
            channel.close()


def build_gateway_server(
    config: GatewayServiceConfig, *, clock: Callable[[], float] = time.monotonic
) -> GatewayServer:
    """Waits for the peers to be SERVING, learns the observation format from them, starts, marks SERVING."""
    max_bytes = config.server.max_message_bytes
    router_target = "" if config.route_in_process else config.router_target
    channels = {
        name: create_channel(target, idempotent=IDEMPOTENT, max_message_bytes=max_bytes)
        for name, target in (
            ("embedding", config.embedding_target),
            ("router", router_target),
            ("policy", config.policy_target),
            ("scoring", config.scoring_target),
        )
        if target
    }
    try:
        for name, channel in channels.items():
            wait_until_serving(channel, SERVICE_BY_ROLE[name], config.startup_timeout_s)
        request = tensor_pb2.GetBackboneInfoRequest()
        embedding_info = embedding_pb2_grpc.EmbeddingStub(channels["embedding"]).GetBackboneInfo(
            request, timeout=30
        )
        policy_info = policy_pb2_grpc.PolicyStub(channels["policy"]).GetBackboneInfo(request, timeout=30)
        registry = CollectorRegistry()
        local_router = None
        if config.route_in_process:
            local_router = embedded_router(
                config.bundle,
                _bundle_expectation(embedding_info),
                channels["embedding"],
                registry,
                RouterSettings(
                    think_timeout_s=config.think_timeout_s,
                    think_max_new_tokens=config.think_max_new_tokens,
                    fail_with_error=config.on_downstream_failure == "error",
                ),
            )
        else:
            bundle_info = router_pb2_grpc.RouterStub(channels["router"]).GetBundleInfo(
                scoring_pb2.GetBundleInfoRequest(), timeout=30
            )
            if (
                bundle_info.backbone_id
                and embedding_info.backbone_id
                and bundle_info.backbone_id != embedding_info.backbone_id
            ):
                logger.warning(
                    "the router's bundle %s was calibrated on %r but the embedding service runs %r",
                    bundle_info.bundle_id,
                    bundle_info.backbone_id,
                    embedding_info.backbone_id,
                )
        spec = observation_spec(embedding_info, policy_info, config.max_instruction_chars)
        speculate = config.speculative_first_chunk
        if speculate and policy_shares_embedding(
            config.policy_target, config.embedding_target, channels["policy"]
        ):
            speculate = False
            logger.info("the policy shares the embedding service's model: first chunks follow Embed")
        info = tensor_pb2.BackboneInfo()
        info.CopyFrom(embedding_info)
        if not info.cameras:
            info.cameras.extend(spec.cameras)
        info.state_dim = spec.state_dim or 0
        info.action_dim = policy_info.action_dim
        settings = GatewaySettings(
            embed_timeout_s=config.embed_timeout_s,
            route_timeout_s=config.route_timeout_s,
            policy_timeout_s=config.policy_timeout_s,
            reset_timeout_s=config.reset_timeout_s,
            fail_with_error=config.on_downstream_failure == "error",
            episode_ttl_s=config.episode_ttl_s,
            ended_ttl_s=config.ended_ttl_s,
            max_episodes=config.max_episodes,
            chunk_length=config.chunk_length,
            act_with_enriched_instruction=config.act_with_enriched_instruction,
            answer_margin_s=config.answer_margin_s,
            speculative_first_chunk=speculate,
        )
        metrics = GatewayMetrics(registry)
        router: InProcessRouterPeer | GrpcRouterPeer = (
            GrpcRouterPeer(channels["router"]) if local_router is None else InProcessRouterPeer(local_router)
        )
        gateway = Gateway(
            GrpcEmbeddingPeer(channels["embedding"]),
            router,
            GrpcPolicyPeer(channels["policy"]),
            spec,
            settings,
            action_dim=policy_info.action_dim or None,
            store=EpisodeStore(config.episode_store) if config.episode_store else None,
            clock=clock,
            on_episode_closed=lambda outcome: metrics.episodes_of(outcome).inc(),
        )
        servicer = GatewayServicer(gateway, metrics, info)

        def add_servicers(s: grpc.Server) -> None:
            gateway_pb2_grpc.add_GatewayServicer_to_server(servicer, s)
            if local_router is not None:  # its bundle is reloaded here, as the router service's would be
                local_router.register(s)

        server, port, handle = build_server(
            config.server,
            add_servicers,
            [SERVICE_NAME] + ([ROUTER_SERVICE] if local_router else []),
            registry=registry,
        )
    except BaseException:
        for channel in channels.values():
            channel.close()
        raise
    handle.mark_serving()
    logger.info(
        "gateway accepts cameras %s, image %s, state %s", spec.cameras, spec.image_shape, spec.state_dim
    )
    return GatewayServer(server, port, handle, servicer, tuple(channels.values()))


def _bundle_expectation(embedding_info: tensor_pb2.BackboneInfo) -> BundleExpectation:
    """What the in-process router's bundle must match: the embedding service's backbone and dimensions."""
    return BundleExpectation(
        embedding_info.backbone_id or None, embedding_info.vision_dim or None, embedding_info.text_dim or None
    )


def serve(config: GatewayServiceConfig) -> None:
    built = build_gateway_server(config)
    serve_forever(built.server, built.handle, config.server.shutdown_grace_s)
