"""The episode API: GatewayClient, and RoutedPolicy, a policy-like wrapper around it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Unpack

import numpy as np

from att_wire.channel import ChannelSecurity, MiB
from att_wire.client._base import (
    FramePacker,
    ServiceClient,
    backbone_info_dict,
    decision_name,
    think_trace_dict,
    timings_dict,
)
from att_wire.frames import FrameEncoding
from att_wire.pb import gateway_pb2, gateway_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto


@dataclass
class EpisodeStart:
    """StartEpisode's answer. ``decision`` is "act" or "abstain"; ``first_chunk`` is set when it acts."""

    episode_id: str
    decision: str
    initial_decision: str
    reason: str
    first_chunk: np.ndarray | None
    score_vector: np.ndarray
    score_vector_names: tuple[str, ...]
    probabilities: np.ndarray
    detector_scores: np.ndarray
    detector_names: tuple[str, ...]
    think: dict[str, Any] | None
    timings: dict[str, float]
    bundle_id: str

    @property
    def acts(self) -> bool:
        return self.decision == "act"


@dataclass
class EpisodeEnd:
    recorded: bool
    decision: str
    reason: str
    steps: int
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class TimedChunk:
    """A Step's chunk with its timing: ``actions[i]`` is for timestep ``from_timestep + i``."""

    actions: np.ndarray
    from_timestep: int
    step_index: int


def episode_start_from_proto(r: gateway_pb2.StartEpisodeResponse) -> EpisodeStart:
    first_chunk = None
    if r.decision == tensor_pb2.DECISION_ACT and r.HasField("first_chunk"):
        first_chunk = np.array(from_proto(r.first_chunk, "first_chunk", dtype="float32", ndim=2, finite=True))
    return EpisodeStart(
        episode_id=r.episode_id,
        decision=decision_name(r.decision),
        initial_decision=decision_name(r.initial_decision),
        reason=r.reason,
        first_chunk=first_chunk,
        score_vector=np.array(r.score_vector, np.float32),
        score_vector_names=tuple(r.score_vector_names),
        probabilities=np.array(r.probabilities, np.float32),
        detector_scores=np.array(r.detector_scores, np.float32),
        detector_names=tuple(r.detector_names),
        think=think_trace_dict(r.think),
        timings=timings_dict(r.timings),
        bundle_id=r.bundle_id,
    )


class MonitorStopped(RuntimeError):
    """The gateway's run-time monitor stopped the episode at this Step: no actions; hold position and end it.

    ``step_index`` is the Step it stopped at, ``monitor`` the verdict (signal names, scores, thresholds, ...)."""

    def __init__(self, episode_id: str, step_index: int, monitor: dict[str, Any]):
        self.episode_id = episode_id
        self.step_index = step_index
        self.monitor = monitor
        super().__init__(
            f"episode {episode_id} stopped by the monitor at step {step_index}: {monitor['reason']}"
        )


def _step_actions(episode_id: str, response: gateway_pb2.StepResponse) -> np.ndarray:
    """A Step's chunk, float32 (T, action_dim); MonitorStopped when the gateway's monitor stopped the episode."""
    if response.HasField("monitor") and response.monitor.action == "stop":
        raise MonitorStopped(episode_id, response.step_index, monitor_dict(response.monitor))
    return np.array(from_proto(response.actions, "actions", dtype="float32", ndim=2, finite=True))


def monitor_dict(m: gateway_pb2.MonitorVerdict) -> dict[str, Any]:
    return {
        "signal_names": tuple(m.signal_names),
        "scores": np.array(m.scores, np.float32),
        "thresholds": np.array(m.thresholds, np.float32),
        "fired": m.fired,
        "fired_signals": tuple(m.fired_signals),
        "action": m.action,
        "decision": decision_name(m.decision),
        "reason": m.reason,
        "progress": m.progress,
    }


