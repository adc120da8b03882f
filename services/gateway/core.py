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
Step: only for acting episodes; a policy failure ends that episode, others go on. With a run-time monitor
(services/gateway/monitoring.py), each Step's observation is scored from the z_vis the policy's chunk came with
and an alarm stops, Thinks or is logged (``on_alarm``).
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
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from att_wire.observation import DecodedObservation, ObservationSpec, observation_from_proto
from detector.constants import Decision
from services.common.bundles import NoBundle, is_no_bundle
from services.common.peers import Deadline, PeerError, PeerFailure
from services.common.think import ThinkTrace
from services.gateway.monitoring import MONITOR_REASON, ON_ALARM, EpisodeWatch, MonitorVerdict, verdict
from services.gateway.store import EpisodeRecord, EpisodeStore, StoreWriteError

logger = logging.getLogger(__name__)

MAX_TAGS = 64
MAX_TAG_CHARS = 256
# The robot's observation (att.v1.Observation) as it came: the core reads it decoded, the peers get it as is.
WireObservation = Any


class EpisodeNotFound(LookupError):
    """No such episode (never started, or expired)."""


class EpisodeStateError(RuntimeError):
    """The episode exists but cannot do this (abstained, ended, failed)."""


class StepInFlight(EpisodeStateError):
    """A Step of this episode is still in flight: a pipelined client asks for one chunk at a time, and the
    policy's per-episode state is sequential."""


class RTCUnavailable(EpisodeStateError):
    """A Step asked for real-time chunking and the policy cannot do it (its backbone has none)."""


class TimestepOutOfOrder(RuntimeError):
    """A Step's observation timestep lies before the episode's previous one (a stale or replayed request)."""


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
    MONITOR_STOPPED = "monitor_stopped"  # the run-time monitor's alarm ended it (on_alarm stop or think)
    ENDED = "ended"


@dataclass
class StageTimings:
    """Seconds per stage of one request (0 for a stage it did not run)."""

    embed: float = 0.0
    score: float = 0.0
    route: float = 0.0
    think: float = 0.0
    policy: float = 0.0
    total: float = 0.0


@dataclass(frozen=True)
class RouteVerdict:
    """The router's answer for an episode's first timestep."""

    decision: (
        Decision | None
    )  # ACT or ABSTAIN; THINK with observation_needed; None if the router said neither
    initial_decision: Decision | None  # the MLP's, before Think; None when nothing was classified
    reason: str
    bundle_id: str = ""
    score_vector: np.ndarray | None = None
    score_vector_names: tuple[str, ...] = ()
    probabilities: np.ndarray | None = None
    detector_scores: np.ndarray | None = None
    detector_names: tuple[str, ...] = ()
    think: ThinkTrace = field(default_factory=ThinkTrace)
    timings: StageTimings = field(default_factory=StageTimings)  # score, route, think, total
    # Set when a failure of one of the router's peers decided (e.g. scoring unavailable), not the detectors.
    failure: PeerFailure | None = None
    # Phase 1 said Think: the router needs the observation (continue_route) to decide.
    observation_needed: bool = False


class PendingEmbed(Protocol):
    """An Embed in flight (with the speculative first chunk: Embed leaves before that PredictChunk)."""

    started: float  # time.perf_counter() before the call left

    def result(self) -> tuple[np.ndarray, np.ndarray, str]:
        """What ``EmbeddingPeer.embed`` returns, or raises its PeerError."""
        ...


class EmbeddingPeer(Protocol):
    def embed(
        self, observation: WireObservation, episode_id: str, timeout_s: float
    ) -> tuple[np.ndarray, np.ndarray, str]:
        """(z_vis (1, Dv), z_text (1, Dt), backbone_id)."""
        ...

    def think(self, observation: WireObservation, timeout_s: float) -> tuple[str, np.ndarray | None]:
        """Embedding.Think on an observation: (enriched instruction, its z_text (1, Dt)); None when unparsed."""
        ...

    def start_embed(
        self, observation: WireObservation, episode_id: str, timeout_s: float
    ) -> PendingEmbed: ...


class RouterPeer(Protocol):
    def route(self, episode_id: str, z_vis: np.ndarray, z_text: np.ndarray, timeout_s: float) -> RouteVerdict:
        """Routes without the observation (it is large, and most episodes never Think)."""
        ...

    def continue_route(self, episode_id: str, observation: WireObservation, timeout_s: float) -> RouteVerdict:
        """After a verdict with ``observation_needed``: Think once on the observation, and resolve."""
        ...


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


@dataclass(frozen=True)
class RTCPrefix:
    """What a Step with real-time chunking sends the policy: the actions handed out before that the robot had not
    executed at the observation's timestep (float32 (H, action_dim)), and how many it executes meanwhile."""

    actions: np.ndarray
    inference_delay: int


