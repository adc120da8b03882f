"""The gateway's episode table (no gRPC): episode ids, open episodes by id, per-owner quotas, expiry of idle episodes, and
ended episodes remembered a while so that a late call is answered precisely."""

from __future__ import annotations

import enum
import logging
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from detector.constants import Decision
from services.gateway.errors import EpisodeNotFound, TooManyEpisodes
from services.gateway.monitoring import EpisodeWatch
from services.gateway.settings import GatewaySettings
from services.gateway.timesteps import StepTimeline

logger = logging.getLogger(__name__)


class EpisodeState(enum.Enum):
    ACTING = "acting"
    ABSTAINED = "abstained"
    POLICY_FAILED = "policy_failed"
    MONITOR_STOPPED = "monitor_stopped"  # the run-time monitor's alarm ended it (on_alarm stop or think)
    ENDED = "ended"


@dataclass
class Episode:
    """One episode: how it was routed, its first-timestep embeddings (for the episode store) and how it runs."""

    episode_id: str
    state: EpisodeState
    decision: Decision
    initial_decision: Decision | None
    reason: str
    instruction: str
    policy_instruction: str  # what the policy is asked with: the robot's instruction, or Think's enriched one
    tags: dict[str, str]
    started_at: float  # wall clock
    last_seen: float  # the table's clock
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
    frame_encoding: str = ""  # raw, jpeg, png or mixed: how its first observation's frames travelled
    watch: EpisodeWatch | None = None  # the run-time monitor's state, when one watches this episode
    timeline: StepTimeline = field(default_factory=StepTimeline)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


class EpisodeTable:
    """Episodes by id. An episode not touched for ``episode_ttl_s`` expires (``on_expired`` is told); an ended
    one is remembered for ``ended_ttl_s``. Open episodes are counted, and per owner with a
    ``max_open_episodes_per_token``: an owner's StartEpisodes under way count from ``admit``."""

    def __init__(
        self,
        settings: GatewaySettings,
        clock: Callable[[], float],
        on_expired: Callable[[Episode], None] = lambda episode: None,
    ):
        self.settings = settings
        self.clock = clock
        self.on_expired = on_expired
        self._episodes: dict[str, Episode] = {}
        self._open = 0  # episodes in the table that have not ended (kept, not counted, per StartEpisode)
        # Per owner: open episodes plus StartEpisodes under way (counted when admitted, so parallel starts of one
        # owner cannot all pass the check); only owners with some, so it is bounded by the episodes.
        self._open_by_owner: dict[str, int] = {}
        self._lock = threading.Lock()
        self._last_sweep = clock()

    def open_episodes(self) -> int:
        with self._lock:
            return self._open

    def open_episodes_of(self, owner: str) -> int:
        """Open episodes (and StartEpisodes under way) of ``owner``; counted only with a
        max_open_episodes_per_token (0 otherwise)."""
        with self._lock:
            return self._open_by_owner.get(owner, 0)

    def get(self, episode_id: str) -> Episode | None:
        """The episode as the table holds it, whoever started it (for inspection; calls go through lookup)."""
        with self._lock:
            return self._episodes.get(episode_id)

    def episodes(self) -> list[Episode]:
        with self._lock:
            return list(self._episodes.values())

    # ---- opening and closing -------------------------------------------------------------------------------
    def admit(self, owner: str) -> str:
        """Room for one more episode of ``owner``, taken until ``add`` or ``withdraw``, and its id (a fresh UUID,
        so that no peer holds state of it yet); TooManyEpisodes if there is none."""
        self.sweep()
        if self.open_episodes() >= self.settings.max_episodes:
            raise TooManyEpisodes(f"episodes: {self.settings.max_episodes} episodes are open; end some first")
        limit = self.settings.max_open_episodes_per_token
        if limit is not None:
            with self._lock:
                n = self._open_by_owner.get(owner, 0)
                if n >= limit:
                    raise TooManyEpisodes(
                        f"episodes: at most {limit} open episodes per token (--max-open-episodes-per-token); "
                        f"{owner} has {n}: end one first"
                    )
                self._open_by_owner[owner] = n + 1
        return uuid.uuid4().hex

    def withdraw(self, owner: str) -> None:
        """An admitted StartEpisode that opened nothing."""
        with self._lock:
            self._release_owner(owner)

    def add(self, episode: Episode) -> None:
        """Opens an admitted episode."""
        with self._lock:
            self._episodes[episode.episode_id] = episode
            self._open += 1

    def end(self, episode: Episode) -> None:
        """The episode has ended: no longer open (unless it expired meanwhile, counted out then), remembered."""
        with self._lock:
            if self._episodes.get(episode.episode_id) is episode:
                self._open -= 1
                self._release_owner(episode.owner)
            episode.state = EpisodeState.ENDED

    def _release_owner(self, owner: str) -> None:
        """Under self._lock: one episode (or start) of ``owner`` fewer."""
        if self.settings.max_open_episodes_per_token is None:
            return
        n = self._open_by_owner.get(owner, 0) - 1
        if n > 0:
            self._open_by_owner[owner] = n
        else:
            self._open_by_owner.pop(owner, None)

    # ---- lookup and expiry ---------------------------------------------------------------------------------
    def lookup(self, episode_id: str, owner: str | None = None) -> Episode:
        """The episode; with ``owner`` given, only one that ``owner`` started: another's answers as unknown, so a
        caller learns nothing of the episodes of other tokens."""
        if not episode_id:
            raise ValueError("episode_id: must not be empty")
        self.sweep()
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

    def sweep(self, force: bool = False) -> None:
        """Drops live episodes idle past the TTL (they count as 'expired') and old ended ones; at most once a
        second (or per quarter TTL) unless ``force``."""
        now = self.clock()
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
            self.on_expired(ep)
