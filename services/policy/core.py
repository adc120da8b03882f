"""Policy service logic (no grpc): request checks around a PolicyBackend, and the backend factory."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from services.policy.backend import PolicyBackend, resolve_chunk_length

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation

MAX_EPISODE_ID_CHARS = 256


def check_episode_id(episode_id: str, field: str = "episode_id") -> str:
    if not episode_id.strip():
        raise ValueError(f"{field}: must not be empty")
    if len(episode_id) > MAX_EPISODE_ID_CHARS:
        raise ValueError(f"{field}: {len(episode_id)} characters, more than {MAX_EPISODE_ID_CHARS}")
    return episode_id


class PolicyCore:
    def __init__(self, backend: PolicyBackend):
        self.backend = backend

    def reset(self, episode_id: str) -> None:
        self.backend.reset(check_episode_id(episode_id))

    def predict_chunk(
        self, episode_id: str, observation: DecodedObservation, chunk_length: int = 0
    ) -> tuple[np.ndarray, bool]:
        """(actions float32 (T, action_dim), whether vision features were reused from an Embed pass)."""
        actions, reused, _ = self.predict_chunk_with_vision(episode_id, observation, chunk_length)
        return actions, reused

    def predict_chunk_with_vision(
        self, episode_id: str, observation: DecodedObservation, chunk_length: int = 0
    ) -> tuple[np.ndarray, bool, np.ndarray | None]:
        """``predict_chunk`` and the observation's z_vis (1, D_v) from the chunk's own vision features (None
        when the backend has no VLM): what the gateway's run-time monitor scores."""
        check_episode_id(episode_id)
        n = resolve_chunk_length(chunk_length, self.backend.info.chunk_length)
        z_vis = None
        with_vision = getattr(self.backend, "predict_chunk_with_vision", None)
        traced = getattr(self.backend, "predict_chunk_traced", None)
        if with_vision is not None:
            actions, reused, z_vis = with_vision(episode_id, observation, n)
        elif traced is not None:
            actions, reused = traced(episode_id, observation, n)
        else:
            actions, reused = self.backend.predict_chunk(episode_id, observation, n), False
        actions = np.asarray(actions, dtype=np.float32)
        if (
            actions.ndim != 2
            or actions.shape[1] != self.backend.info.action_dim
            or not np.isfinite(actions).all()
        ):
            raise RuntimeError(f"backend returned actions of shape {actions.shape} (or non-finite values)")
        return actions, reused, z_vis
