"""The gateway's run-time monitor (no grpc): one :class:`EpisodeWatch` per acting episode, and the
:class:`AlarmPolicy` that says what an alarm does.

At every Step the policy's chunk comes with the observation's z_vis, pooled from the vision features the chunk
used (``PredictChunkResponse.z_vis``: no second vision pass). The watch scores it with the bundle's
:class:`~detector.monitor.StepMonitor` (fused GMM and 1-NN at the episode's progress, the chunk disagreement)
against the conformal band, and the gateway's ``on_alarm`` says what an alarm does: ``stop`` (the episode ends
with Abstain, reason "monitor"), ``think`` (the episode's one Think on this frame, then the step re-scored with
the enriched instruction's text embedding: on if it passes, stop if not) or ``log`` (reported only). The watch's
state is changed only here.

Time: the env step of a Step's observation is the number of actions executed so far, counted as
``actions_per_chunk`` per chunk handed out (0: the whole chunk); the same count tells which part of the previous
chunk is still unexecuted for the chunk disagreement (NaN when it all ran).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from detector.monitor import MonitorEpisode, MonitorStep, StepMonitor, chunk_disagreement
from services.common.peers import Deadline, PeerError
from services.gateway.ports import EmbeddingPeer, WireObservation

logger = logging.getLogger(__name__)

ON_ALARM = ("stop", "think", "log")
MONITOR_REASON = "monitor"


@dataclass(frozen=True)
class MonitorVerdict:
    """What the monitor made of one Step, and what the gateway did about it (``action``)."""

    signal_names: tuple[str, ...]
    scores: tuple[float, ...]
    thresholds: tuple[float, ...]
    fired: bool
    fired_signals: tuple[str, ...]
    action: str  # continue | log | think | stop
    reason: str
    progress: float
    # (s - c) / sigma of the band per signal (NaN unknown): what the score histogram counts.
    standardised: tuple[float, ...] = ()
    step: MonitorStep | None = field(default=None, repr=False)

    @property
    def stopped(self) -> bool:
        return self.action == "stop"


def load_monitor(path: str | Path, vision_dim: int, text_dim: int, backbone_id: str | None) -> StepMonitor:
    """The run-time monitor of the bundle at ``path``; ValueError when it has none or does not fit the backbone."""
    from detector.bundle import CalibrationBundle

    bundle = CalibrationBundle.load(
        path, backbone_id=backbone_id or None, vision_dim=vision_dim or None, text_dim=text_dim or None
    )
    if bundle.monitor is None:
        raise ValueError(
            f"monitor_bundle: bundle {bundle.bundle_id} has no monitor (att calibrate --monitor)"
        )
    return bundle.monitor


class EpisodeWatch:
    """One acting episode's monitor state: its text embedding, the last chunk and the env steps executed."""

    def __init__(self, monitor: StepMonitor, z_text: np.ndarray, actions_per_chunk: int = 0) -> None:
        self.monitor = monitor
        self.episode: MonitorEpisode = monitor.start_episode(z_text)
        self.actions_per_chunk = int(actions_per_chunk)
        self.previous: np.ndarray | None = None
        self.executed_before = 0  # env steps executed before the previous chunk
        self.think_ran = False
        self.alarms = 0
        # The trace EndEpisode stores (the dataset's steps_* arrays): one entry per chunk boundary scored.
        self.trace_z_vis: list[np.ndarray] = []
        self.trace_t: list[int] = []
        self.trace_disagreement: list[float] = []

    def record(self, z_vis: np.ndarray, t: int, disagreement: float) -> None:
        self.trace_z_vis.append(np.asarray(z_vis, dtype=np.float32).reshape(-1))
        self.trace_t.append(int(t))
        self.trace_disagreement.append(float(disagreement))

    def trace(self) -> dict[str, np.ndarray] | None:
        """steps_z_vis (T, Dv), steps_t (T,), steps_action_disagreement (T,) for the episode store."""
        if not self.trace_z_vis:
            return None
        return {
            "steps_z_vis": np.stack(self.trace_z_vis),
            "steps_t": np.asarray(self.trace_t, dtype=np.int32),
            "steps_action_disagreement": np.asarray(self.trace_disagreement, dtype=np.float32),
        }

    def _executed(self, chunk: np.ndarray) -> int:
        n = len(chunk)
        return n if self.actions_per_chunk <= 0 else min(n, self.actions_per_chunk)

    def chunk_handed_out(self, chunk: np.ndarray) -> None:
        """A chunk went to the robot (StartEpisode's or a Step's): its actions will run before the next Step."""
        if self.previous is not None:
            self.executed_before += self._executed(self.previous)
        self.previous = np.asarray(chunk, dtype=np.float32)

    @property
    def env_step(self) -> int:
        """The env step of the next Step's observation."""
        if self.previous is None:
            return self.executed_before
        return self.executed_before + self._executed(self.previous)

    def disagreement(self, new_chunk: np.ndarray) -> float:
        if self.previous is None:
            return math.nan
        return chunk_disagreement(self.previous, self._executed(self.previous), new_chunk)

    def score(self, z_vis: np.ndarray | None, new_chunk: np.ndarray) -> MonitorStep | None:
        """The monitor's verdict on a Step's observation (None when the policy sent no z_vis)."""
        if z_vis is None:
            return None
        disagreement = self.disagreement(new_chunk)
        step = self.episode.step(np.asarray(z_vis).reshape(-1), self.env_step, disagreement)
        if not self.trace_t or self.trace_t[-1] != self.env_step:  # a re-score after Think is the same entry
            self.record(z_vis, self.env_step, disagreement)
        return step

    def rescore_with_text(self, z_text: np.ndarray, z_vis: np.ndarray, new_chunk: np.ndarray) -> MonitorStep:
        """After Think: the same step scored with the enriched instruction's text embedding, which the
        episode's monitor uses from then on."""
        enriched = self.monitor.start_episode(z_text)
        enriched.steps = self.episode.steps - 1
        self.episode = enriched
        return self.score(z_vis, new_chunk)  # type: ignore[return-value]  # z_vis is given


