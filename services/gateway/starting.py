"""The StartEpisode pipeline (no gRPC): Embed -> Route without the observation -> only on a Think verdict,
ContinueRoute with it (Think once, re-score, resolve) -> on Act, the first chunk; shadow mode's candidate bundle
scores the same embeddings beside.

With ``speculative_first_chunk`` the first PredictChunk starts right after Embed instead, both in flight at once
(for a policy that does not share the embedding service's model): its chunk is returned only on Act for the same
instruction; on Abstain it is dropped and the policy's episode Reset, and after a Think that changed the
instruction the episode is Reset and asked again.
Fail-safe: if embedding, scoring or router is unreachable or past its deadline, the episode Abstains with the
reason (or, configured so, the call fails); the first chunk failing also Abstains. Act needs the router's Act.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from att_wire.observation import CheckedObservation
from detector.constants import Decision
from services.common.bundles import NoBundle, is_no_bundle
from services.common.peers import Deadline, PeerError, PeerFailure
from services.common.verdict import RouteVerdict, StageTimings
from services.gateway.episodes import Episode, EpisodeState
from services.gateway.errors import DownstreamFailure
from services.gateway.ports import (
    EmbeddingPeer,
    PendingChunk,
    PendingEmbed,
    PolicyChunkRequest,
    PolicyPeer,
    RouterPeer,
    ShadowPeer,
    WireObservation,
    check_chunk,
)
from services.gateway.results import StartResult
from services.gateway.settings import GatewaySettings

logger = logging.getLogger(__name__)

MAX_TAGS = 64
MAX_TAG_CHARS = 256


def check_tags(tags: Mapping[str, str]) -> dict[str, str]:
    if len(tags) > MAX_TAGS:
        raise ValueError(f"tags: at most {MAX_TAGS} tags, got {len(tags)}")
    for key, value in tags.items():
        if not key or len(key) > MAX_TAG_CHARS or len(value) > MAX_TAG_CHARS:
            raise ValueError(
                f"tags[{key[:40]!r}]: keys must be 1-{MAX_TAG_CHARS} characters, values at most {MAX_TAG_CHARS}"
            )
    return dict(tags)


def _as_the_clients_field(detail: str) -> str:
    """Embed's refusal names the observation as the first of its batch; the client sent it as ``observation``."""
    batch_field = "observations[0]"
    return "observation" + detail[len(batch_field) :] if detail.startswith(batch_field) else detail


@dataclass(frozen=True)
class StartRequest:
    """One StartEpisode as it was asked (the observation checked from its frames' headers, the tags too)."""

    episode_id: str
    observation: WireObservation
    checked: CheckedObservation
    tags: dict[str, str]
    deadline: Deadline
    started: float  # time.perf_counter() at the request's start
    owner: str = ""


@dataclass
class StartProgress:
    """What the stages of one StartEpisode have found out so far (the decision is Abstain until the router's Act)."""

    policy_instruction: str  # the robot's instruction, or Think's enriched one once Think resolved to Act
    timings: StageTimings = field(default_factory=StageTimings)
    embedding: PendingEmbed | None = None  # the Embed that left before the speculative chunk
    speculative: PendingChunk | None = None  # the speculative chunk, until used or dropped
    z_vis: np.ndarray | None = None  # (1, Dv)
    z_text: np.ndarray | None = None  # (1, Dt)
    backbone_id: str = ""
    verdict: RouteVerdict | None = None
    decision: Decision = Decision.ABSTAIN
    initial_decision: Decision | None = None
    reason: str = ""
    failure: PeerFailure | None = None
    first_chunk: np.ndarray | None = None
    speculation: str = ""  # "" (no speculative chunk), "used", "discarded"