def committed_leftover(handed_out: tuple[np.ndarray, int] | None, timestep: int) -> np.ndarray | None:
    """The actions of the chunk handed out (actions, from timestep) not yet executed at ``timestep``; None when
    none are left (the robot ran the chunk out) or the chunk starts after ``timestep``."""
    if handed_out is None:
        return None
    actions, from_timestep = handed_out
    executed = timestep - from_timestep
    if executed < 0 or executed >= len(actions):
        return None
    return actions[executed:]


class PolicyPeer(Protocol):
    def reset(self, episode_id: str, timeout_s: float) -> None: ...

    def reset_in_background(self, episode_id: str, timeout_s: float) -> None:
        """Reset without waiting (failures are logged): for episodes that expire."""
        ...

    def predict_chunk(
        self,
        episode_id: str,
        observation: WireObservation,
        instruction: str,
        chunk_length: int,
        timeout_s: float,
        rtc: RTCPrefix | None = None,
    ) -> np.ndarray:
        """A chunk for ``observation`` with ``instruction`` in place of its own (the same, or Think's); ``rtc``:
        conditioned on the committed actions (real-time chunking)."""
        ...

    def predict_chunk_with_vision(
        self,
        episode_id: str,
        observation: WireObservation,
        instruction: str,
        chunk_length: int,
        timeout_s: float,
        rtc: RTCPrefix | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``predict_chunk`` and the z_vis (1, Dv) pooled from the chunk's own vision pass (None if not sent)."""
        ...

    def start_predict_chunk(
        self, episode_id: str, observation: WireObservation, chunk_length: int, timeout_s: float
    ) -> PendingChunk:
        """PredictChunk without waiting for it."""
        ...


@dataclass(frozen=True)
class GatewaySettings:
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
    max_open_episodes_per_token: int | None = field(
        default=None,
        metadata={
            "help": "open episodes at most per caller (its token's name, or without tokens its host); beyond "
            "it StartEpisode answers RESOURCE_EXHAUSTED until one ends or expires. Unset = no cap"
        },
    )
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
    on_alarm: str = field(
        default="stop",
        metadata={
            "help": "what a run-time monitor alarm does (a bundle with a monitor given): 'stop' (end the episode "
            "with Abstain, reason monitor), 'think' (the episode's one Think, re-score, go on or stop), 'log'"
        },
    )
    actions_per_chunk: int = field(
        default=0,
        metadata={
            "help": "actions the robot executes of each chunk before it asks for the next (att sim / att robot "
            "--actions-per-chunk), for the monitor's env-step count and chunk disagreement; 0 = the whole chunk",
            "aliases": ("monitor-actions-per-chunk",),
        },
    )
    speculative_first_chunk: bool = field(
        default=False,
        metadata={
            "help": "start the first PredictChunk together with Embed (its chunk is returned only on Act; on "
            "Abstain it is dropped and the policy's episode Reset); off by itself when the policy is served by "
            "the embedding service (its first chunk reuses Embed's vision pass, so it must come after Embed)"
        },
    )
    replica_name: str = field(
        default="",
        metadata={
            "help": "this gateway's name among replicas (the pod name on Kubernetes): named in NOT_FOUND for an "
            "episode this replica does not hold, which tells the client to retry against the same address"
        },
    )

    def __post_init__(self) -> None:
        for name in (
            "embed_timeout_s",
            "route_timeout_s",
            "policy_timeout_s",
            "reset_timeout_s",
            "episode_ttl_s",
            "ended_ttl_s",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.on_downstream_failure not in ("abstain", "error"):
            raise ValueError(
                f"on_downstream_failure: must be 'abstain' or 'error', got {self.on_downstream_failure!r}"
            )
        if self.max_episodes < 1:
            raise ValueError(f"max_episodes: must be >= 1, got {self.max_episodes}")
        if self.max_open_episodes_per_token is not None and self.max_open_episodes_per_token < 1:
            raise ValueError(
                f"max_open_episodes_per_token: must be >= 1 or unset, got {self.max_open_episodes_per_token}"
            )
        if self.chunk_length < 0:
            raise ValueError(f"chunk_length: must be >= 0, got {self.chunk_length}")
        if self.on_alarm not in ON_ALARM:
            raise ValueError(f"on_alarm: must be one of {', '.join(ON_ALARM)}, got {self.on_alarm!r}")
        if self.actions_per_chunk < 0:
            raise ValueError(f"actions_per_chunk: must be >= 0, got {self.actions_per_chunk}")
        if not 0 <= self.answer_margin_s < self.embed_timeout_s:
            raise ValueError(f"answer_margin_s: must be in [0, embed_timeout_s), got {self.answer_margin_s}")

    @property
    def fail_with_error(self) -> bool:
        """A failing peer fails StartEpisode instead of making it Abstain."""
        return self.on_downstream_failure == "error"


@dataclass
class Episode:
    episode_id: str
    state: EpisodeState
    decision: Decision
    initial_decision: Decision | None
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
    policy_failure: str = ""  # what the policy's failure said, once it ended the episode at a Step
    outcome: str = ""
    owner: str = ""  # who started it, for the per-owner quota (the caller's token name or host)
    watch: EpisodeWatch | None = None  # the run-time monitor's state, when one watches this episode
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    # Pipelining: held by the one Step in flight (a second is refused, not queued); the last Step's timestep.
    stepping: threading.Lock = field(default_factory=threading.Lock, repr=False)
    last_timestep: int | None = None
    # Real-time chunking: the last chunk handed out with its first timestep, and the one before it (the basis
    # of a retried Step, whose first try already replaced the last).
    handed_out: tuple[np.ndarray, int] | None = None
    handed_out_before: tuple[np.ndarray, int] | None = None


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
    outcome: str  # success | failure | abstained | policy_failed
    timings: StageTimings


@dataclass
class _Starting:
    """One StartEpisode on its way through the steps of ``Gateway.start_episode``: what each finds out."""

    episode_id: str
    observation: WireObservation
    decoded: DecodedObservation
    tags: dict[str, str]
    deadline: Deadline
    started: float  # time.perf_counter() at the request's start
    owner: str = ""
    timings: StageTimings = field(default_factory=StageTimings)
    embedding: PendingEmbed | None = None  # the Embed that left before the speculative chunk
    speculative: PendingChunk | None = None  # the speculative chunk, until used or dropped
    z_vis: np.ndarray | None = None
    z_text: np.ndarray | None = None
    backbone_id: str = ""
    verdict: RouteVerdict | None = None
    decision: Decision = Decision.ABSTAIN
    initial_decision: Decision | None = None
    reason: str = ""
    failure: PeerFailure | None = None
    policy_instruction: str = ""
    first_chunk: np.ndarray | None = None
    speculation: str = ""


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


class ShadowPeer(Protocol):
    """Shadow mode's candidate bundle (``services.router.embedded.ShadowRouter``)."""

    bundle_id: str

    def set(self, name: str) -> str: ...

    def observe(
        self,
        episode_id: str,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        served_bundle_id: str,
        served: Decision | None,
    ) -> Decision | None: ...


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
        on_episode_closed: Callable[[str, str], None] | None = None,
        shadow: ShadowPeer | None = None,
        monitor: Any = None,
    ):
        self.embedding = embedding
        self.shadow = shadow
        self.router = router
        self.policy = policy
        self.spec = spec
        self.settings = settings
        self.action_dim = action_dim
        self.store = store
        self.clock = clock
        self.wall_clock = wall_clock
        # (outcome, bundle id the episode was routed on): the metrics count outcomes per bundle.
        self.on_episode_closed = on_episode_closed or (lambda outcome, bundle_id: None)
        self.monitor = monitor  # detector.monitor.StepMonitor of the monitor bundle, or None
        self._episodes: dict[str, Episode] = {}
        self._open = 0  # episodes in the table that have not ended (kept, not counted, per StartEpisode)
        # Per owner: open episodes plus StartEpisodes under way (counted when admitted, so parallel starts of one
        # owner cannot all pass the check); only owners with some, so it is bounded by the episodes.
        self._open_by_owner: dict[str, int] = {}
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
                    self._release_owner(ep.owner)
                    expired.append(ep)
        for ep in expired:
            logger.info(
                "episode %s expired after %.0f s idle (%s)", ep.episode_id, now - ep.last_seen, ep.state.value
            )
            self.policy.reset_in_background(ep.episode_id, self.settings.reset_timeout_s)
            self.on_episode_closed("expired", ep.bundle_id)

    def expire_now(self) -> None:
        self._sweep(self.clock(), force=True)

    def open_episodes(self) -> int:
        with self._lock:
            return self._open

    def open_episodes_of(self, owner: str) -> int:
        """Open episodes (and StartEpisodes under way) of ``owner``; counted only with a
        max_open_episodes_per_token (0 otherwise)."""
        with self._lock:
            return self._open_by_owner.get(owner, 0)

    def _admit_owner(self, owner: str) -> None:
        limit = self.settings.max_open_episodes_per_token
        if limit is None:
            return
        with self._lock:
            n = self._open_by_owner.get(owner, 0)
            if n >= limit:
                raise TooManyEpisodes(
                    f"episodes: at most {limit} open episodes per token (--max-open-episodes-per-token); "
                    f"{owner} has {n}: end one first"
                )
            self._open_by_owner[owner] = n + 1

    def _release_owner(self, owner: str) -> None:
        """Under self._lock: one episode (or start) of ``owner`` fewer."""
        if self.settings.max_open_episodes_per_token is None:
            return
        n = self._open_by_owner.get(owner, 0) - 1
        if n > 0:
            self._open_by_owner[owner] = n
        else:
            self._open_by_owner.pop(owner, None)

    def _lookup(self, episode_id: str, owner: str | None = None) -> Episode:
        """The episode; with ``owner`` given, only one that ``owner`` started: another's answers as unknown, so a
        caller learns nothing of the episodes of other tokens."""
        if not episode_id:
            raise ValueError("episode_id: must not be empty")
        now = self.clock()
        self._sweep(now)
        with self._lock:
            ep = self._episodes.get(episode_id)
        if ep is None or (owner is not None and ep.owner != owner):
            if self.settings.replica_name:  # one of several gateways: the episode may well be open on another
                raise EpisodeNotFound(
                    f"episode_id: no episode {episode_id!r} on gateway replica {self.settings.replica_name!r} "
                    "(never started, expired, or started on another replica): retry against the same address "
                    "over the channel that started it, which the gateway Service keeps on one replica"
                )
            raise EpisodeNotFound(f"episode_id: no episode {episode_id!r} (never started, or expired)")
        return ep

    # ---- StartEpisode --------------------------------------------------------------------------------------
    def _timeout(self, deadline: Deadline, configured_s: float) -> float:
        return deadline.timeout(configured_s, self.settings.answer_margin_s)

    def _fail_or_abstain(self, error: PeerError) -> PeerFailure:
        if self.settings.fail_with_error:
            raise DownstreamFailure(error)
        return error.failure

    def start_episode(
        self, observation: WireObservation, tags: Mapping[str, str], deadline: Deadline, owner: str = ""
    ) -> StartResult:
        """Opens an episode for ``owner`` (the caller, for --max-open-episodes-per-token)."""
        started = time.perf_counter()
        decoded = observation_from_proto(observation, self.spec, field="observation")
        tags = check_tags(tags)
        self._sweep(self.clock())
        if self.open_episodes() >= self.settings.max_episodes:
            raise TooManyEpisodes(f"episodes: {self.settings.max_episodes} episodes are open; end some first")
        self._admit_owner(owner)
        try:
            return self._start_episode(owner, observation, decoded, tags, deadline, started)
        except BaseException:
            with self._lock:
                self._release_owner(owner)
            raise

    def _start_episode(
        self,
        owner: str,
        observation: WireObservation,
        decoded: DecodedObservation,
        tags: dict[str, str],
        deadline: Deadline,
        started: float,
    ) -> StartResult:
        start = _Starting(
            uuid.uuid4().hex,
            observation,
            decoded,
            tags,
            deadline,
            started,
            owner=owner,
            policy_instruction=decoded.instruction,
        )
        if self.settings.speculative_first_chunk:
            self._send_embed_and_first_chunk(start)
        speculative = start.speculative
        try:
            self._embed(start)
            if start.z_vis is not None and start.z_text is not None:
                self._route(start, start.z_vis, start.z_text)
            if start.verdict is not None:
                self._take_verdict(start, start.verdict)
                self._shadow(start, start.verdict)
            if start.decision is Decision.ACT:
                self._first_chunk(start)
            if start.speculative is not None:  # no Act: the chunk never leaves; release what the policy kept
                start.speculative.discard(self.settings.reset_timeout_s)
            return self._open_episode(start)
        except BaseException:
            if speculative is not None:
                speculative.discard(self.settings.reset_timeout_s)
            raise

    def _shadow(self, start: _Starting, verdict: RouteVerdict) -> None:
        """Shadow mode: the candidate's first decision beside the served one; it never changes the episode."""
        if self.shadow is None or start.z_vis is None or start.z_text is None or verdict.failure is not None:
            return
        try:
            self.shadow.observe(
                start.episode_id, start.z_vis, start.z_text, verdict.bundle_id, verdict.initial_decision
            )
        except Exception:  # noqa: BLE001 - a shadow that fails must not fail the episode it only watches
            logger.exception("shadow scoring failed for episode %s", start.episode_id)

    def _send_embed_and_first_chunk(self, start: _Starting) -> None:
        # Embed leaves first: it is on the critical path, and the chunk has Embed and Route to catch up.
        start.embedding = self.embedding.start_embed(
            start.observation, start.episode_id, self._timeout(start.deadline, self.settings.embed_timeout_s)
        )
        # The first chunk overlaps Embed and Route instead of following them. It leaves the gateway only on the
        # router's Act for this observation and instruction; otherwise it is discarded and the policy's state of
        # the episode Reset.
        start.speculative = self.policy.start_predict_chunk(
            start.episode_id,
            start.observation,
            self.settings.chunk_length,
            self._timeout(start.deadline, self.settings.policy_timeout_s),
        )
        start.speculation = "discarded"

    def _embed(self, start: _Starting) -> None:
        t = start.embedding.started if start.embedding is not None else time.perf_counter()
        try:
            if start.embedding is not None:
                start.z_vis, start.z_text, start.backbone_id = start.embedding.result()
            else:
                start.z_vis, start.z_text, start.backbone_id = self.embedding.embed(
                    start.observation,
                    start.episode_id,
                    self._timeout(start.deadline, self.settings.embed_timeout_s),
                )
        except PeerError as exc:
            if exc.kind == "invalid":  # the embedding service refused this observation: the client's problem
                raise ValueError(exc.remote_detail) from None
            start.failure = self._fail_or_abstain(exc)
            start.reason = f"no evidence, abstaining: {exc}"
        start.timings.embed = time.perf_counter() - t

    def _route(self, start: _Starting, z_vis: np.ndarray, z_text: np.ndarray) -> None:
        """Route, and only on a Think verdict ContinueRoute with the observation (Think once, resolve)."""
        deadline = Deadline(self._timeout(start.deadline, self.settings.route_timeout_s))
        verdict = None
        try:
            verdict = self.router.route(start.episode_id, z_vis, z_text, deadline.timeout(float("inf")))
            if verdict.observation_needed:
                first = verdict
                verdict = self.router.continue_route(
                    start.episode_id, start.observation, deadline.timeout(float("inf"))
                )
                verdict = replace(
                    verdict,
                    timings=replace(
                        verdict.timings,
                        score=first.timings.score,
                        route=first.timings.route + verdict.timings.route,
                        total=first.timings.total + verdict.timings.total,
                    ),
                )
        except PeerError as exc:
            if exc.code == "FAILED_PRECONDITION" and is_no_bundle(exc.remote_detail):
                raise NoBundle(exc.remote_detail) from None  # collection mode: nothing to route with yet
            start.failure = self._fail_or_abstain(exc)
            start.initial_decision = None if verdict is None else verdict.initial_decision
            start.reason = f"no evidence, abstaining: {exc}"
            return
        start.verdict = verdict

    def _take_verdict(self, start: _Starting, verdict: RouteVerdict) -> None:
        """The decision is the router's: Act only on its explicit Act."""
        if verdict.failure is not None:
            # The router abstained because one of its peers failed (scoring, Think): a downstream failure too.
            start.failure = verdict.failure
            if self.settings.fail_with_error:
                kind = (
                    verdict.failure.kind if verdict.failure.kind in ("unavailable", "deadline") else "failed"
                )
                raise DownstreamFailure(PeerError(verdict.failure.peer, kind, verdict.reason))
        start.timings.score = verdict.timings.score
        start.timings.route = verdict.timings.route
        start.timings.think = verdict.timings.think
        start.initial_decision = verdict.initial_decision
        start.reason = verdict.reason
        if verdict.decision is Decision.ACT:
            start.decision = Decision.ACT
        elif verdict.decision is not Decision.ABSTAIN:  # THINK or nothing here would be a router bug
            said = "unspecified" if verdict.decision is None else verdict.decision.label
            start.reason = f"router answered {said}, abstaining"
        think = verdict.think
        if think.ran and think.enriched_instruction and self.settings.act_with_enriched_instruction:
            # Think resolved to Act: the policy runs on the enriched prompt that the re-check accepted (Fig. 2).
            start.policy_instruction = think.enriched_instruction

    def _first_chunk(self, start: _Starting) -> None:
        """The Act answer's chunk: the speculative one if it answers the same instruction, else asked now. If
        it fails, the episode Abstains."""
        t = time.perf_counter()
        try:
            if start.speculative is not None and start.policy_instruction == start.decoded.instruction:
                actions = self._use_speculative_chunk(start, start.speculative)
            else:
                if start.speculative is not None:
                    self._drop_speculative_chunk(start, start.speculative)
                actions = self.policy.predict_chunk(
                    start.episode_id,
                    start.observation,
                    start.policy_instruction,
                    self.settings.chunk_length,
                    self._timeout(start.deadline, self.settings.policy_timeout_s),
                )
                start.timings.policy = time.perf_counter() - t
            start.first_chunk = check_chunk(actions, self.action_dim)
        except PeerError as exc:
            start.failure = self._fail_or_abstain(exc)
            start.decision = Decision.ABSTAIN
            start.reason = f"policy failed on the first chunk, abstaining: {exc}"
            if start.speculation == "used":  # not used after all: release the policy's episode
                start.speculation = "discarded"
                self.policy.reset_in_background(start.episode_id, self.settings.reset_timeout_s)

    def _use_speculative_chunk(self, start: _Starting, pending: PendingChunk) -> np.ndarray:
        # What asking now would compute: the same episode, observation and instruction.
        start.speculative = None
        start.speculation = "used"
        try:
            return pending.result()
        finally:
            # The call's own duration: it overlapped Embed and Route, so stages no longer add up.
            start.timings.policy = pending.seconds()

    def _drop_speculative_chunk(self, start: _Starting, pending: PendingChunk) -> None:
        # Think changed the instruction: that chunk answers the old one, and the policy may keep state from it,
        # so it ends and the episode is Reset before asking again.
        start.speculative = None
        pending.cancel()
        try:
            pending.result()
        except PeerError:
            pass
        self.policy.reset(start.episode_id, self._timeout(start.deadline, self.settings.reset_timeout_s))

    def _open_episode(self, start: _Starting) -> StartResult:
        start.timings.total = time.perf_counter() - start.started
        verdict = start.verdict
        z_text_think = verdict.think.z_text_think if verdict is not None else None
        episode = Episode(
            episode_id=start.episode_id,
            state=EpisodeState.ACTING if start.decision is Decision.ACT else EpisodeState.ABSTAINED,
            decision=start.decision,
            initial_decision=start.initial_decision,
            reason=start.reason,
            instruction=start.decoded.instruction,
            policy_instruction=start.policy_instruction,
            tags=start.tags,
            started_at=self.wall_clock(),
            last_seen=self.clock(),
            bundle_id=verdict.bundle_id if verdict is not None else "",
            backbone_id=start.backbone_id,
            z_vis=None if start.z_vis is None else np.array(start.z_vis[0], dtype=np.float32),
            z_text=None if start.z_text is None else np.array(start.z_text[0], dtype=np.float32),
            z_text_think=None if z_text_think is None else np.array(z_text_think[0], dtype=np.float32),
            enriched_instruction=verdict.think.enriched_instruction if verdict is not None else "",
            owner=start.owner,
        )
        monitored = self._watch(episode, start.first_chunk)
        if start.first_chunk is not None:
            episode.handed_out = (start.first_chunk, 0)  # StartEpisode's observation is timestep 0
        with self._lock:
            self._episodes[start.episode_id] = episode
            self._open += 1
        logger.info("episode %s started: %s (%s)", start.episode_id, start.decision.label, start.reason)
        return StartResult(
            start.episode_id,
            start.decision,
            start.initial_decision,
            start.reason,
            verdict,
            start.first_chunk,
            start.timings,
            start.failure,
            start.speculation,
            monitored,
        )

    # ---- Step ----------------------------------------------------------------------------------------------
    def step(
        self,
        episode_id: str,
        observation: WireObservation,
        deadline: Deadline,
        owner: str | None = None,
        timestep: int | None = None,
        rtc: bool = False,
        inference_delay_steps: int = 0,
    ) -> StepResult:
        """One chunk of an acting episode; ``owner`` set = only the caller that started it may step it.
        ``timestep``: when the observation was taken (pipelined clients), see :meth:`_take_timestep`.
        ``rtc``: condition the chunk on the actions handed out before and not executed at ``timestep``, of which
        the robot executes ``inference_delay_steps`` while the chunk is computed (real-time chunking)."""
        start = time.perf_counter()
        if timestep is not None and timestep < 0:
            raise ValueError(f"timestep: must be >= 0, got {timestep}")
        if inference_delay_steps < 0:
            raise ValueError(f"inference_delay_steps: must be >= 0, got {inference_delay_steps}")
        if inference_delay_steps and not rtc:
            raise ValueError("inference_delay_steps: only with rtc")
        if rtc and timestep is None:
            raise ValueError("timestep: is required with rtc (the committed actions are counted from it)")
        ep = self._lookup(episode_id, owner)
        decoded = observation_from_proto(observation, self.spec, field="observation")
        if not ep.stepping.acquire(blocking=False):
            raise StepInFlight(
                f"episode_id: episode {episode_id} already has a Step in flight; at most one at a time per "
                "episode (send the next when its chunk has arrived)"
            )
        try:
            return self._step(ep, observation, decoded, deadline, timestep, start, rtc, inference_delay_steps)
        finally:
            ep.stepping.release()

    def _step(
        self,
        ep: Episode,
        observation: WireObservation,
        decoded: DecodedObservation,
        deadline: Deadline,
        timestep: int | None,
        start: float,
        rtc: bool = False,
        inference_delay_steps: int = 0,
    ) -> StepResult:
        episode_id = ep.episode_id
        with ep.lock:  # one Step at a time per episode: the policy's per-episode state is sequential
            self._check_can_step(ep)
            retry = timestep is not None and timestep == ep.last_timestep
            self._take_timestep(ep, timestep)
            prefix = self._rtc_prefix(ep, timestep, retry, inference_delay_steps) if rtc else None
            if decoded.instruction != ep.instruction:
                raise ValueError(
                    "observation.instruction: differs from the episode's instruction (its routing decision covers only that one)"
                )
            t = time.perf_counter()
            z_vis = None
            try:
                if ep.watch is None:
                    chunk = self.policy.predict_chunk(
                        episode_id,
                        observation,
                        ep.policy_instruction,
                        self.settings.chunk_length,
                        self._timeout(deadline, self.settings.policy_timeout_s),
                        **({"rtc": prefix} if prefix is not None else {}),
                    )
                else:  # the chunk's own vision pass gives the monitor its z_vis
                    chunk, z_vis = self.policy.predict_chunk_with_vision(
                        episode_id,
                        observation,
                        ep.policy_instruction,
                        self.settings.chunk_length,
                        self._timeout(deadline, self.settings.policy_timeout_s),
                        **({"rtc": prefix} if prefix is not None else {}),
                    )
                actions = check_chunk(chunk, self.action_dim)
            except PeerError as exc:
                if exc.kind == "invalid":
                    raise ValueError(exc.remote_detail) from None
                if (
                    prefix is not None and exc.code == "FAILED_PRECONDITION"
                ):  # the episode goes on without RTC
                    raise RTCUnavailable(f"rtc: the policy cannot: {exc.remote_detail}") from None
                ep.state = EpisodeState.POLICY_FAILED
                ep.policy_failure = str(exc)
                ep.last_seen = self.clock()
                logger.warning("episode %s: policy failed at step %d: %s", episode_id, ep.steps + 1, exc)
                raise PolicyFailure(episode_id, exc) from None
            policy_s = time.perf_counter() - t
            ep.steps += 1
            ep.last_seen = self.clock()
            step_index = ep.steps
            monitored = None
            if ep.watch is not None:
                monitored = self._monitor_step(ep, observation, z_vis, actions, deadline)
            if timestep is not None and (monitored is None or not monitored.stopped):
                if not retry:
                    ep.handed_out_before = ep.handed_out
                ep.handed_out = (actions, timestep)
        return StepResult(
            None if monitored is not None and monitored.stopped else actions,
            step_index,
            StageTimings(policy=policy_s, total=time.perf_counter() - start),
            monitored,
            actions_from_timestep=timestep,
        )

    # ---- the run-time monitor ------------------------------------------------------------------------------
    def _watch(self, episode: Episode, first_chunk: np.ndarray | None) -> bool:
        """Start watching an acting episode (a monitor loaded and the episode's text embedding known)."""
        if self.monitor is None or episode.state is not EpisodeState.ACTING or episode.z_text is None:
            return False
        episode.watch = EpisodeWatch(self.monitor, episode.z_text, self.settings.actions_per_chunk)
        if episode.z_vis is not None:  # the first frame is the trace's first chunk boundary
            episode.watch.record(episode.z_vis, 0, float("nan"))
        if episode.z_text_think is not None:
            episode.watch.think_ran = True  # the episode's one Think ran at the start
        if first_chunk is not None:
            episode.watch.handed_out(first_chunk)
        return True

    def _monitor_step(
        self,
        ep: Episode,
        observation: WireObservation,
        z_vis: np.ndarray | None,
        actions: np.ndarray,
        deadline: Deadline,
    ) -> MonitorVerdict:
        """Score the Step's observation and act on an alarm (on_alarm); called with the episode's lock held."""
        watch = ep.watch
        if watch is None:  # only called for watched episodes
            raise RuntimeError("episode is not watched")
        try:
            step = watch.score(z_vis, actions)
        except ValueError as exc:  # a z_vis of the wrong size from the policy: no score, say so
            step, reason = None, f"monitor could not score this step: {exc}"
        else:
            reason = (
                "" if step is not None else "the policy sent no z_vis: the monitor could not score this step"
            )
        if step is None or not step.fired:
            watch.handed_out(actions)
            return verdict(self.monitor, step, "continue", reason)
        watch.alarms += 1
        fired = ", ".join(step.fired_signals)
        action = self.settings.on_alarm
        if action == "log":
            watch.handed_out(actions)
            return verdict(self.monitor, step, "log", f"monitor alarm ({fired}), logged only")
        if action == "think" and not watch.think_ran and z_vis is not None:
            watch.think_ran = True
            try:
                enriched, z_text = self.embedding.think(
                    observation, self._timeout(deadline, self.settings.route_timeout_s)
                )
            except PeerError as exc:
                return self._monitor_stop(ep, step, f"monitor alarm ({fired}); Think failed: {exc}")
            if z_text is None:
                return self._monitor_stop(ep, step, f"monitor alarm ({fired}); Think did not parse")
            again = watch.rescore_with_text(np.asarray(z_text).reshape(-1), z_vis, actions)
            ep.z_text_think = np.asarray(z_text, dtype=np.float32).reshape(-1)
            ep.enriched_instruction = enriched
            if not again.fired:
                watch.handed_out(actions)
                # The scores are the re-scored step's; fired says the alarm went off at this step (and why).
                passed = verdict(
                    self.monitor, again, "think", f"monitor alarm ({fired}); after Think the step passes"
                )
                return replace(passed, fired=True, fired_signals=step.fired_signals)
            return self._monitor_stop(
                ep, again, f"monitor alarm ({fired}); after Think still ({', '.join(again.fired_signals)})"
            )
        why = "the episode's one Think already ran" if action == "think" else "on_alarm stop"
        return self._monitor_stop(ep, step, f"monitor alarm ({fired}); {why}")

    def _monitor_stop(self, ep: Episode, step: Any, detail: str) -> MonitorVerdict:
        ep.state = EpisodeState.MONITOR_STOPPED
        ep.decision = Decision.ABSTAIN
        ep.reason = f"{MONITOR_REASON}: {detail}"
        logger.info("episode %s stopped by the monitor at step %d: %s", ep.episode_id, ep.steps, detail)
        return verdict(self.monitor, step, "stop", ep.reason)

    @staticmethod
    def _rtc_prefix(
        ep: Episode, timestep: int | None, retry: bool, inference_delay_steps: int
    ) -> RTCPrefix | None:
        """The committed actions of the chunk the robot is executing at ``timestep`` (None when it has none
        left: the chunk is then unconditioned). A retry of a Step counts from the chunk before its first try's."""
        if timestep is None:
            return None
        basis = ep.handed_out_before if retry and ep.steps > 0 else ep.handed_out
        leftover = committed_leftover(basis, timestep)
        if leftover is None:
            return None
        return RTCPrefix(
            np.ascontiguousarray(leftover, dtype=np.float32), min(inference_delay_steps, len(leftover))
        )

    @staticmethod
    def _take_timestep(ep: Episode, timestep: int | None) -> None:
        """Timesteps never go back: an observation older than the previous Step's is stale (its chunk would be
        for actions the robot has executed already). The same timestep again is a retry and is answered."""
        if timestep is None:
            return
        if ep.last_timestep is not None and timestep < ep.last_timestep:
            raise TimestepOutOfOrder(
                f"timestep: {timestep} is before the episode's previous Step at timestep {ep.last_timestep}; "
                "timesteps never go back"
            )
        ep.last_timestep = timestep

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
                f"episode_id: episode {ep.episode_id} ended after a policy failure: {ep.policy_failure}"
            )
        if ep.state is EpisodeState.MONITOR_STOPPED:
            raise EpisodeStateError(
                f"episode_id: episode {ep.episode_id} was stopped by the monitor at step {ep.steps} ({ep.reason})"
            )
        raise EpisodeStateError(f"episode_id: episode {ep.episode_id} has ended ({ep.outcome})")

    # ---- EndEpisode ----------------------------------------------------------------------------------------
    def _record(self, record: EpisodeRecord) -> tuple[bool, str]:
        """(recorded, reason): a store that cannot write is said so to the robot, never a silent loss."""
        if self.store is None:
            return False, "not recorded: this gateway has no episode store"
        try:
            self.store.append(record)
        except StoreWriteError as exc:
            logger.error("episode %s: outcome NOT recorded: %s", record.episode_id, exc)
            return False, f"not recorded: {exc.strerror}"
        return True, ""

    def end_episode(
        self,
        episode_id: str,
        success: bool | None,
        deadline: Deadline | None = None,
        owner: str | None = None,
    ) -> EndResult:
        """Ends (and records) an episode; ``owner`` set = only the caller that started it may end it."""
        start = time.perf_counter()
        ep = self._lookup(episode_id, owner)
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
                    recorded, reason = self._record(
                        EpisodeRecord(
                            episode_id=ep.episode_id,
                            z_vis=ep.z_vis,
                            z_text=ep.z_text,
                            success=bool(success),
                            z_text_think=ep.z_text_think,
                            decision=ep.decision.label,
                            initial_decision=(
                                "unspecified" if ep.initial_decision is None else ep.initial_decision.label
                            ),
                            bundle_id=ep.bundle_id,
                            backbone_id=ep.backbone_id,
                            instruction=ep.instruction,
                            enriched_instruction=ep.enriched_instruction,
                            steps=ep.steps,
                            tags=ep.tags,
                            started_at=ep.started_at,
                            ended_at=self.wall_clock(),
                            **((ep.watch.trace() or {}) if ep.watch is not None else {}),
                        )
                    )
            elif ep.state is EpisodeState.MONITOR_STOPPED:
                outcome = "monitor_stopped"
                reason = f"stopped by the monitor at step {ep.steps}: {ep.reason}"
            elif ep.state is EpisodeState.ABSTAINED:
                outcome = "abstained"
                reason = "the episode abstained: the policy never ran, so its outcome says nothing about the policy"
            else:
                outcome = "policy_failed"
                reason = f"the policy failed: {ep.policy_failure}"
            with self._lock:
                # Not swept meanwhile (an expired episode was counted out there).
                if self._episodes.get(episode_id) is ep:
                    self._open -= 1
                    self._release_owner(ep.owner)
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
                self._timeout(deadline or Deadline(None), self.settings.reset_timeout_s),
            )
        except PeerError as exc:
            logger.warning("episode %s: policy Reset after the end failed: %s", episode_id, exc)
        self.on_episode_closed(outcome, ep.bundle_id)
        timings = StageTimings(total=time.perf_counter() - start)
        return EndResult(recorded, ep.decision, reason, ep.steps, outcome, timings)
