"""The episode API's logic (no gRPC here): StartEpisode -> Step* -> EndEpisode over four peers.

StartEpisode: validate -> Embed -> Route without the observation (score, MLP) -> only on a
Think verdict, ContinueRoute with the observation (Think once, re-score, resolve) -> on Act, first PredictChunk
(reusing the Embed pass's vision features when the policy shares the backbone). With
``speculative_first_chunk`` that PredictChunk starts right after Embed instead, both in flight at once (for a
policy that does not share the embedding service's model): its chunk is returned only on Act for the same
instruction; on Abstain it is dropped and the policy's episode Reset, and after a Think that changed the
instruction the episode is Reset and asked again.
Fail-safe: if embedding, scoring or router is unreachable or past its deadline, the episode Abstains with the
reason (or, configured so, the call fails); the first chunk failing also Abstains. Act needs the router's Act.
Step: only for acting episodes; a policy failure ends that episode, others go on.
EndEpisode: records the first-timestep embeddings and the outcome of acted episodes in the episode store,
and Resets the policy's state of the episode (expiry too).
Episodes not touched for ``episode_ttl_s`` expire; ended ones are remembered for a while to answer precisely.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from att_wire.observation import DecodedObservation, ObservationSpec, observation_from_proto
from att_wire.pb import router_pb2, tensor_pb2
from services.common.peers import Deadline, PeerError
from services.gateway.store import EpisodeRecord, EpisodeStore

logger = logging.getLogger(__name__)

DECISION_NAMES = {
    tensor_pb2.DECISION_ACT: "act",
    tensor_pb2.DECISION_THINK: "think",
    tensor_pb2.DECISION_ABSTAIN: "abstain",
    tensor_pb2.DECISION_UNSPECIFIED: "unspecified",
}
STAGES = ("embed", "score", "route", "think", "policy", "total")
MAX_TAGS = 64
MAX_TAG_CHARS = 256


class EpisodeNotFound(LookupError):
    """No such episode (never started, or expired)."""


class EpisodeStateError(RuntimeError):
    """The episode exists but cannot do this (abstained, ended, failed)."""


class TooManyEpisodes(RuntimeError):
    """The episode table is full."""


class DownstreamFailure(RuntimeError):
    """A peer failed and the gateway is configured to fail the call instead of abstaining."""

    def __init__(self, error: PeerError):
        super().__init__(str(error))
        self.error = error


class PolicyFailure(RuntimeError):
    """The policy failed during Step; the episode has been ended."""

    def __init__(self, episode_id: str, error: PeerError):
        super().__init__(f"{error}; episode {episode_id} is ended (start a new one)")
        self.episode_id = episode_id
        self.error = error


class EpisodeState(enum.Enum):
    ACTING = "acting"
    ABSTAINED = "abstained"
    POLICY_FAILED = "policy_failed"
    ENDED = "ended"


class PendingEmbed(Protocol):
    """An Embed in flight (with the speculative first chunk: Embed leaves before that PredictChunk)."""

    started: float  # time.perf_counter() before the call left

    def result(self) -> tuple[np.ndarray, np.ndarray, str]:
        """What ``EmbeddingPeer.embed`` returns, or raises its PeerError."""
        ...


class EmbeddingPeer(Protocol):
    def embed(
        self, observation: tensor_pb2.Observation, episode_id: str, timeout_s: float
    ) -> tuple[np.ndarray, np.ndarray, str]:
        """(z_vis (1, Dv), z_text (1, Dt), backbone_id)."""
        ...

    def start_embed(
        self, observation: tensor_pb2.Observation, episode_id: str, timeout_s: float
    ) -> PendingEmbed: ...


class RouterPeer(Protocol):
    def route(
        self,
        episode_id: str,
        observation: tensor_pb2.Observation | None,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        timeout_s: float,
    ) -> router_pb2.RouteResponse: ...

    def continue_route(
        self, episode_id: str, observation: tensor_pb2.Observation, timeout_s: float
    ) -> router_pb2.RouteResponse: ...


class PendingChunk(Protocol):
    """A PredictChunk in flight (speculative first chunk)."""

    def result(self) -> np.ndarray:
        """Waits for the chunk; raises PeerError if the call failed."""
        ...

    def seconds(self) -> float:
        """How long the call took, from its start to its answer (0 while in flight)."""
        ...

    def cancel(self) -> None:
        """Cancels the call if it is still in flight."""
        ...

    def discard(self, reset_timeout_s: float) -> None:
        """Nobody will use the chunk: cancel the call, and once it has ended Reset the policy's state of the
        episode (the call may have reached the policy), without waiting."""
        ...


class PolicyPeer(Protocol):
    def reset(self, episode_id: str, timeout_s: float) -> None: ...

    def reset_in_background(self, episode_id: str, timeout_s: float) -> None:
        """Reset without waiting (failures are logged): for episodes that expire."""
        ...

    def predict_chunk(
        self, episode_id: str, observation: tensor_pb2.Observation, chunk_length: int, timeout_s: float
    ) -> np.ndarray: ...

    def start_predict_chunk(
        self, episode_id: str, observation: tensor_pb2.Observation, chunk_length: int, timeout_s: float
    ) -> PendingChunk:
        """PredictChunk without waiting for it."""
        ...


@dataclass(frozen=True)
class GatewaySettings:
    embed_timeout_s: float = 30.0
    route_timeout_s: float = 180.0
    policy_timeout_s: float = 60.0
    reset_timeout_s: float = 5.0
    fail_with_error: bool = False
    episode_ttl_s: float = 600.0
    ended_ttl_s: float = 600.0
    max_episodes: int = 10_000
    chunk_length: int = 0
    act_with_enriched_instruction: bool = True
    # Time kept back from the caller's deadline so that a failing peer still leaves time to answer Abstain.
    answer_margin_s: float = 0.1
    # Start the first PredictChunk together with Embed, so it overlaps Embed and Route; its chunk leaves the
    # gateway only on the router's Act (see Gateway.start_episode).
    speculative_first_chunk: bool = False


@dataclass
class Episode:
    episode_id: str
    state: EpisodeState
    decision: int
    initial_decision: int
    reason: str
    instruction: str
    policy_instruction: str
    tags: dict[str, str]
    started_at: float
    last_seen: float
    bundle_id: str = ""
    backbone_id: str = ""
    z_vis: np.ndarray | None = None
    z_text: np.ndarray | None = None
    z_text_think: np.ndarray | None = None
    enriched_instruction: str = ""
    steps: int = 0
    failure: str = ""
    outcome: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


@dataclass
class StartResult:
    episode_id: str
    decision: int  # att.v1.Decision
    initial_decision: int
    reason: str
    route: router_pb2.RouteResponse | None
    first_chunk: np.ndarray | None
    timings: dict[str, float]
    failure: str = ""  # "embedding unavailable", "policy deadline", ... when a failure decided
    # The speculative first chunk: "" (none started), "used" (it is first_chunk), "discarded".
    speculation: str = ""


@dataclass
class StepResult:
    actions: np.ndarray
    step_index: int
    timings: dict[str, float]


@dataclass
class EndResult:
    recorded: bool
    decision: int
    reason: str
    steps: int
    outcome: str  # success | failure | abstained | policy_failed
    timings: dict[str, float]


def check_tags(tags: Mapping[str, str]) -> dict[str, str]:
    if len(tags) > MAX_TAGS:
        raise ValueError(f"tags: at most {MAX_TAGS} tags, got {len(tags)}")
    for key, value in tags.items():
        if not key or len(key) > MAX_TAG_CHARS or len(value) > MAX_TAG_CHARS:
            raise ValueError(
                f"tags[{key[:40]!r}]: keys must be 1-{MAX_TAG_CHARS} characters, values at most {MAX_TAG_CHARS}"
            )
    return dict(tags)


def check_chunk(actions: np.ndarray, action_dim: int | None) -> np.ndarray:
    """The policy's answer must be a finite float32 (T >= 1, action_dim) chunk; anything else is a policy failure."""
    if actions.dtype != np.float32 or actions.ndim != 2 or actions.shape[0] == 0:
        raise PeerError(
            "policy", "failed", f"returned {actions.dtype} {list(actions.shape)}, not float32 (T>=1, A)"
        )
    if action_dim and actions.shape[1] != action_dim:
        raise PeerError("policy", "failed", f"returned {actions.shape[1]}-dim actions, expected {action_dim}")
    if not np.isfinite(actions).all():
        raise PeerError("policy", "failed", "returned NaN or Inf actions")
    return actions


