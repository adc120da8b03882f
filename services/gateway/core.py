"""The episode API (no gRPC here): StartEpisode -> Step* -> EndEpisode over four peers, one unit per job.

- ``episodes.py``: the episode table (ids, owners and their quotas, expiry, ended episodes remembered);
- ``starting.py``: StartEpisode (Embed -> Route -> Think -> first chunk, speculative or not; shadow mode);
- ``stepping.py`` and ``timesteps.py``: Step (one in flight per episode, timesteps, real-time chunking);
- ``monitoring.py``: the run-time monitor and what its alarm does (stop, the episode's one Think, or log);
- ``recording.py``: EndEpisode's record in the episode store.

The peers are ports (``ports.py``), adapted over gRPC in ``peers.py``; what the calls raise is in ``errors.py``,
what they answer in ``results.py``, the settings in ``settings.py``. EndEpisode and expiry Reset the policy's
state of the episode.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping

from att_wire.observation import ObservationSpec, check_observation
from detector.monitor import StepMonitor
from services.common.peers import Deadline, PeerError
from services.common.verdict import StageTimings
from services.gateway.episodes import Episode, EpisodeState, EpisodeTable
from services.gateway.errors import EpisodeStateError
from services.gateway.monitoring import AlarmPolicy
from services.gateway.ports import EmbeddingPeer, PolicyPeer, RouterPeer, ShadowPeer, WireObservation
from services.gateway.recording import EpisodeRecorder
from services.gateway.results import EndResult, StartResult, StepResult
from services.gateway.settings import GatewaySettings
from services.gateway.starting import (
    StartPipeline,
    StartProgress,
    StartRequest,
    check_tags,
    opened_episode,
    start_result,
)
from services.gateway.stepping import StepRunner, check_step_request
from services.gateway.store import EpisodeStore

logger = logging.getLogger(__name__)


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
        monitor: StepMonitor | None = None,
    ):
        self.embedding = embedding
        self.router = router
        self.policy = policy
        self.shadow = shadow
        self.spec = spec
        self.settings = settings
        self.monitor = monitor  # the run-time monitor of the monitor bundle, or None
        self.clock = clock
        self.wall_clock = wall_clock
        # (outcome, bundle id the episode was routed on): the metrics count outcomes per bundle.
        self.on_episode_closed = on_episode_closed or (lambda outcome, bundle_id: None)
        self.alarms = (
            None
            if monitor is None
            else AlarmPolicy(
                monitor,
                embedding,
                settings.on_alarm,
                actions_per_chunk=settings.actions_per_chunk,
                think_timeout_s=settings.route_timeout_s,
                answer_margin_s=settings.answer_margin_s,
            )
        )
        self.table = EpisodeTable(settings, self._now, on_expired=self._expired)
        self.starting = StartPipeline(
            embedding, router, policy, settings, action_dim=action_dim, shadow=shadow
        )
        self.steps = StepRunner(policy, settings, action_dim=action_dim, alarms=self.alarms, clock=self._now)
        self.recorder = EpisodeRecorder(store, self._wall_now)

    # The units read the time through these, so that setting self.clock (or wall_clock) moves all of them.
    def _now(self) -> float:
        return self.clock()

    def _wall_now(self) -> float:
        return self.wall_clock()

    # ---- the episode table ---------------------------------------------------------------------------------
    def open_episodes(self) -> int:
        return self.table.open_episodes()

    def open_episodes_of(self, owner: str) -> int:
        """Open episodes (and StartEpisodes under way) of ``owner``; counted only with a
        max_open_episodes_per_token (0 otherwise)."""
        return self.table.open_episodes_of(owner)

    def expire_now(self) -> None:
        self.table.sweep(force=True)

    def _expired(self, episode: Episode) -> None:
        self.policy.reset_in_background(episode.episode_id, self.settings.reset_timeout_s)
        self.on_episode_closed("expired", episode.bundle_id)

    # ---- the calls -----------------------------------------------------------------------------------------
    def start_episode(
        self, observation: WireObservation, tags: Mapping[str, str], deadline: Deadline, owner: str = ""
    ) -> StartResult:
        """Opens an episode for ``owner`` (the caller, for --max-open-episodes-per-token)."""
        started = time.perf_counter()
        # Headers only: the gateway reads the instruction and forwards the frames as they came (never decoded).
        checked = check_observation(observation, self.spec, field="observation")
        tags = check_tags(tags)
        episode_id = self.table.admit(owner)
        try:
            request = StartRequest(episode_id, observation, checked, tags, deadline, started, owner)
            return self._open(request, self.starting.run(request))
        except BaseException:
            self.table.withdraw(owner)
            raise

    def _open(self, request: StartRequest, progress: StartProgress) -> StartResult:
        episode = opened_episode(request, progress, started_at=self.wall_clock(), now=self.clock())
        if self.alarms is not None and episode.state is EpisodeState.ACTING and episode.z_text is not None:
            episode.watch = self.alarms.watch(
                episode.z_vis, episode.z_text, episode.z_text_think is not None, progress.first_chunk
            )
        if progress.first_chunk is not None:
            episode.timeline.hand_out(progress.first_chunk, 0)  # StartEpisode's observation is timestep 0
        self.table.add(episode)
        logger.info("episode %s started: %s (%s)", episode.episode_id, episode.decision.label, episode.reason)
        return start_result(request, progress, monitored=episode.watch is not None)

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
        ``timestep``: when the observation was taken (pipelined clients): timesteps never go back, the same one
        again is a retry. ``rtc``: condition the chunk on the actions handed out before and not executed at
        ``timestep``, of which the robot executes ``inference_delay_steps`` while the chunk is computed
        (real-time chunking)."""
        started = time.perf_counter()
        check_step_request(timestep, rtc, inference_delay_steps)
        ep = self.table.lookup(episode_id, owner)
        checked = check_observation(observation, self.spec, field="observation")
        return self.steps.step(
            ep,
            observation,
            checked,
            deadline,
            timestep=timestep,
            rtc=rtc,
            inference_delay_steps=inference_delay_steps,
            started=started,
        )

    def end_episode(
        self,
        episode_id: str,
        success: bool | None,
        deadline: Deadline | None = None,
        owner: str | None = None,
    ) -> EndResult:
        """Ends (and records) an episode; ``owner`` set = only the caller that started it may end it."""
        started = time.perf_counter()
        ep = self.table.lookup(episode_id, owner)
        with ep.lock:
            if ep.state is EpisodeState.ENDED:
                raise EpisodeStateError(f"episode_id: episode {episode_id} has already ended ({ep.outcome})")
            closing = self.recorder.close(ep, success)
            self.table.end(ep)
            ep.outcome = closing.outcome
            ep.last_seen = self.clock()
        # Episode ids are fresh UUIDs (EpisodeTable.admit), so a new episode has no policy state to clear and
        # StartEpisode needs no Reset (which would also drop the vision features Embed cached for the first
        # chunk). Reset here frees what the episode left in the policy (feature cache, retrieval state); failing
        # to is not the caller's problem.
        try:
            self.policy.reset(
                episode_id,
                (deadline or Deadline(None)).timeout(
                    self.settings.reset_timeout_s, self.settings.answer_margin_s
                ),
            )
        except PeerError as exc:
            logger.warning("episode %s: policy Reset after the end failed: %s", episode_id, exc)
        self.on_episode_closed(closing.outcome, ep.bundle_id)
        timings = StageTimings(total=time.perf_counter() - started)
        return EndResult(closing.recorded, ep.decision, closing.reason, ep.steps, closing.outcome, timings)
