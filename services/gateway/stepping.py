"""The Step runner (no gRPC): one chunk of an acting episode at a time, in the order of its timesteps, with
real-time chunking's committed actions when asked; a policy failure ends that episode, others go on. With a
run-time monitor, each Step's observation is scored from the z_vis its chunk came with (AlarmPolicy)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from att_wire.observation import CheckedObservation
from detector.constants import Decision
from services.common.peers import Deadline, PeerError
from services.common.verdict import StageTimings
from services.gateway.episodes import Episode, EpisodeState
from services.gateway.errors import EpisodeStateError, PolicyFailure, RTCUnavailable, StepInFlight
from services.gateway.monitoring import AlarmPolicy, MonitorVerdict
from services.gateway.ports import PolicyChunkRequest, PolicyPeer, WireObservation, check_chunk
from services.gateway.results import StepResult
from services.gateway.settings import GatewaySettings

logger = logging.getLogger(__name__)


def check_step_request(timestep: int | None, rtc: bool, inference_delay_steps: int) -> None:
    if timestep is not None and timestep < 0:
        raise ValueError(f"timestep: must be >= 0, got {timestep}")
    if inference_delay_steps < 0:
        raise ValueError(f"inference_delay_steps: must be >= 0, got {inference_delay_steps}")
    if inference_delay_steps and not rtc:
        raise ValueError("inference_delay_steps: only with rtc")
    if rtc and timestep is None:
        raise ValueError("timestep: is required with rtc (the committed actions are counted from it)")


class StepRunner:
    def __init__(
        self,
        policy: PolicyPeer,
        settings: GatewaySettings,
        *,
        action_dim: int | None = None,
        alarms: AlarmPolicy | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.policy = policy
        self.settings = settings
        self.action_dim = action_dim
        self.alarms = alarms
        self.clock = clock

    def step(
        self,
        ep: Episode,
        observation: WireObservation,
        checked: CheckedObservation,
        deadline: Deadline,
        *,
        timestep: int | None = None,
        rtc: bool = False,
        inference_delay_steps: int = 0,
        started: float | None = None,
    ) -> StepResult:
        """One chunk for ``observation``; at most one Step of an episode in flight (a second is refused).
        ``started``: time.perf_counter() at the request's start."""
        started = time.perf_counter() if started is None else started
        if not ep.timeline.in_flight.acquire(blocking=False):
            raise StepInFlight(
                f"episode_id: episode {ep.episode_id} already has a Step in flight; at most one at a time per "
                "episode (send the next when its chunk has arrived)"
            )
        try:
            with ep.lock:
                return self._step(
                    ep, observation, checked, deadline, timestep, rtc, inference_delay_steps, started
                )
        finally:
            ep.timeline.in_flight.release()

    def _step(
        self,
        ep: Episode,
        observation: WireObservation,
        checked: CheckedObservation,
        deadline: Deadline,
        timestep: int | None,
        rtc: bool,
        inference_delay_steps: int,
        started: float,
    ) -> StepResult:
        """Under the episode's lock: the policy's per-episode state is sequential."""
        check_can_step(ep)
        retry = ep.timeline.take(timestep)
        prefix = ep.timeline.rtc_prefix(timestep, retry, ep.steps, inference_delay_steps) if rtc else None
        if checked.instruction != ep.instruction:
            raise ValueError(
                "observation.instruction: differs from the episode's instruction (its routing decision covers only that one)"
            )
        t = time.perf_counter()
        request = PolicyChunkRequest(
            ep.episode_id,
            observation,
            ep.policy_instruction,
            self.settings.chunk_length,
            rtc=prefix,
            want_z_vis=ep.watch is not None,  # the chunk's own vision pass gives the monitor its z_vis
        )
        try:
            chunk = self.policy.predict_chunk(
                request, deadline.timeout(self.settings.policy_timeout_s, self.settings.answer_margin_s)
            )
            actions = check_chunk(chunk.actions, self.action_dim)
        except PeerError as exc:
            raise self._policy_failed(ep, exc, rtc=prefix is not None) from None
        policy_s = time.perf_counter() - t
        ep.steps += 1
        ep.last_seen = self.clock()
        monitored = self._monitor(ep, observation, chunk.z_vis, actions, deadline)
        stopped = monitored is not None and monitored.stopped
        if timestep is not None and not stopped:
            ep.timeline.hand_out(actions, timestep, retry)
        return StepResult(
            None if stopped else actions,
            ep.steps,
            StageTimings(policy=policy_s, total=time.perf_counter() - started),
            monitored,
            actions_from_timestep=timestep,
        )

    def _policy_failed(self, ep: Episode, exc: PeerError, rtc: bool) -> Exception:
        """What a failed PredictChunk raises: the client's own error, RTC refused (the episode goes on without
        it), or a policy failure that ends the episode."""
        if exc.kind == "invalid":
            return ValueError(exc.remote_detail)
        if rtc and exc.code == "FAILED_PRECONDITION":
            return RTCUnavailable(f"rtc: the policy cannot: {exc.remote_detail}")
        ep.state = EpisodeState.POLICY_FAILED
        ep.policy_failure = str(exc)
        ep.last_seen = self.clock()
        logger.warning("episode %s: policy failed at step %d: %s", ep.episode_id, ep.steps + 1, exc)
        return PolicyFailure(ep.episode_id, exc)

    def _monitor(
        self,
        ep: Episode,
        observation: WireObservation,
        z_vis: np.ndarray | None,
        actions: np.ndarray,
        deadline: Deadline,
    ) -> MonitorVerdict | None:
        """The alarm policy's verdict on this Step of a watched episode, and what it changes of the episode."""
        if ep.watch is None or self.alarms is None:
            return None
        judged = self.alarms.judge(
            ep.watch, observation, z_vis, actions, deadline, episode_id=ep.episode_id, step_index=ep.steps
        )
        if judged.z_text_think is not None:  # the alarm's Think ran: the episode store gets its enriched text
            ep.z_text_think = judged.z_text_think
            ep.enriched_instruction = judged.enriched_instruction
        if judged.verdict.stopped:
            ep.state = EpisodeState.MONITOR_STOPPED
            ep.decision = Decision.ABSTAIN
            ep.reason = judged.verdict.reason
        return judged.verdict


def check_can_step(ep: Episode) -> None:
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
