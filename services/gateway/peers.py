"""The gateway's peers: the adapters of the core's ports over gRPC (embedding, router, policy) and in process
(the router core of ``route_in_process``), and what the wiring asks of the peers at startup.

Wire messages in, the core's own types out (a RouteResponse becomes the RouteVerdict the router core answers in
process), RpcErrors as PeerErrors.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from att_wire.frames import encoder_inputs_from_proto
from att_wire.observation import ObservationSpec
from att_wire.pb import (
    embedding_pb2,
    embedding_pb2_grpc,
    policy_pb2,
    policy_pb2_grpc,
    router_pb2,
    router_pb2_grpc,
    tensor_pb2,
)
from att_wire.services import EMBEDDING_SERVICE
from att_wire.tensors import from_proto, to_proto
from services.common.bundles import NoBundle
from services.common.grpc_peers import call_reconnecting, peer_error
from services.common.messages import route_verdict_from_proto
from services.common.peers import Deadline, PeerError, no_time_left
from services.common.replicas import Replica, ReplicaPool
from services.common.verdict import RouteVerdict
from services.gateway.ports import PolicyChunkRequest, PredictedChunk
from services.router.core import AlreadyRouted, NoThinkPending
from services.router.embedded import EmbeddedRouter

logger = logging.getLogger(__name__)


class GrpcEmbeddingPeer:
    """Embed on one of the pool's replicas: in turn, or, when the pool is the policy's too (``serve_policy``
    replicas), on the episode's replica, so its first chunk there reuses this vision pass."""

    def __init__(self, pool: ReplicaPool, *, bind_episodes: bool = False):
        self.pool = pool
        self.bind_episodes = bind_episodes

    def _replica(self, episode_id: str) -> Replica:
        return self.pool.for_episode(episode_id) if self.bind_episodes else self.pool.pick()

    def embed(
        self, observation: tensor_pb2.Observation, episode_id: str, timeout_s: float
    ) -> tuple[np.ndarray, np.ndarray, str]:
        request = embedding_pb2.EmbedRequest(observations=[observation], episode_ids=[episode_id])
        replica = self._replica(episode_id)
        stub = replica.stub(embedding_pb2_grpc.EmbeddingStub)
        try:
            response = call_reconnecting(
                replica.channel, "embedding", timeout_s, lambda t: stub.Embed(request, timeout=t)
            )
        except PeerError as exc:
            if exc.kind == "unavailable":  # the next StartEpisode tries another replica
                replica.mark_down()
            raise
        return _embedded(response)

    def think(self, observation: tensor_pb2.Observation, timeout_s: float) -> tuple[str, np.ndarray | None]:
        """Embedding.Think on ``observation``: (enriched instruction, its z_text (1, Dt)), z_text None unparsed."""
        request = embedding_pb2.ThinkRequest(observation=observation)
        replica = self.pool.pick()
        stub = replica.stub(embedding_pb2_grpc.EmbeddingStub)
        response = call_reconnecting(
            replica.channel, "think", timeout_s, lambda t: stub.Think(request, timeout=t)
        )
        if not response.parsed or not response.HasField("z_text"):
            return "", None
        try:
            return response.enriched_instruction, from_proto(response.z_text, "z_text", ndim=2)
        except ValueError as exc:
            raise PeerError("think", "failed", f"malformed response: {exc}") from None

    def start_embed(
        self, observation: tensor_pb2.Observation, episode_id: str, timeout_s: float
    ) -> GrpcPendingEmbed:
        started = time.perf_counter()
        if timeout_s <= 0:
            return GrpcPendingEmbed(started, None, no_time_left("embedding"))
        request = embedding_pb2.EmbedRequest(observations=[observation], episode_ids=[episode_id])
        stub = self._replica(episode_id).stub(embedding_pb2_grpc.EmbeddingStub)
        return GrpcPendingEmbed(started, stub.Embed.future(request, timeout=timeout_s), None)