class Gateway:
    def __init__(
        self,
        embedding: EmbeddingPeer,
        router: RouterPeer,
        policy: PolicyPeer,
        spec: ObservationSpec,
        settings: GatewaySettings,
        *,
        action_dim: int | None = None,
        store: EpisodeStore | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        on_episode_closed: Callable[[str], None] | None = None,
    ):
        self.embedding = embedding
        self.router = router
        self.policy = policy
        self.spec = spec
        self.settings = settings
        self.action_dim = action_dim
        self.store = store
        self.clock = clock
        self.wall_clock = wall_clock
        self.on_episode_closed = on_episode_closed or (lambda outcome: None)
        self._episodes: dict[str, Episode] = {}
        self._open = 0  # episodes in the table that have not ended (kept, not counted, per StartEpisode)
        self._lock = threading.Lock()
        self._last_sweep = clock()

    # ---- episode table -------------------------------------------------------------------------------------
    def _sweep(self, now: float, force: bool = False) -> None:
        """Drops live episodes idle past the TTL (they count as 'expired') and old ended ones."""
        if not force and now - self._last_sweep < min(1.0, self.settings.episode_ttl_s / 4):
            return
        self._last_sweep = now
        expired: list[Episode] = []
        with self._lock:
            for eid, ep in list(self._episodes.items()):
                idle = now - ep.last_seen
                if ep.state is EpisodeState.ENDED:
                    if idle > self.settings.ended_ttl_s:
                        del self._episodes[eid]
                elif idle > self.settings.episode_ttl_s:
                    del self._episodes[eid]
                    self._open -= 1
                    expired.append(ep)
        for ep in expired:
            logger.info(
                "episode %s expired after %.0f s idle (%s)", ep.episode_id, now - ep.last_seen, ep.state.value
            )
            self.policy.reset_in_background(ep.episode_id, self.settings.reset_timeout_s)
            self.on_episode_closed("expired")

    def expire_now(self) -> None:
        self._sweep(self.clock(), force=True)

    def open_episodes(self) -> int:
        with self._lock:
            return self._open

    def _lookup(self, episode_id: str) -> Episode:
        if not episode_id:
            raise ValueError("episode_id: must not be empty")
        now = self.clock()
        self._sweep(now)
        with self._lock:
            ep = self._episodes.get(episode_id)
        if ep is None:
            raise EpisodeNotFound(f"episode_id: no episode {episode_id!r} (never started, or expired)")
        return ep

    # ---- StartEpisode --------------------------------------------------------------------------------------
    def _fail_or_abstain(self, error: PeerError) -> str:
        if self.settings.fail_with_error:
            raise DownstreamFailure(error)
        return f"{error.peer} {error.kind}"

    def start_episode(
        self, observation: tensor_pb2.Observation, tags: Mapping[str, str], deadline: Deadline
    ) -> StartResult:
        start = time.perf_counter()
        decoded = observation_from_proto(observation, self.spec, field="observation")
        tags = check_tags(tags)
        now = self.clock()
        self._sweep(now)
        if self.open_episodes() >= self.settings.max_episodes:
            raise TooManyEpisodes(f"episodes: {self.settings.max_episodes} episodes are open; end some first")
        episode_id = uuid.uuid4().hex
        timings = dict.fromkeys(STAGES, 0.0)
        speculative: PendingChunk | None = None
        embedding: PendingEmbed | None = None
        if self.settings.speculative_first_chunk:
            # Embed leaves first: it is on the critical path, and the chunk has Embed and Route to catch up.
            embedding = self.embedding.start_embed(
                observation,
                episode_id,
                deadline.timeout(self.settings.embed_timeout_s, self.settings.answer_margin_s),
            )
            # The first chunk overlaps Embed and Route instead of following them. It leaves the gateway only on
            # the router's Act for this observation and instruction; otherwise it is discarded and the policy's
            # state of the episode Reset.
            speculative = self.policy.start_predict_chunk(
                episode_id,
                observation,
                self.settings.chunk_length,
                deadline.timeout(self.settings.policy_timeout_s, self.settings.answer_margin_s),
            )
        try:
            return self._decide_and_act(
                observation, decoded, tags, deadline, start, episode_id, timings, speculative, embedding
            )
        except BaseException:
            if speculative is not None:
                speculative.discard(self.settings.reset_timeout_s)
            raise

    def _decide_and_act(
        self,
        observation: tensor_pb2.Observation,
        decoded: DecodedObservation,
        tags: dict[str, str],
        deadline: Deadline,
        start: float,
        episode_id: str,
        timings: dict[str, float],
        speculative: PendingChunk | None,
        embedding: PendingEmbed | None,
    ) -> StartResult:
        route: router_pb2.RouteResponse | None = None
        z_vis = z_text = None
        backbone_id = ""
        failure = ""
        decision = initial = tensor_pb2.DECISION_ABSTAIN
        reason = ""

        t = embedding.started if embedding is not None else time.perf_counter()
        try:
            z_vis, z_text, backbone_id = (
                embedding.result()
                if embedding is not None
                else self.embedding.embed(
                    observation,
                    episode_id,
                    deadline.timeout(self.settings.embed_timeout_s, self.settings.answer_margin_s),
                )
            )
        except PeerError as exc:
            if exc.kind == "invalid":  # the embedding service refused this observation: the client's problem
                raise ValueError(exc.detail.split(": ", 1)[-1]) from None
            failure = self._fail_or_abstain(exc)
            initial = tensor_pb2.DECISION_UNSPECIFIED
            reason = f"no evidence, abstaining: {exc}"
        timings["embed"] = time.perf_counter() - t

        if z_vis is not None and z_text is not None:
            route_deadline = Deadline(
                deadline.timeout(self.settings.route_timeout_s, self.settings.answer_margin_s)
            )
            try:
                # Without the observation (it is large, and most episodes never Think); only a Think verdict
                # asks for it, in a second call that runs Think once and resolves.
                route = self.router.route(
                    episode_id, None, z_vis, z_text, route_deadline.timeout(float("inf"))
                )
                if route.observation_needed:
                    first = route
                    route = self.router.continue_route(
                        episode_id, observation, route_deadline.timeout(float("inf"))
                    )
                    route.timings.score_seconds = first.timings.score_seconds
                    route.timings.route_seconds += first.timings.route_seconds
                    route.timings.total_seconds += first.timings.total_seconds
            except PeerError as exc:
                failure = self._fail_or_abstain(exc)
                initial = tensor_pb2.DECISION_UNSPECIFIED if route is None else route.initial_decision
                route = None
                reason = f"no evidence, abstaining: {exc}"
            if route is not None and route.failure:
                # The router abstained because one of its peers failed (scoring, Think): a downstream failure too.
                peer, _, kind = route.failure.rpartition(" ")
                failure = route.failure
                if self.settings.fail_with_error:
                    kind = kind if kind in ("unavailable", "deadline") else "failed"
                    raise DownstreamFailure(PeerError(peer or "router", kind, route.reason))
            if route is not None:
                timings["score"] = route.timings.score_seconds
                timings["route"] = route.timings.route_seconds
                timings["think"] = route.timings.think_seconds
                initial = route.initial_decision
                reason = route.reason
                # Act only on the router's explicit Act; THINK or UNSPECIFIED here would be a router bug.
                if route.decision == tensor_pb2.DECISION_ACT:
                    decision = tensor_pb2.DECISION_ACT
                elif route.decision != tensor_pb2.DECISION_ABSTAIN:
                    reason = (
                        f"router answered {DECISION_NAMES.get(route.decision, route.decision)}, abstaining"
                    )

        policy_instruction = decoded.instruction
        if route is not None and route.think.ran and route.think.enriched_instruction:
            if self.settings.act_with_enriched_instruction:
                policy_instruction = route.think.enriched_instruction
        first_chunk = None
        speculation = "" if speculative is None else "discarded"
        if decision == tensor_pb2.DECISION_ACT:
            t = time.perf_counter()
            try:
                if speculative is not None and policy_instruction == decoded.instruction:
                    # What the call below would compute: the same episode, observation and instruction.
                    pending, speculative = speculative, None
                    speculation = "used"
                    try:
                        actions = pending.result()
                    finally:
                        # The call's own duration: it overlapped Embed and Route, so stages no longer add up.
                        timings["policy"] = pending.seconds()
                else:
                    if speculative is not None:
                        # Think changed the instruction: that chunk answers the old one, and the policy may keep
                        # state from it, so it ends and the episode is Reset before asking again.
                        pending, speculative = speculative, None
                        pending.cancel()
                        try:
                            pending.result()
                        except PeerError:
                            pass
                        self.policy.reset(
                            episode_id,
                            deadline.timeout(self.settings.reset_timeout_s, self.settings.answer_margin_s),
                        )
                    actions = self.policy.predict_chunk(
                        episode_id,
                        self._policy_observation(observation, decoded, policy_instruction),
                        self.settings.chunk_length,
                        deadline.timeout(self.settings.policy_timeout_s, self.settings.answer_margin_s),
                    )
                    timings["policy"] = time.perf_counter() - t
                first_chunk = check_chunk(actions, self.action_dim)
            except PeerError as exc:
                failure = self._fail_or_abstain(exc)
                decision = tensor_pb2.DECISION_ABSTAIN
                reason = f"policy failed on the first chunk, abstaining: {exc}"
                if speculation == "used":  # not used after all: the policy's episode is released below
                    speculation = "discarded"
                    self.policy.reset_in_background(episode_id, self.settings.reset_timeout_s)
        if speculative is not None:  # no Act: the chunk never leaves; release what the policy kept
            speculative.discard(self.settings.reset_timeout_s)

        timings["total"] = time.perf_counter() - start
        episode = Episode(
            episode_id=episode_id,
            state=EpisodeState.ACTING if decision == tensor_pb2.DECISION_ACT else EpisodeState.ABSTAINED,
            decision=decision,
            initial_decision=initial,
            reason=reason,
            instruction=decoded.instruction,
            policy_instruction=policy_instruction,
            tags=tags,
            started_at=self.wall_clock(),
            last_seen=self.clock(),
            bundle_id=route.bundle_id if route is not None else "",
            backbone_id=backbone_id,
            z_vis=None if z_vis is None else np.array(z_vis[0], dtype=np.float32),
            z_text=None if z_text is None else np.array(z_text[0], dtype=np.float32),
            enriched_instruction=route.think.enriched_instruction if route is not None else "",
            failure=failure,
        )
        if route is not None and route.think.HasField("z_text_think") and route.think.z_text_think.data:
            from att_wire.tensors import from_proto

            episode.z_text_think = np.array(
                from_proto(route.think.z_text_think, "think.z_text_think", dtype="float32", shape=(1, None))[
                    0
                ]
            )
        with self._lock:
            self._episodes[episode_id] = episode
            self._open += 1
        logger.info("episode %s started: %s (%s)", episode_id, DECISION_NAMES[decision], reason)
        return StartResult(
            episode_id, decision, initial, reason, route, first_chunk, timings, failure, speculation
        )

    def _policy_observation(
        self, observation: tensor_pb2.Observation, decoded: DecodedObservation, instruction: str
    ) -> tensor_pb2.Observation:
        if instruction == decoded.instruction:
            return observation
        # Think resolved to Act: the policy runs on the enriched prompt that the re-check accepted (Fig. 2).
        swapped = tensor_pb2.Observation()
        swapped.CopyFrom(observation)
        swapped.instruction = instruction
        return swapped

    # ---- Step ----------------------------------------------------------------------------------------------
    def step(self, episode_id: str, observation: tensor_pb2.Observation, deadline: Deadline) -> StepResult:
        start = time.perf_counter()
        ep = self._lookup(episode_id)
        decoded = observation_from_proto(observation, self.spec, field="observation")
        with ep.lock:  # one Step at a time per episode: the policy's per-episode state is sequential
            self._check_can_step(ep)
            if decoded.instruction != ep.instruction:
                raise ValueError(
                    "observation.instruction: differs from the episode's instruction (its routing decision covers only that one)"
                )
            t = time.perf_counter()
            try:
                actions = check_chunk(
                    self.policy.predict_chunk(
                        episode_id,
                        self._policy_observation(observation, decoded, ep.policy_instruction),
                        self.settings.chunk_length,
                        deadline.timeout(self.settings.policy_timeout_s, self.settings.answer_margin_s),
                    ),
                    self.action_dim,
                )
            except PeerError as exc:
                if exc.kind == "invalid":
                    raise ValueError(exc.detail.split(": ", 1)[-1]) from None
                ep.state = EpisodeState.POLICY_FAILED
                ep.failure = str(exc)
                ep.last_seen = self.clock()
                logger.warning("episode %s: policy failed at step %d: %s", episode_id, ep.steps + 1, exc)
                raise PolicyFailure(episode_id, exc) from None
            policy_s = time.perf_counter() - t
            ep.steps += 1
            ep.last_seen = self.clock()
            step_index = ep.steps
        timings = dict.fromkeys(STAGES, 0.0)
        timings["policy"] = policy_s
        timings["total"] = time.perf_counter() - start
        return StepResult(actions, step_index, timings)

    @staticmethod
    def _check_can_step(ep: Episode) -> None:
        if ep.state is EpisodeState.ACTING:
            return
        if ep.state is EpisodeState.ABSTAINED:
            raise EpisodeStateError(
                f"episode_id: episode {ep.episode_id} abstained ({ep.reason}); it has no actions"
            )
        if ep.state is EpisodeState.POLICY_FAILED:
            raise EpisodeStateError(
                f"episode_id: episode {ep.episode_id} ended after a policy failure: {ep.failure}"
            )
        raise EpisodeStateError(f"episode_id: episode {ep.episode_id} has ended ({ep.outcome})")

    # ---- EndEpisode ----------------------------------------------------------------------------------------
    def end_episode(
        self, episode_id: str, success: bool | None, deadline: Deadline | None = None
    ) -> EndResult:
        start = time.perf_counter()
        ep = self._lookup(episode_id)
        with ep.lock:
            if ep.state is EpisodeState.ENDED:
                raise EpisodeStateError(f"episode_id: episode {episode_id} has already ended ({ep.outcome})")
            recorded, reason = False, ""
            if ep.state is EpisodeState.ACTING:
                if success is None:
                    raise ValueError("outcome: must be EPISODE_OUTCOME_SUCCESS or EPISODE_OUTCOME_FAILURE")
                outcome = "success" if success else "failure"
                if self.store is None:
                    reason = "no episode store configured"
                elif ep.z_vis is None or ep.z_text is None:
                    reason = "the episode has no embeddings"
                else:
                    self.store.append(
                        EpisodeRecord(
                            episode_id=ep.episode_id,
                            z_vis=ep.z_vis,
                            z_text=ep.z_text,
                            success=bool(success),
                            z_text_think=ep.z_text_think,
                            decision=DECISION_NAMES[ep.decision],
                            initial_decision=DECISION_NAMES.get(ep.initial_decision, "unspecified"),
                            bundle_id=ep.bundle_id,
                            backbone_id=ep.backbone_id,
                            instruction=ep.instruction,
                            enriched_instruction=ep.enriched_instruction,
                            steps=ep.steps,
                            tags=ep.tags,
                            started_at=ep.started_at,
                            ended_at=self.wall_clock(),
                        )
                    )
                    recorded = True
            elif ep.state is EpisodeState.ABSTAINED:
                outcome = "abstained"
                reason = "the episode abstained: the policy never ran, so its outcome says nothing about the policy"
            else:
                outcome = "policy_failed"
                reason = f"the policy failed: {ep.failure}"
            with self._lock:
                # Not swept meanwhile (an expired episode was counted out there).
                if self._episodes.get(episode_id) is ep:
                    self._open -= 1
                ep.state = EpisodeState.ENDED
            ep.outcome = outcome
            ep.last_seen = self.clock()
        # Episode ids are fresh UUIDs, so a new episode has no policy state to clear and StartEpisode needs no
        # Reset (which would also drop the vision features Embed cached for the first chunk). Reset here frees
        # what the episode left in the policy (feature cache, retrieval state); failing to is not the caller's
        # problem.
        try:
            self.policy.reset(
                episode_id,
                (deadline or Deadline(None)).timeout(
                    self.settings.reset_timeout_s, self.settings.answer_margin_s
                ),
            )
        except PeerError as exc:
            logger.warning("episode %s: policy Reset after the end failed: %s", episode_id, exc)
        self.on_episode_closed(outcome)
        timings = dict.fromkeys(STAGES, 0.0)
        timings["total"] = time.perf_counter() - start
        return EndResult(recorded, ep.decision, reason, ep.steps, outcome, timings)