class StartPipeline:
    def __init__(
        self,
        embedding: EmbeddingPeer,
        router: RouterPeer,
        policy: PolicyPeer,
        settings: GatewaySettings,
        *,
        action_dim: int | None = None,
        shadow: ShadowPeer | None = None,
    ):
        self.embedding = embedding
        self.router = router
        self.policy = policy
        self.settings = settings
        self.action_dim = action_dim
        self.shadow = shadow

    def run(self, request: StartRequest) -> StartProgress:
        """Every stage in turn; the speculative chunk, unless used, is discarded whatever happens."""
        progress = StartProgress(policy_instruction=request.checked.instruction)
        if self.settings.speculative_first_chunk:
            self._send_embed_and_first_chunk(request, progress)
        speculative = progress.speculative
        try:
            self._embed(request, progress)
            if progress.z_vis is not None and progress.z_text is not None:
                self._route(request, progress, progress.z_vis, progress.z_text)
            if progress.verdict is not None:
                self._take_verdict(progress, progress.verdict)
                self._shadow(request, progress, progress.verdict)
            if progress.decision is Decision.ACT:
                self._first_chunk(request, progress)
            # No Act: the chunk never leaves; release what the policy kept.
            if progress.speculative is not None:
                progress.speculative.discard(self.settings.reset_timeout_s)
        except BaseException:
            if speculative is not None:
                speculative.discard(self.settings.reset_timeout_s)
            raise
        progress.timings.total = time.perf_counter() - request.started
        return progress

    def _timeout(self, request: StartRequest, configured_s: float) -> float:
        return request.deadline.timeout(configured_s, self.settings.answer_margin_s)

    def _fail_or_abstain(self, error: PeerError) -> PeerFailure:
        if self.settings.fail_with_error:
            raise DownstreamFailure(error)
        return error.failure

    def _first_chunk_request(self, request: StartRequest, instruction: str) -> PolicyChunkRequest:
        return PolicyChunkRequest(
            request.episode_id, request.observation, instruction, self.settings.chunk_length
        )

    def _send_embed_and_first_chunk(self, request: StartRequest, progress: StartProgress) -> None:
        # Embed leaves first: it is on the critical path, and the chunk has Embed and Route to catch up.
        progress.embedding = self.embedding.start_embed(
            request.observation, request.episode_id, self._timeout(request, self.settings.embed_timeout_s)
        )
        # The first chunk overlaps Embed and Route instead of following them. It leaves the gateway only on the
        # router's Act for this observation and instruction; otherwise it is discarded and the policy's state of
        # the episode Reset.
        progress.speculative = self.policy.start_predict_chunk(
            self._first_chunk_request(request, request.checked.instruction),
            self._timeout(request, self.settings.policy_timeout_s),
        )
        progress.speculation = "discarded"

    def _embed(self, request: StartRequest, progress: StartProgress) -> None:
        pending = progress.embedding
        t = pending.started if pending is not None else time.perf_counter()
        try:
            if pending is not None:
                progress.z_vis, progress.z_text, progress.backbone_id = pending.result()
            else:
                progress.z_vis, progress.z_text, progress.backbone_id = self.embedding.embed(
                    request.observation,
                    request.episode_id,
                    self._timeout(request, self.settings.embed_timeout_s),
                )
        except PeerError as exc:
            if exc.kind == "invalid":  # the embedding service refused this observation: the client's problem
                raise ValueError(_as_the_clients_field(exc.remote_detail)) from None
            progress.failure = self._fail_or_abstain(exc)
            progress.reason = f"no evidence, abstaining: {exc}"
        progress.timings.embed = time.perf_counter() - t

    def _route(
        self, request: StartRequest, progress: StartProgress, z_vis: np.ndarray, z_text: np.ndarray
    ) -> None:
        """Route, and only on a Think verdict ContinueRoute with the observation (Think once, resolve)."""
        deadline = Deadline(self._timeout(request, self.settings.route_timeout_s))
        verdict = None
        try:
            verdict = self.router.route(request.episode_id, z_vis, z_text, deadline.timeout(float("inf")))
            if verdict.observation_needed:
                first = verdict
                verdict = self.router.continue_route(
                    request.episode_id, request.observation, deadline.timeout(float("inf"))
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
            progress.failure = self._fail_or_abstain(exc)
            progress.initial_decision = None if verdict is None else verdict.initial_decision
            progress.reason = f"no evidence, abstaining: {exc}"
            return
        progress.verdict = verdict

    def _take_verdict(self, progress: StartProgress, verdict: RouteVerdict) -> None:
        """The decision is the router's: Act only on its explicit Act."""
        if verdict.failure is not None:
            # The router abstained because one of its peers failed (scoring, Think): a downstream failure too.
            progress.failure = verdict.failure
            if self.settings.fail_with_error:
                kind = (
                    verdict.failure.kind if verdict.failure.kind in ("unavailable", "deadline") else "failed"
                )
                raise DownstreamFailure(PeerError(verdict.failure.peer, kind, verdict.reason))
        progress.timings.score = verdict.timings.score
        progress.timings.route = verdict.timings.route
        progress.timings.think = verdict.timings.think
        progress.initial_decision = verdict.initial_decision
        progress.reason = verdict.reason
        if verdict.decision is Decision.ACT:
            progress.decision = Decision.ACT
        elif verdict.decision is not Decision.ABSTAIN:  # THINK or nothing here would be a router bug
            said = "unspecified" if verdict.decision is None else verdict.decision.label
            progress.reason = f"router answered {said}, abstaining"
        think = verdict.think
        if think.ran and think.enriched_instruction and self.settings.act_with_enriched_instruction:
            # Think resolved to Act: the policy runs on the enriched prompt that the re-check accepted (Fig. 2).
            progress.policy_instruction = think.enriched_instruction

    def _shadow(self, request: StartRequest, progress: StartProgress, verdict: RouteVerdict) -> None:
        """Shadow mode: the candidate's first decision beside the served one; it never changes the episode."""
        if (
            self.shadow is None
            or progress.z_vis is None
            or progress.z_text is None
            or verdict.failure is not None
        ):
            return
        try:
            self.shadow.observe(
                request.episode_id,
                progress.z_vis,
                progress.z_text,
                verdict.bundle_id,
                verdict.initial_decision,
            )
        except Exception:  # noqa: BLE001 - a shadow that fails must not fail the episode it only watches
            logger.exception("shadow scoring failed for episode %s", request.episode_id)

    def _first_chunk(self, request: StartRequest, progress: StartProgress) -> None:
        """The Act answer's chunk: the speculative one if it answers the same instruction, else asked now. If
        it fails, the episode Abstains."""
        t = time.perf_counter()
        pending = progress.speculative
        try:
            if pending is not None and progress.policy_instruction == request.checked.instruction:
                actions = self._use_speculative_chunk(progress, pending)
            else:
                if pending is not None:
                    self._drop_speculative_chunk(request, progress, pending)
                actions = self.policy.predict_chunk(
                    self._first_chunk_request(request, progress.policy_instruction),
                    self._timeout(request, self.settings.policy_timeout_s),
                ).actions
                progress.timings.policy = time.perf_counter() - t
            progress.first_chunk = check_chunk(actions, self.action_dim)
        except PeerError as exc:
            progress.failure = self._fail_or_abstain(exc)
            progress.decision = Decision.ABSTAIN
            progress.reason = f"policy failed on the first chunk, abstaining: {exc}"
            if progress.speculation == "used":  # not used after all: release the policy's episode
                progress.speculation = "discarded"
                self.policy.reset_in_background(request.episode_id, self.settings.reset_timeout_s)

    @staticmethod
    def _use_speculative_chunk(progress: StartProgress, pending: PendingChunk) -> np.ndarray:
        # What asking now would compute: the same episode, observation and instruction.
        progress.speculative = None
        progress.speculation = "used"
        try:
            return pending.result().actions
        finally:
            # The call's own duration: it overlapped Embed and Route, so stages no longer add up.
            progress.timings.policy = pending.seconds()

    def _drop_speculative_chunk(
        self, request: StartRequest, progress: StartProgress, pending: PendingChunk
    ) -> None:
        # Think changed the instruction: that chunk answers the old one, and the policy may keep state from it,
        # so it ends and the episode is Reset before asking again.
        progress.speculative = None
        pending.cancel()
        try:
            pending.result()
        except PeerError:
            pass
        self.policy.reset(request.episode_id, self._timeout(request, self.settings.reset_timeout_s))


def opened_episode(request: StartRequest, progress: StartProgress, started_at: float, now: float) -> Episode:
    """The table's row of a started episode: acting on Act, abstained otherwise (its embeddings kept 1-D)."""
    verdict = progress.verdict
    z_text_think = verdict.think.z_text_think if verdict is not None else None
    return Episode(
        episode_id=request.episode_id,
        state=EpisodeState.ACTING if progress.decision is Decision.ACT else EpisodeState.ABSTAINED,
        decision=progress.decision,
        initial_decision=progress.initial_decision,
        reason=progress.reason,
        instruction=request.checked.instruction,
        policy_instruction=progress.policy_instruction,
        tags=request.tags,
        started_at=started_at,
        last_seen=now,
        bundle_id=verdict.bundle_id if verdict is not None else "",
        backbone_id=progress.backbone_id,
        z_vis=None if progress.z_vis is None else np.array(progress.z_vis[0], dtype=np.float32),
        z_text=None if progress.z_text is None else np.array(progress.z_text[0], dtype=np.float32),
        z_text_think=None if z_text_think is None else np.array(z_text_think[0], dtype=np.float32),
        enriched_instruction=verdict.think.enriched_instruction if verdict is not None else "",
        owner=request.owner,
        frame_encoding=request.checked.encoding(),
    )


def start_result(request: StartRequest, progress: StartProgress, monitored: bool) -> StartResult:
    return StartResult(
        request.episode_id,
        progress.decision,
        progress.initial_decision,
        progress.reason,
        progress.verdict,
        progress.first_chunk,
        progress.timings,
        progress.failure,
        progress.speculation,
        monitored,
    )