class GrpcPendingEmbed:
    """An Embed future (services.gateway.ports.PendingEmbed)."""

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
        self.channel = channel
        self.stub = router_pb2_grpc.RouterStub(channel)

    def route(self, episode_id: str, z_vis: np.ndarray, z_text: np.ndarray, timeout_s: float) -> RouteVerdict:
        request = router_pb2.RouteRequest(
            episode_id=episode_id, z_vis=to_proto(z_vis), z_text=to_proto(z_text)
        )
        return route_verdict_from_proto(
            call_reconnecting(
                self.channel, "router", timeout_s, lambda t: self.stub.Route(request, timeout=t)
            )
        )

    def continue_route(
        self, episode_id: str, observation: tensor_pb2.Observation, timeout_s: float
    ) -> RouteVerdict:
        request = router_pb2.ContinueRouteRequest(episode_id=episode_id, observation=observation)
        return route_verdict_from_proto(
            call_reconnecting(
                self.channel, "router", timeout_s, lambda t: self.stub.ContinueRoute(request, timeout=t)
            )
        )


class InProcessRouterPeer:
    """The RouterPeer of ``route_in_process``: the router service's own core and servicer, in this process (so
    its decisions, Think orchestration and metrics are the router service's). Its failures become the PeerErrors
    the router service's statuses would, so the gateway abstains on them the same way."""

    def __init__(self, embedded: EmbeddedRouter):
        self.servicer = embedded.servicer
        self.router = embedded.router

    def _answer(
        self, first_phase: bool, timeout_s: float, decide: Callable[[], RouteVerdict]
    ) -> RouteVerdict:
        if timeout_s <= 0:  # as call_peer: the caller's time is up, so nothing is decided for it
            raise no_time_left("router")
        try:
            result = decide()
        except PeerError:  # on_downstream_failure="error": scoring failed, and the gateway fails the call
            raise
        except (AlreadyRouted, NoThinkPending, NoBundle) as exc:
            raise PeerError("router", "failed", str(exc), code="FAILED_PRECONDITION") from None
        except ValueError as exc:
            raise PeerError("router", "invalid", str(exc), code="INVALID_ARGUMENT") from None
        except Exception as exc:  # noqa: BLE001 - like a router that failed: no evidence, so the gateway abstains
            logger.exception("in-process routing failed")
            raise PeerError("router", "failed", f"{type(exc).__name__}: {exc}", code="INTERNAL") from None
        self.servicer.observe_route(result, first_phase)
        return result

    def route(self, episode_id: str, z_vis: np.ndarray, z_text: np.ndarray, timeout_s: float) -> RouteVerdict:
        return self._answer(
            True, timeout_s, lambda: self.router.route(episode_id, None, z_vis, z_text, Deadline(timeout_s))
        )

    def continue_route(
        self, episode_id: str, observation: tensor_pb2.Observation, timeout_s: float
    ) -> RouteVerdict:
        return self._answer(
            False, timeout_s, lambda: self.router.continue_think(episode_id, observation, Deadline(timeout_s))
        )


def _predicted(response: policy_pb2.PredictChunkResponse, want_z_vis: bool) -> PredictedChunk:
    """The chunk, and its z_vis when asked for and sent."""
    z_vis = None
    try:
        if want_z_vis and response.HasField("z_vis"):
            z_vis = from_proto(response.z_vis, "z_vis", ndim=2)
        actions = from_proto(response.actions, "actions", ndim=2)
    except ValueError as exc:
        raise PeerError("policy", "failed", f"malformed response: {exc}") from None
    return PredictedChunk(actions, z_vis)


def _predict_request(request: PolicyChunkRequest) -> policy_pb2.PredictChunkRequest:
    message = policy_pb2.PredictChunkRequest(
        episode_id=request.episode_id, observation=request.observation, chunk_length=request.chunk_length
    )
    if request.rtc is not None:
        to_proto(request.rtc.actions, out=message.rtc_prefix)
        message.rtc_inference_delay = request.rtc.inference_delay
    message.observation.instruction = request.instruction  # the robot's own, or the enriched one after Think
    return message