def verdict(monitor: StepMonitor, step: MonitorStep | None, action: str, reason: str) -> MonitorVerdict:
    names = monitor.alarm_signals_
    if step is None:
        nan = tuple(math.nan for _ in names)
        return MonitorVerdict(names, nan, nan, False, (), action, reason, math.nan, nan)
    scores = np.array([step.scores[n] for n in names], dtype=np.float64)
    standardised = monitor.band_.standardised(scores, np.array(step.progress))
    return MonitorVerdict(
        signal_names=names,
        scores=tuple(step.scores[n] for n in names),
        thresholds=tuple(step.thresholds[n] for n in names),
        fired=step.fired,
        fired_signals=step.fired_signals,
        action=action,
        reason=reason,
        progress=step.progress,
        standardised=tuple(float(v) for v in standardised),
        step=step,
    )


@dataclass(frozen=True)
class JudgedStep:
    """The monitor's verdict on one Step, and what the alarm's Think found when it ran and parsed."""

    verdict: MonitorVerdict
    enriched_instruction: str = ""
    z_text_think: np.ndarray | None = None  # float32 (Dt,): the enriched instruction's text embedding


class AlarmPolicy:
    """What an alarm does (``on_alarm``): stop the episode, run its one Think and go on or stop, or log it.

    The episode's one Think is that of StartEpisode when it ran there; ``think_timeout_s`` bounds the alarm's
    (``answer_margin_s`` is kept from the caller's deadline to answer)."""

    def __init__(
        self,
        monitor: StepMonitor,
        embedding: EmbeddingPeer,
        on_alarm: str,
        *,
        actions_per_chunk: int = 0,
        think_timeout_s: float,
        answer_margin_s: float = 0.0,
    ) -> None:
        if on_alarm not in ON_ALARM:
            raise ValueError(f"on_alarm: must be one of {', '.join(ON_ALARM)}, got {on_alarm!r}")
        self.monitor = monitor
        self.embedding = embedding
        self.on_alarm = on_alarm
        self.actions_per_chunk = actions_per_chunk
        self.think_timeout_s = think_timeout_s
        self.answer_margin_s = answer_margin_s

    def watch(
        self, z_vis: np.ndarray | None, z_text: np.ndarray, thought: bool, first_chunk: np.ndarray | None
    ) -> EpisodeWatch:
        """The watch of an episode that starts acting: its first frame's ``z_vis`` is the trace's first chunk
        boundary; ``thought``: its one Think ran at the start; ``first_chunk``: handed out with the start."""
        watch = EpisodeWatch(self.monitor, z_text, self.actions_per_chunk)
        if z_vis is not None:
            watch.record(z_vis, 0, float("nan"))
        watch.think_ran = thought
        if first_chunk is not None:
            watch.chunk_handed_out(first_chunk)
        return watch

    def judge(
        self,
        watch: EpisodeWatch,
        observation: WireObservation,
        z_vis: np.ndarray | None,
        actions: np.ndarray,
        deadline: Deadline,
        *,
        episode_id: str,
        step_index: int,
    ) -> JudgedStep:
        """Score a Step's observation (the z_vis its chunk came with) and act on an alarm."""
        try:
            step = watch.score(z_vis, actions)
        except ValueError as exc:  # a z_vis of the wrong size from the policy: no score, say so
            step, reason = None, f"monitor could not score this step: {exc}"
        else:
            reason = (
                "" if step is not None else "the policy sent no z_vis: the monitor could not score this step"
            )
        if step is None or not step.fired:
            watch.chunk_handed_out(actions)
            return JudgedStep(verdict(self.monitor, step, "continue", reason))
        watch.alarms += 1
        fired = ", ".join(step.fired_signals)
        if self.on_alarm == "log":
            watch.chunk_handed_out(actions)
            return JudgedStep(verdict(self.monitor, step, "log", f"monitor alarm ({fired}), logged only"))
        if self.on_alarm == "think" and not watch.think_ran and z_vis is not None:
            return self._think(watch, observation, z_vis, actions, deadline, step, episode_id, step_index)
        why = "the episode's one Think already ran" if self.on_alarm == "think" else "on_alarm stop"
        return self._stop(step, f"monitor alarm ({fired}); {why}", episode_id, step_index)

    def _think(
        self,
        watch: EpisodeWatch,
        observation: WireObservation,
        z_vis: np.ndarray,
        actions: np.ndarray,
        deadline: Deadline,
        step: MonitorStep,
        episode_id: str,
        step_index: int,
    ) -> JudgedStep:
        """The episode's one Think on the alarming frame, then the step re-scored with the enriched text."""
        fired = ", ".join(step.fired_signals)
        watch.think_ran = True
        try:
            enriched, z_text = self.embedding.think(
                observation, deadline.timeout(self.think_timeout_s, self.answer_margin_s)
            )
        except PeerError as exc:
            return self._stop(step, f"monitor alarm ({fired}); Think failed: {exc}", episode_id, step_index)
        if z_text is None:
            return self._stop(step, f"monitor alarm ({fired}); Think did not parse", episode_id, step_index)
        again = watch.rescore_with_text(np.asarray(z_text).reshape(-1), z_vis, actions)
        z_text_think = np.asarray(z_text, dtype=np.float32).reshape(-1)
        if again.fired:
            detail = f"monitor alarm ({fired}); after Think still ({', '.join(again.fired_signals)})"
            stopped = self._stop(again, detail, episode_id, step_index)
            return replace(stopped, enriched_instruction=enriched, z_text_think=z_text_think)
        watch.chunk_handed_out(actions)
        # The scores are the re-scored step's; fired says the alarm went off at this step (and why).
        passed = verdict(
            self.monitor, again, "think", f"monitor alarm ({fired}); after Think the step passes"
        )
        return JudgedStep(
            replace(passed, fired=True, fired_signals=step.fired_signals), enriched, z_text_think
        )

    def _stop(self, step: MonitorStep, detail: str, episode_id: str, step_index: int) -> JudgedStep:
        logger.info("episode %s stopped by the monitor at step %d: %s", episode_id, step_index, detail)
        return JudgedStep(verdict(self.monitor, step, "stop", f"{MONITOR_REASON}: {detail}"))