class GatewayClient(ServiceClient):
    """The episode API. ``encoding`` says how camera frames travel (att_wire.frames.FrameEncoding; raw at the
    camera's size when None); with its ``resize_at_client`` the first observation also asks GetBackboneInfo
    (once) for the size the backbone feeds its encoder, and every frame is resized to it before encoding, inside
    the call (so the client's round trip counts both).
    ``tls_ca``, ``tls_cert``, ``tls_key`` and ``token`` (ChannelSecurity) as for every client."""

    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 30.0,
        encoding: FrameEncoding | None = None,
        max_message_bytes: int = 16 * MiB,
        **security: Unpack[ChannelSecurity],
    ):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes, **security)
        self.encoding = encoding
        self.stub = gateway_pb2_grpc.GatewayStub(self.channel)
        self.frames = FramePacker(encoding, self._backbone_info)

    def start_episode(
        self, observation: Mapping[str, Any], tags: Mapping[str, str] | None = None
    ) -> EpisodeStart:
        request = gateway_pb2.StartEpisodeRequest(
            observation=self.frames.to_proto(observation),
            tags=dict(tags or {}),
        )
        return episode_start_from_proto(self.stub.StartEpisode(request, timeout=self.timeout_s))

    def step(self, episode_id: str, observation: Mapping[str, Any]) -> np.ndarray:
        """The next action chunk, float32 (T, action_dim); MonitorStopped when the gateway's monitor stopped it."""
        request = gateway_pb2.StepRequest(
            episode_id=episode_id,
            observation=self.frames.to_proto(observation),
        )
        return _step_actions(episode_id, self.stub.Step(request, timeout=self.timeout_s))

    def step_at(
        self,
        episode_id: str,
        observation: Mapping[str, Any],
        timestep: int,
        rtc: bool = False,
        inference_delay_steps: int = 0,
    ) -> TimedChunk:
        """The next chunk for an observation taken at ``timestep`` (actions executed since the episode began),
        for pipelined clients: the answer says from which timestep its actions apply. MonitorStopped as step.
        ``rtc``: the chunk continues the actions handed out before that are not executed at ``timestep``, of
        which ``inference_delay_steps`` run while it is computed (real-time chunking; FAILED_PRECONDITION when
        the policy cannot)."""
        request = gateway_pb2.StepRequest(
            episode_id=episode_id,
            observation=self.frames.to_proto(observation),
            timestep=timestep,
            rtc=rtc,
            inference_delay_steps=inference_delay_steps,
        )
        response = self.stub.Step(request, timeout=self.timeout_s)
        actions = _step_actions(episode_id, response)
        if not response.HasField("actions_from_timestep"):
            raise ValueError(
                "actions_from_timestep: the gateway did not say it (a gateway without pipelining)"
            )
        return TimedChunk(actions, int(response.actions_from_timestep), int(response.step_index))

    def end_episode(self, episode_id: str, success: bool) -> EpisodeEnd:
        outcome = gateway_pb2.EPISODE_OUTCOME_SUCCESS if success else gateway_pb2.EPISODE_OUTCOME_FAILURE
        r = self.stub.EndEpisode(
            gateway_pb2.EndEpisodeRequest(episode_id=episode_id, outcome=outcome), timeout=self.timeout_s
        )
        return EpisodeEnd(r.recorded, decision_name(r.decision), r.reason, r.steps, timings_dict(r.timings))

    def _backbone_info(self) -> tensor_pb2.BackboneInfo:
        return self.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=self.timeout_s)

    def backbone_info(self) -> dict[str, Any]:
        """Cameras, image size, state and action sizes the services expect."""
        return backbone_info_dict(self._backbone_info())


class EpisodeNotActing(RuntimeError):
    """RoutedPolicy.infer without an acting episode (none started, it abstained, or it ended)."""


class RoutedPolicy:
    """A policy-like wrapper (openpi style) around GatewayClient, for controllers written against infer(obs).

    ``start(obs)`` routes the episode and returns its EpisodeStart (the first chunk, when it acts);
    ``infer(obs)`` returns the next chunk of the acting episode; ``end(success)`` records the outcome.
    Given a target, it opens its own client with ``encoding`` (default: att_wire.frames.FrameEncoding(), what
    the ``att`` commands send); given a client, that client's encoding.
    """

    def __init__(
        self,
        client: GatewayClient | str,
        *,
        timeout_s: float = 30.0,
        tags: Mapping[str, str] | None = None,
        encoding: FrameEncoding | None = None,
    ):
        self._owns_client = isinstance(client, str)
        if isinstance(client, str):
            client = GatewayClient(client, timeout_s=timeout_s, encoding=encoding or FrameEncoding())
        elif encoding is not None:
            raise ValueError("encoding: give it to the GatewayClient passed in, not to RoutedPolicy")
        self.client = client
        self.tags = dict(tags or {})
        self.episode: EpisodeStart | None = None
        self._ended = True

    @property
    def acting(self) -> bool:
        return self.episode is not None and self.episode.acts and not self._ended

    def start(self, observation: Mapping[str, Any], tags: Mapping[str, str] | None = None) -> EpisodeStart:
        if self.episode is not None and not self._ended:
            raise RuntimeError(f"episode {self.episode.episode_id} is still open: end() it first")
        self.episode = self.client.start_episode(observation, {**self.tags, **dict(tags or {})})
        self._ended = False
        return self.episode

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        if self.episode is None or self._ended:
            raise EpisodeNotActing("no open episode: call start() first")
        if not self.episode.acts:
            raise EpisodeNotActing(f"episode {self.episode.episode_id} abstained: {self.episode.reason}")
        return self.client.step(self.episode.episode_id, observation)

    def end(self, success: bool) -> EpisodeEnd | None:
        """Ends the open episode (no-op without one)."""
        if self.episode is None or self._ended:
            return None
        self._ended = True
        return self.client.end_episode(self.episode.episode_id, success)

    def close(self) -> None:
        if self._owns_client:
            self.client.close()
