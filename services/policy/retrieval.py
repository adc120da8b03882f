"""Retrieval policy: replay the nearest scripted demonstration, open loop (a PolicyBackend).

The library is a demonstration dataset written by ``tools.expert.record`` (a LeRobotDataset plus
``meta/att_demonstrations.json``). Each demonstration is keyed by the backbone embedding of its first
observation and instruction, ``z_fused = fuse(z_vis, z_text)`` (paper Sec. III-A). At the first chunk of an
episode the backend embeds the observation, picks the demonstration with the highest cosine similarity, and
then returns that demonstration's actions chunk after chunk, whatever the later observations show. Past the
end of the demonstration it returns no-op actions (hold still, gripper command unchanged).

Why open loop rather than nearest neighbour per step:

* LIBERO is deterministic from an initial state: the recorded actions reproduce the recorded trajectory
  exactly on the scene they were recorded on, so open-loop replay is an expert on seen scenes.
* A per-step lookup would re-run the vision encoder at every step (0.4-1 s on this CPU) and, with an embedding
  that cannot tell millimetre offsets of the gripper apart, hop between neighbouring demonstrations mid-grasp;
  the result would fail on seen scenes too, blurring the contrast the detector has to learn.
* Failing under position and task shifts is the point: the policy follows what it remembers, like a VLA that
  over-fits its training scenes (LIBERO-PRO). One embedding per episode also keeps the policy service cheap.

``embed_fn(observations) -> (B, D) float32`` is injected so that the backend is testable without a VLM; the
service wires in the backbone (``create_backend``).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from backbone import ChunkCapabilities, ChunkRequest, ChunkResult, RTCUnsupported, resolve_chunk_length
from services.policy.backend import BackendInfo

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation

logger = logging.getLogger(__name__)

EmbedFn = Callable[[Sequence["DecodedObservation"]], np.ndarray]
DEFAULT_CHUNK_LENGTH = 50
CAMERAS = ("image", "wrist_image")
STATE_DIM = 8
ACTION_DIM = 7


@dataclass(frozen=True)
class RetrievalMatch:
    """Which demonstration an episode follows, and how close its key was."""

    demo_index: int
    episode_index: int
    similarity: float  # cosine similarity of the z_fused keys, in [-1, 1]
    instruction: str
    meta: dict[str, Any]


@dataclass
class _Episode:
    match: RetrievalMatch
    cursor: int = 0


def _normalise(keys: np.ndarray) -> np.ndarray:
    keys = np.asarray(keys, dtype=np.float32)
    if keys.ndim != 2:
        raise ValueError(f"embed_fn: must return (B, D), got shape {keys.shape}")
    if not np.isfinite(keys).all():
        raise ValueError("embed_fn: returned NaN or Inf")
    return keys / np.maximum(np.linalg.norm(keys, axis=1, keepdims=True), np.float32(1e-12))


def _resize(image: np.ndarray, height: int, width: int) -> np.ndarray:
    if image.shape[:2] == (height, width):
        return image
    import cv2

    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


class RetrievalPolicyBackend:
    """A PolicyBackend that replays the nearest demonstration's actions in chunks.

    Args:
        demonstrations: objects with ``first_images`` (camera -> HxWx3 uint8), ``first_state`` (8,),
            ``instruction`` and ``actions`` (T, 7) - e.g. ``services.policy.demonstrations.load_demonstrations(root)``.
        embed_fn: maps DecodedObservations to (B, D) keys (the service passes fuse(*backbone.embed(obs))).
        chunk_length: actions per chunk.
        backbone_id: identity of the embedding model the keys come from.
        max_episodes: episodes whose match is kept (LRU).
        batch_size: observations per embed_fn call while keying the library.
        vision_fn: maps DecodedObservations to (B, Dv) z_vis (the service passes the backbone's); with it, a
            request that wants z_vis gets its observation's, for the run-time monitor.
    """

    def __init__(
        self,
        demonstrations: Sequence[Any],
        embed_fn: EmbedFn,
        *,
        chunk_length: int = DEFAULT_CHUNK_LENGTH,
        backbone_id: str = "retrieval",
        max_episodes: int = 1024,
        batch_size: int = 8,
        vision_fn: EmbedFn | None = None,
    ) -> None:
        from att_wire.observation import DecodedObservation

        if not demonstrations:
            raise ValueError("demonstrations: the library is empty")
        if chunk_length < 1:
            raise ValueError(f"chunk_length: must be >= 1, got {chunk_length}")
        if max_episodes < 1 or batch_size < 1:
            raise ValueError("max_episodes and batch_size: must be >= 1")
        self.demonstrations = list(demonstrations)
        self._actions: list[np.ndarray] = []
        for i, d in enumerate(self.demonstrations):
            a = np.asarray(d.actions, dtype=np.float32)
            if a.ndim != 2 or a.shape[1] != ACTION_DIM or len(a) == 0 or not np.isfinite(a).all():
                raise ValueError(
                    f"demonstrations[{i}].actions: need finite (T>0, {ACTION_DIM}), got {a.shape}"
                )
            if set(d.first_images) != set(CAMERAS):
                raise ValueError(
                    f"demonstrations[{i}].first_images: cameras {sorted(d.first_images)} != {CAMERAS}"
                )
            self._actions.append(a)
        first = self.demonstrations[0].first_images[CAMERAS[0]]
        self.image_height, self.image_width = int(first.shape[0]), int(first.shape[1])
        self.embed_fn = embed_fn
        self.vision_fn = vision_fn
        self._lock = threading.Lock()
        self._episodes: OrderedDict[str, _Episode] = OrderedDict()
        self.max_episodes = max_episodes
        observations = [
            DecodedObservation(
                images={c: np.asarray(d.first_images[c], dtype=np.uint8) for c in CAMERAS},
                state=np.asarray(d.first_state, dtype=np.float32),
                instruction=str(d.instruction),
            )
            for d in self.demonstrations
        ]
        keys = [
            _normalise(embed_fn(observations[i : i + batch_size]))
            for i in range(0, len(observations), batch_size)
        ]
        self.keys_ = np.concatenate(keys)
        if self.keys_.shape[0] != len(self.demonstrations):
            raise ValueError(
                f"embed_fn: returned {self.keys_.shape[0]} keys for {len(self.demonstrations)} inputs"
            )
        self.info = BackendInfo(
            backbone_id=backbone_id,
            cameras=CAMERAS,
            state_dim=STATE_DIM,
            action_dim=ACTION_DIM,
            chunk_length=int(chunk_length),
        )
        # One lookup or replay per request: nothing to gain from batching them.
        self.capabilities = ChunkCapabilities(
            batches=False,
            z_vis=vision_fn is not None,
            rtc_refusal=f"policy backend {backbone_id!r} has no real-time chunking",
        )
        logger.info(
            "retrieval library: %d demonstrations, keys %s", len(self.demonstrations), self.keys_.shape
        )

    # ------------------------------------------------------------------------------------------ lookup
    def nearest(self, observation: DecodedObservation) -> RetrievalMatch:
        """The demonstration whose first-observation key is most similar to this observation's."""
        from att_wire.observation import DecodedObservation

        missing = set(CAMERAS) - set(observation.images)
        if missing:
            raise ValueError(f"observation.images: missing cameras {sorted(missing)}")
        # Key the query at the library's image size so that a seen scene maps onto its own key.
        query = DecodedObservation(
            images={
                c: _resize(np.asarray(observation.images[c]), self.image_height, self.image_width)
                for c in CAMERAS
            },
            state=observation.state,
            instruction=observation.instruction,
        )
        q = _normalise(self.embed_fn([query]))
        if q.shape != (1, self.keys_.shape[1]):
            raise ValueError(f"embed_fn: query key shape {q.shape}, library keys {self.keys_.shape}")
        sims = self.keys_ @ q[0]
        i = int(np.argmax(sims))
        d = self.demonstrations[i]
        return RetrievalMatch(
            demo_index=i,
            episode_index=int(getattr(d, "episode_index", i)),
            similarity=float(sims[i]),
            instruction=str(d.instruction),
            meta=dict(getattr(d, "meta", {}) or {}),
        )

    def match(self, episode_id: str) -> RetrievalMatch | None:
        with self._lock:
            ep = self._episodes.get(episode_id)
            return ep.match if ep else None

    # -------------------------------------------------------------------------------- PolicyBackend
    def reset(self, episode_id: str) -> None:
        with self._lock:
            self._episodes.pop(episode_id, None)

    def predict_chunks(self, requests: Sequence[ChunkRequest]) -> list[ChunkResult]:
        """Each request's next actions of its episode's demonstration, nothing reused, and when wanted (and a
        ``vision_fn`` is given) the observation's z_vis (1, Dv). Open-loop replay needs no vision after the first
        chunk: that pass is the monitor's."""
        return [self._predict(r) for r in requests]

    def _predict(self, request: ChunkRequest) -> ChunkResult:
        if request.rtc is not None:
            raise RTCUnsupported(self.capabilities.rtc_refusal)
        episode_id, observation = request.episode_id, request.observation
        n = resolve_chunk_length(request.chunk_length, self.info.chunk_length)
        with self._lock:
            ep = self._episodes.get(episode_id)
        if ep is None:
            # First chunk of the episode: look up once, then follow that demonstration open loop.
            ep = _Episode(self.nearest(observation))
            logger.debug(
                "episode %s follows demo %d (sim %.4f)", episode_id, ep.match.demo_index, ep.match.similarity
            )
            with self._lock:
                self._episodes[episode_id] = ep
                while len(self._episodes) > self.max_episodes:
                    self._episodes.popitem(last=False)
        with self._lock:
            actions = self._actions[ep.match.demo_index]
            chunk = actions[ep.cursor : ep.cursor + n]
            ep.cursor += len(chunk)
            self._episodes.move_to_end(episode_id)
        if len(chunk) < n:
            # Past the demonstration: no motion, gripper 0 keeps LIBERO's gripper command where it was.
            hold = np.zeros((n - len(chunk), ACTION_DIM), dtype=np.float32)
            chunk = np.concatenate([chunk, hold])
        chunk = np.ascontiguousarray(chunk, dtype=np.float32)
        if not request.want_z_vis or self.vision_fn is None:
            return ChunkResult(chunk)
        z_vis = np.asarray(self.vision_fn([observation]), dtype=np.float32)
        if z_vis.ndim != 2 or z_vis.shape[0] != 1 or not np.isfinite(z_vis).all():
            raise ValueError(f"vision_fn: must return one finite row (1, Dv), got shape {z_vis.shape}")
        return ChunkResult(chunk, z_vis=z_vis)


def fused_embed_fn(backbone: Any) -> EmbedFn:
    """embed_fn over a backbone Backbone: z_fused of (first observation, instruction)."""
    from detector import fuse

    def embed(observations: Sequence[DecodedObservation]) -> np.ndarray:
        z_vis, z_text = backbone.embed(list(observations))
        return fuse(z_vis, z_text)

    return embed


def create_backend(config: Any) -> RetrievalPolicyBackend:
    """Builds the backend from services.policy.server.PolicyServiceConfig (backend="retrieval")."""
    from backbone import load_backbone
    from services.policy.demonstrations import load_demonstrations

    if not getattr(config, "retrieval_library", ""):
        raise ValueError(
            "retrieval_library: a demonstration dataset directory is required for backend=retrieval"
        )
    backbone = load_backbone(config.backbone)
    demos = load_demonstrations(config.retrieval_library)
    return RetrievalPolicyBackend(
        demos,
        fused_embed_fn(backbone),
        chunk_length=int(config.chunk_length) or DEFAULT_CHUNK_LENGTH,
        backbone_id=backbone.info.backbone_id,
        vision_fn=(lambda obs: backbone.embed(list(obs))[0]) if config.retrieval_vision else None,
    )
