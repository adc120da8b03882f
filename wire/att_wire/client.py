"""The robot-side SDK: GatewayClient (the episode API), PolicyClient, EmbeddingClient, and RoutedPolicy.

Light dependencies only (grpcio, protobuf, numpy). Observations are plain dicts:
``{"images": {camera: HxWx3 uint8}, "state": float32 (S,), "instruction": str}``.
Errors surface as ``grpc.RpcError``; inspect ``.code()`` and ``.details()`` (details name the offending field).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np

from att_wire.channel import MiB, create_channel
from att_wire.observation import observation_dict_to_proto
from att_wire.pb import (
    embedding_pb2,
    embedding_pb2_grpc,
    gateway_pb2,
    gateway_pb2_grpc,
    policy_pb2,
    policy_pb2_grpc,
    tensor_pb2,
)
from att_wire.tensors import from_proto

_DECISIONS = {
    tensor_pb2.DECISION_ACT: "act",
    tensor_pb2.DECISION_THINK: "think",
    tensor_pb2.DECISION_ABSTAIN: "abstain",
    tensor_pb2.DECISION_UNSPECIFIED: "unspecified",
}


def _timings(t: tensor_pb2.StageTimings) -> dict[str, float]:
    return {
        "embed": t.embed_seconds,
        "score": t.score_seconds,
        "route": t.route_seconds,
        "think": t.think_seconds,
        "policy": t.policy_seconds,
        "total": t.total_seconds,
    }


def backbone_info_dict(info: tensor_pb2.BackboneInfo) -> dict[str, Any]:
    return {
        "backbone_id": info.backbone_id,
        "vision_dim": info.vision_dim,
        "text_dim": info.text_dim,
        "cameras": tuple(info.cameras),
        "state_dim": info.state_dim,
        "action_dim": info.action_dim,
        "image_height": info.image_height,
        "image_width": info.image_width,
    }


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


def episode_start_from_proto(r: gateway_pb2.StartEpisodeResponse) -> EpisodeStart:
    think = None
    if r.think.ran:
        t = r.think
        think = {
            "ran": True,
            "parsed": t.parsed,
            "raw_text": t.raw_text,
            "parse_error": t.parse_error,
            "enriched_instruction": t.enriched_instruction,
            "decision_after": _DECISIONS.get(t.decision_after, "unspecified"),
            "score_vector_before": np.array(t.score_vector_before, np.float32),
            "score_vector_after": np.array(t.score_vector_after, np.float32),
            "score_vector_after_names": tuple(t.score_vector_after_names),
            "probabilities_before": np.array(t.probabilities_before, np.float32),
            "probabilities_after": np.array(t.probabilities_after, np.float32),
            "z_text_think": (
                np.array(from_proto(t.z_text_think, "think.z_text_think", dtype="float32", ndim=2))
                if t.HasField("z_text_think") and t.z_text_think.data
                else None
            ),
        }
    first_chunk = None
    if r.decision == tensor_pb2.DECISION_ACT and r.HasField("first_chunk"):
        first_chunk = np.array(from_proto(r.first_chunk, "first_chunk", dtype="float32", ndim=2, finite=True))
    return EpisodeStart(
        episode_id=r.episode_id,
        decision=_DECISIONS.get(r.decision, "unspecified"),
        initial_decision=_DECISIONS.get(r.initial_decision, "unspecified"),
        reason=r.reason,
        first_chunk=first_chunk,
        score_vector=np.array(r.score_vector, np.float32),
        score_vector_names=tuple(r.score_vector_names),
        probabilities=np.array(r.probabilities, np.float32),
        detector_scores=np.array(r.detector_scores, np.float32),
        detector_names=tuple(r.detector_names),
        think=think,
        timings=_timings(r.timings),
        bundle_id=r.bundle_id,
    )


class _Client:
    _idempotent: Sequence[tuple[str, str]] = ()

    def __init__(self, target: str, *, timeout_s: float = 30.0, max_message_bytes: int = 16 * MiB):
        if timeout_s <= 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s}")
        self.target = target
        self.timeout_s = timeout_s
        self.channel = create_channel(
            target, idempotent=self._idempotent, max_message_bytes=max_message_bytes
        )

    def wait_until_ready(self, timeout_s: float = 30.0) -> None:
        """Blocks until the channel connects (raises grpc.FutureTimeoutError otherwise)."""
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> _Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class GatewayClient(_Client):
    """The episode API. ``jpeg_quality`` sends camera frames as JPEG (needs Pillow) instead of raw bytes."""

    _idempotent = (("att.v1.Gateway", "GetBackboneInfo"),)

    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 30.0,
        jpeg_quality: int | None = None,
        max_message_bytes: int = 16 * MiB,
    ):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes)
        self.jpeg_quality = jpeg_quality
        self.stub = gateway_pb2_grpc.GatewayStub(self.channel)

    def start_episode(
        self, observation: Mapping[str, Any], tags: Mapping[str, str] | None = None
    ) -> EpisodeStart:
        request = gateway_pb2.StartEpisodeRequest(
            observation=observation_dict_to_proto(observation, jpeg_quality=self.jpeg_quality),
            tags=dict(tags or {}),
        )
        return episode_start_from_proto(self.stub.StartEpisode(request, timeout=self.timeout_s))

    def step(self, episode_id: str, observation: Mapping[str, Any]) -> np.ndarray:
        """The next action chunk, float32 (T, action_dim)."""
        request = gateway_pb2.StepRequest(
            episode_id=episode_id,
            observation=observation_dict_to_proto(observation, jpeg_quality=self.jpeg_quality),
        )
        response = self.stub.Step(request, timeout=self.timeout_s)
        return np.array(from_proto(response.actions, "actions", dtype="float32", ndim=2, finite=True))

    def end_episode(self, episode_id: str, success: bool) -> EpisodeEnd:
        outcome = gateway_pb2.EPISODE_OUTCOME_SUCCESS if success else gateway_pb2.EPISODE_OUTCOME_FAILURE
        r = self.stub.EndEpisode(
            gateway_pb2.EndEpisodeRequest(episode_id=episode_id, outcome=outcome), timeout=self.timeout_s
        )
        return EpisodeEnd(
            r.recorded, _DECISIONS.get(r.decision, "unspecified"), r.reason, r.steps, _timings(r.timings)
        )

    def backbone_info(self) -> dict[str, Any]:
        """Cameras, image size, state and action sizes the services expect."""
        return backbone_info_dict(
            self.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=self.timeout_s)
        )


class PolicyClient(_Client):
    """Direct access to a policy service (e.g. for baselines that never route)."""

    _idempotent = (("att.v1.Policy", "Reset"), ("att.v1.Policy", "GetBackboneInfo"))

    def __init__(self, target: str, *, timeout_s: float = 30.0, max_message_bytes: int = 16 * MiB):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes)
        self.stub = policy_pb2_grpc.PolicyStub(self.channel)

    def reset(self, episode_id: str) -> None:
        self.stub.Reset(policy_pb2.ResetRequest(episode_id=episode_id), timeout=self.timeout_s)

    def predict_chunk(
        self, episode_id: str, observation: Mapping[str, Any], chunk_length: int = 0
    ) -> np.ndarray:
        request = policy_pb2.PredictChunkRequest(
            episode_id=episode_id,
            observation=observation_dict_to_proto(observation),
            chunk_length=chunk_length,
        )
        response = self.stub.PredictChunk(request, timeout=self.timeout_s)
        return np.array(from_proto(response.actions, "actions", dtype="float32", ndim=2, finite=True))

    def backbone_info(self) -> dict[str, Any]:
        return backbone_info_dict(
            self.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=self.timeout_s)
        )


class EmbeddingClient(_Client):
    _idempotent = (
        ("att.v1.Embedding", "Embed"),
        ("att.v1.Embedding", "EmbedText"),
        ("att.v1.Embedding", "GetBackboneInfo"),
    )

    def __init__(self, target: str, *, timeout_s: float = 30.0, max_message_bytes: int = 16 * MiB):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes)
        self.stub = embedding_pb2_grpc.EmbeddingStub(self.channel)

    def embed(self, observations: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        """(z_vis (B, Dv), z_text (B, Dt)) float32."""
        request = embedding_pb2.EmbedRequest(
            observations=[observation_dict_to_proto(o) for o in observations]
        )
        r = self.stub.Embed(request, timeout=self.timeout_s)
        n = len(observations)
        return (
            np.array(from_proto(r.z_vis, "z_vis", dtype="float32", shape=(n, None))),
            np.array(from_proto(r.z_text, "z_text", dtype="float32", shape=(n, None))),
        )

    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        r = self.stub.EmbedText(embedding_pb2.EmbedTextRequest(texts=list(texts)), timeout=self.timeout_s)
        return np.array(from_proto(r.z_text, "z_text", dtype="float32", shape=(len(texts), None)))

    def think(self, observation: Mapping[str, Any], max_new_tokens: int = 0) -> dict[str, Any]:
        request = embedding_pb2.ThinkRequest(
            observation=observation_dict_to_proto(observation), max_new_tokens=max_new_tokens
        )
        r = self.stub.Think(request, timeout=self.timeout_s)
        z_text = np.array(from_proto(r.z_text, "z_text", dtype="float32", ndim=2)) if r.z_text.data else None
        return {
            "parsed": r.parsed,
            "raw_text": r.raw_text,
            "objects": r.objects,
            "target": r.target,
            "steps": list(r.steps),
            "enriched_instruction": r.enriched_instruction,
            "z_text": z_text,
            "parse_error": r.parse_error,
        }

    def backbone_info(self) -> dict[str, Any]:
        return backbone_info_dict(
            self.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=self.timeout_s)
        )


class EpisodeNotActing(RuntimeError):
    """RoutedPolicy.infer without an acting episode (none started, it abstained, or it ended)."""


class RoutedPolicy:
    """A policy-like wrapper (openpi style) shared by the sim and hardware clients.

    ``start(obs)`` routes the episode and returns its EpisodeStart (the first chunk, when it acts);
    ``infer(obs)`` returns the next chunk of the acting episode; ``end(success)`` records the outcome.
    """

    def __init__(
        self, client: GatewayClient | str, *, timeout_s: float = 30.0, tags: Mapping[str, str] | None = None
    ):
        self._owns_client = isinstance(client, str)
        self.client = GatewayClient(client, timeout_s=timeout_s) if isinstance(client, str) else client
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
