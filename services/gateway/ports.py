"""What the gateway asks of its peers (no gRPC here): embedding, router, policy and shadow, as Protocols, with
the types they take and give. services/gateway/peers.py adapts them over gRPC (and the router in process)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from att_wire.pb import tensor_pb2
from detector.constants import Decision
from services.common.peers import PeerError
from services.common.verdict import RouteVerdict

# The robot's observation as it came (att.v1.Observation): the gateway checks it from its frames' headers
# (CheckedObservation), never decodes it, and the peers get it as is.
WireObservation = tensor_pb2.Observation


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


@dataclass(frozen=True)
class RTCPrefix:
    """What a Step with real-time chunking sends the policy: the actions handed out before that the robot had not
    executed at the observation's timestep (float32 (H, action_dim)), and how many it executes meanwhile."""

    actions: np.ndarray
    inference_delay: int


@dataclass(frozen=True)
class PolicyChunkRequest:
    """One chunk asked of the policy."""

    episode_id: str
    observation: WireObservation
    instruction: str  # sent in place of the observation's own: the same, or Think's enriched one
    chunk_length: int = 0  # actions wanted; 0 = the policy's own
    rtc: RTCPrefix | None = None  # conditioned on the committed actions (real-time chunking)
    # Also the z_vis pooled from the chunk's own vision pass (the run-time monitor scores it).
    want_z_vis: bool = False


@dataclass(frozen=True)
class PredictedChunk:
    actions: np.ndarray  # (T, action_dim), as the policy sent it: check_chunk says whether it is one
    z_vis: np.ndarray | None = None  # (1, Dv) when asked for and sent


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


class PendingChunk(Protocol):
    """A PredictChunk in flight (the speculative first chunk)."""

    def result(self) -> PredictedChunk:
        """Waits for the chunk; raises PeerError if the call failed."""
        ...

    def seconds(self) -> float:
        """How long the call took, from its start to its answer (so far, while it is in flight)."""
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

    def predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> PredictedChunk: ...

    def start_predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> PendingChunk:
        """PredictChunk without waiting for it."""
        ...


class ShadowPeer(Protocol):
    """Shadow mode's candidate bundle (``services.router.embedded.ShadowRouter``)."""

    @property
    def bundle_id(self) -> str:
        """The candidate's bundle id; "" when shadow mode is off."""
        ...

    def set(self, name: str) -> str: ...

    def observe(
        self,
        episode_id: str,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        served_bundle_id: str,
        served: Decision | None,
    ) -> Decision | None: ...