class GrpcPendingChunk:
    """A PredictChunk future (services.gateway.ports.PendingChunk)."""

    def __init__(
        self,
        peer: GrpcPolicyPeer,
        request: PolicyChunkRequest,
        started: float,
        future: grpc.Future | None,
        failure: PeerError | None,
    ):
        self.peer = peer
        self.request = request
        self.future = future
        self.failure = failure
        self.started = started  # taken before the call, which may well have ended by the time this is built
        self.ended = 0.0
        if future is not None:
            future.add_done_callback(self._on_done)

    def _on_done(self, _future: grpc.Future) -> None:
        self.ended = time.perf_counter()

    def result(self) -> PredictedChunk:
        if self.future is None:
            raise self.failure or PeerError("policy", "failed", "no call was made")
        try:
            return _predicted(self.future.result(), self.request.want_z_vis)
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
        episode_id = self.request.episode_id
        self.future.add_done_callback(lambda _f: self.peer.reset_in_background(episode_id, reset_timeout_s))


class GrpcPolicyPeer:
    """The policy's replicas (services.common.replicas): an episode's calls go to the replica that served its
    first chunk while it is alive; one that is down moves the episode to a live one (its next chunk starts
    afresh there), also when a PredictChunk finds it unavailable."""

    def __init__(self, pool: ReplicaPool):
        self.pool = pool

    def reset(self, episode_id: str, timeout_s: float) -> None:
        request = policy_pb2.ResetRequest(episode_id=episode_id)
        replica = self.pool.release(episode_id)
        stub = replica.stub(policy_pb2_grpc.PolicyStub)
        call_reconnecting(replica.channel, "policy", timeout_s, lambda t: stub.Reset(request, timeout=t))

    def reset_in_background(self, episode_id: str, timeout_s: float) -> None:
        stub = self.pool.release(episode_id).stub(policy_pb2_grpc.PolicyStub)
        future = stub.Reset.future(policy_pb2.ResetRequest(episode_id=episode_id), timeout=timeout_s)

        def done(f: grpc.Future) -> None:
            if f.exception() is not None:
                logger.warning("episode %s: policy Reset failed: %s", episode_id, f.exception())

        future.add_done_callback(done)

    def predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> PredictedChunk:
        """On the episode's replica; sent once more on another if that one is unavailable."""
        message = _predict_request(request)
        started = time.monotonic()
        replica = self.pool.for_episode(request.episode_id)
        try:
            return _predicted(self._predict_on(replica, message, timeout_s), request.want_z_vis)
        except PeerError as exc:
            retry = exc.kind == "unavailable" and len(self.pool) > 1
            moved = self.pool.move(request.episode_id, replica) if retry else None
            if moved is None:
                raise
        # Sent again on another replica: that one has no state of this episode, so the chunk cannot run twice there.
        response = self._predict_on(moved, message, timeout_s - (time.monotonic() - started))
        return _predicted(response, request.want_z_vis)

    @staticmethod
    def _predict_on(
        replica: Replica, request: policy_pb2.PredictChunkRequest, timeout_s: float
    ) -> policy_pb2.PredictChunkResponse:
        stub = replica.stub(policy_pb2_grpc.PolicyStub)
        return call_reconnecting(
            replica.channel, "policy", timeout_s, lambda t: stub.PredictChunk(request, timeout=t)
        )

    def start_predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> GrpcPendingChunk:
        """On the episode's replica, not retried elsewhere (a speculative chunk is dropped on any failure)."""
        started = time.perf_counter()
        if timeout_s <= 0:
            return GrpcPendingChunk(self, request, started, None, no_time_left("policy"))
        stub = self.pool.for_episode(request.episode_id).stub(policy_pb2_grpc.PolicyStub)
        future = stub.PredictChunk.future(_predict_request(request), timeout=timeout_s)
        return GrpcPendingChunk(self, request, started, future, None)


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
    """What the gateway accepts: the cameras, image size and state the backbone services need, and frames resized
    at the client to a camera's encoder input where every service that fixes the image size accepts that."""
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
    # A service that takes any image size takes a resized one too; the others must each accept it.
    inputs = [encoder_inputs_from_proto(i) for i in (embedding, policy) if i.image_height and i.image_width]
    encoder_inputs = tuple(
        entry
        for camera, entry in sorted(inputs[0].items() if inputs else ())
        if all(other.get(camera) == entry for other in inputs[1:])
    )
    return ObservationSpec(
        cameras=cameras,
        image_shape=next(iter(sizes)) if sizes else None,
        encoder_inputs=encoder_inputs,
        state_dim=state_dim,
        require_state=bool(policy.state_dim),
        max_instruction_chars=max_chars,
    )
