"""What EndEpisode records (no gRPC): an acted episode's first-timestep embeddings, its outcome and how it was
routed, as one EpisodeRecord in the episode store; for any other episode, or a store that cannot write, the
reason it was not recorded."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from services.gateway.episodes import Episode, EpisodeState
from services.gateway.store import EpisodeRecord, EpisodeStore, StoreWriteError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Closing:
    """How an episode ends: its outcome (success | failure | abstained | policy_failed | monitor_stopped),
    whether the store has it, and the reason when not."""

    outcome: str
    recorded: bool
    reason: str


class EpisodeRecorder:
    """Writes ended episodes to ``store`` (None: this gateway records nothing); ``wall_clock`` dates the end."""

    def __init__(self, store: EpisodeStore | None, wall_clock: Callable[[], float]):
        self.store = store
        self.wall_clock = wall_clock

    def close(self, ep: Episode, success: bool | None) -> Closing:
        """The ending of ``ep`` (not ended yet), recorded when it acted; ``success`` is the robot's outcome,
        required then."""
        if ep.state is EpisodeState.ACTING:
            if success is None:
                raise ValueError("outcome: must be EPISODE_OUTCOME_SUCCESS or EPISODE_OUTCOME_FAILURE")
            outcome = "success" if success else "failure"
            if self.store is None:
                return Closing(outcome, False, "no episode store configured")
            if ep.z_vis is None or ep.z_text is None:
                return Closing(outcome, False, "the episode has no embeddings")
            recorded, reason = self._write(self.store, self.record_of(ep, success))
            return Closing(outcome, recorded, reason)
        if ep.state is EpisodeState.MONITOR_STOPPED:
            return Closing(
                "monitor_stopped", False, f"stopped by the monitor at step {ep.steps}: {ep.reason}"
            )
        if ep.state is EpisodeState.ABSTAINED:
            return Closing(
                "abstained",
                False,
                "the episode abstained: the policy never ran, so its outcome says nothing about the policy",
            )
        return Closing("policy_failed", False, f"the policy failed: {ep.policy_failure}")

    def record_of(self, ep: Episode, success: bool) -> EpisodeRecord:
        """The store's row of an acted episode (its embeddings known), the monitor's trace included."""
        if ep.z_vis is None or ep.z_text is None:
            raise ValueError(f"episode {ep.episode_id} has no embeddings")
        return EpisodeRecord(
            episode_id=ep.episode_id,
            z_vis=ep.z_vis,
            z_text=ep.z_text,
            success=bool(success),
            z_text_think=ep.z_text_think,
            decision=ep.decision.label,
            initial_decision="unspecified" if ep.initial_decision is None else ep.initial_decision.label,
            bundle_id=ep.bundle_id,
            backbone_id=ep.backbone_id,
            instruction=ep.instruction,
            enriched_instruction=ep.enriched_instruction,
            steps=ep.steps,
            tags=ep.tags,
            started_at=ep.started_at,
            ended_at=self.wall_clock(),
            frame_encoding=ep.frame_encoding,
            **((ep.watch.trace() or {}) if ep.watch is not None else {}),
        )

    @staticmethod
    def _write(store: EpisodeStore, record: EpisodeRecord) -> tuple[bool, str]:
        """(recorded, reason): a store that cannot write is said so to the robot, never a silent loss."""
        try:
            store.append(record)
        except StoreWriteError as exc:
            logger.error("episode %s: outcome NOT recorded: %s", record.episode_id, exc)
            return False, f"not recorded: {exc.strerror}"
        return True, ""
