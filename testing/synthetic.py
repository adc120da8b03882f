"""Synthetic, model-free Embedding and Policy services, and a bundle calibrated on synthetic embeddings.

They speak the real att.v1 protocol and validate observations like the real services, but answer in
microseconds from tables: embeddings per instruction (deterministic pseudo-random ones for unknown
instructions), Think answers per instruction, constant action chunks. What they are for: measuring the
gateway's non-model overhead (bench/bench_gateway.py), and driving the scoring / router / gateway services to
chosen decisions in tests. They are not a backbone: real embeddings come from services.embedding.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from att_wire.frames import EncoderInput, encoder_input_to_proto
from att_wire.observation import ObservationSpec, observation_from_proto
from att_wire.pb import (
    embedding_pb2,
    embedding_pb2_grpc,
    policy_pb2,
    policy_pb2_grpc,
    tensor_pb2,
)
from att_wire.services import service_full_name
from att_wire.tensors import from_proto, to_proto
from services.common.errors import rpc_errors
from services.common.server import ServerConfig, ServerHandle, build_server

SYNTHETIC_BACKBONE = "synthetic:loopback"
CAMERAS = ("image", "wrist_image")


@dataclass
class SyntheticBackbone:
    """The shape of the synthetic backbone and its tables."""

    vision_dim: int = 16
    text_dim: int = 12
    cameras: tuple[str, ...] = CAMERAS
    image_shape: tuple[int, int] = (32, 32)
    state_dim: int = 8
    action_dim: int = 7
    chunk_length: int = 10
    backbone_id: str = SYNTHETIC_BACKBONE
    # Per camera, the encoder input a client may resize to (none by default: frames travel at image_shape).
    camera_inputs: tuple[EncoderInput, ...] = ()
    # instruction -> (z_vis (Dv,), z_text (Dt,)); other instructions get seeded pseudo-random embeddings.
    embeddings: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    # instruction -> (enriched instruction, z_text of it (Dt,)); other instructions: Think does not parse.
    thoughts: dict[str, tuple[str, np.ndarray]] = field(default_factory=dict)
    # scene_key(observation) -> offset (Dv,) added to its z_vis: a scene that changed mid-episode (an object
    # moved), seen alike by Embed and by the policy's z_vis (one vision pass, as the real backbone).
    scene_offsets: dict[str, np.ndarray] = field(default_factory=dict)

    @staticmethod
    def scene_key(images: Mapping[str, np.ndarray]) -> str:
        """Identifies an observation's frames (a digest of the first camera's pixels)."""
        first = images[sorted(images)[0]]
        return hashlib.sha256(np.ascontiguousarray(first).tobytes()).hexdigest()[:16]

    def vision_of(self, instruction: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        """z_vis (Dv,) of an observation: the instruction's table entry plus its scene's offset, if any."""
        z_vis = self.embedding_of(instruction)[0]
        offset = self.scene_offsets.get(self.scene_key(images)) if self.scene_offsets else None
        return z_vis if offset is None else (z_vis + np.asarray(offset, np.float32)).astype(np.float32)

    @property
    def spec(self) -> ObservationSpec:
        return ObservationSpec(
            cameras=self.cameras,
            image_shape=self.image_shape,
            encoder_inputs=self.camera_inputs,
            state_dim=self.state_dim,
            require_state=True,
        )

    def info(self) -> tensor_pb2.BackboneInfo:
        info = tensor_pb2.BackboneInfo(
            backbone_id=self.backbone_id,
            vision_dim=self.vision_dim,
            text_dim=self.text_dim,
            cameras=self.cameras,
            state_dim=self.state_dim,
            action_dim=self.action_dim,
            image_height=self.image_shape[0],
            image_width=self.image_shape[1],
        )
        for entry in self.camera_inputs:
            encoder_input_to_proto(entry, info.camera_inputs.add())
        return info

    def embedding_of(self, instruction: str) -> tuple[np.ndarray, np.ndarray]:
        if instruction in self.embeddings:
            z_vis, z_text = self.embeddings[instruction]
            return np.asarray(z_vis, np.float32), np.asarray(z_text, np.float32)
        seed = int.from_bytes(hashlib.sha256(instruction.encode()).digest()[:8], "little")
        rng = np.random.default_rng(seed)
        return rng.normal(size=self.vision_dim).astype(np.float32), rng.normal(size=self.text_dim).astype(
            np.float32
        )

    def observation(self, instruction: str, seed: int = 0) -> dict[str, Any]:
        """A valid plain-dict observation for this backbone."""
        rng = np.random.default_rng(seed)
        h, w = self.image_shape
        return {
            "images": {cam: rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for cam in self.cameras},
            "state": rng.normal(size=self.state_dim).astype(np.float32),
            "instruction": instruction,
        }


class PeerControls:
    """Switches a test or benchmark flips on a running synthetic peer: fail or hang its calls."""

    def __init__(self) -> None:
        self.fail_code: grpc.StatusCode | None = None
        self.release = threading.Event()
        self.release.set()  # cleared = calls block until set (a hung peer)
        self.calls: dict[str, int] = {}
        self.finished: dict[str, int] = {}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)

    def enter(self, method: str, context: grpc.ServicerContext) -> None:
        with self._changed:
            self.calls[method] = self.calls.get(method, 0) + 1
            self._changed.notify_all()
        # A hung peer returns when released or when the caller gives up (its deadline passes or it cancels).
        while not self.release.wait(timeout=0.05):
            if not context.is_active():
                return
        if self.fail_code is not None:
            context.abort(self.fail_code, f"synthetic {method} failure")

    def finish(self, method: str) -> None:
        """A call of ``method`` has done its work (what ``wait_finished`` waits for)."""
        with self._changed:
            self.finished[method] = self.finished.get(method, 0) + 1
            self._changed.notify_all()

    def wait_called(self, method: str, count: int, timeout_s: float) -> bool:
        """Blocks until ``count`` calls of ``method`` have arrived (e.g. one now hanging on ``release``)."""
        with self._changed:
            return self._changed.wait_for(lambda: self.calls.get(method, 0) >= count, timeout_s)

    def wait_finished(self, method: str, count: int, timeout_s: float) -> bool:
        """Blocks until ``count`` calls of ``method`` have finished (e.g. a Reset sent in the background)."""
        with self._changed:
            return self._changed.wait_for(lambda: self.finished.get(method, 0) >= count, timeout_s)


class SyntheticEmbeddingServicer(embedding_pb2_grpc.EmbeddingServicer):
    def __init__(self, backbone: SyntheticBackbone, controls: PeerControls):
        self.backbone = backbone
        self.controls = controls
        self.last_observation: tensor_pb2.Observation | None = None  # as Embed got it: its frames as sent

    def Embed(
        self, request: embedding_pb2.EmbedRequest, context: grpc.ServicerContext
    ) -> embedding_pb2.EmbedResponse:
        self.controls.enter("Embed", context)
        with rpc_errors(context):
            if not request.observations:
                raise ValueError("observations: empty batch")
            rows = []
            self.last_observation = request.observations[-1]
            for i, obs in enumerate(request.observations):
                decoded = observation_from_proto(obs, self.backbone.spec, field=f"observations[{i}]")
                z_text = self.backbone.embedding_of(decoded.instruction)[1]
                rows.append((self.backbone.vision_of(decoded.instruction, decoded.images), z_text))
            z_vis = np.stack([r[0] for r in rows])
            z_text = np.stack([r[1] for r in rows])
            from detector import fuse

            return embedding_pb2.EmbedResponse(
                z_vis=to_proto(z_vis),
                z_text=to_proto(z_text),
                z_fused=to_proto(fuse(z_vis, z_text)),
                backbone_id=self.backbone.backbone_id,
            )

    def EmbedText(
        self, request: embedding_pb2.EmbedTextRequest, context: grpc.ServicerContext
    ) -> embedding_pb2.EmbedTextResponse:
        self.controls.enter("EmbedText", context)
        with rpc_errors(context):
            if not request.texts:
                raise ValueError("texts: empty batch")
            z_text = np.stack([self.backbone.embedding_of(t)[1] for t in request.texts])
            return embedding_pb2.EmbedTextResponse(
                z_text=to_proto(z_text), backbone_id=self.backbone.backbone_id
            )

    def Think(
        self, request: embedding_pb2.ThinkRequest, context: grpc.ServicerContext
    ) -> embedding_pb2.ThinkResponse:
        self.controls.enter("Think", context)
        with rpc_errors(context):
            decoded = observation_from_proto(request.observation, self.backbone.spec)
            thought = self.backbone.thoughts.get(decoded.instruction)
            if thought is None:
                return embedding_pb2.ThinkResponse(
                    parsed=False,
                    raw_text="I am not sure.",
                    parse_error="no 'Objects:' line",
                    backbone_id=self.backbone.backbone_id,
                )
            enriched, z_text = thought
            return embedding_pb2.ThinkResponse(
                parsed=True,
                raw_text=f"Objects: synthetic\nTarget: synthetic\nSteps: 1. {decoded.instruction}",
                objects="synthetic",
                target="synthetic",
                steps=[decoded.instruction],
                enriched_instruction=enriched,
                z_text=to_proto(np.asarray(z_text, np.float32).reshape(1, -1)),
                backbone_id=self.backbone.backbone_id,
            )

    def GetBackboneInfo(
        self, request: tensor_pb2.GetBackboneInfoRequest, context: grpc.ServicerContext
    ) -> tensor_pb2.BackboneInfo:
        return self.backbone.info()


class SyntheticPolicyServicer(policy_pb2_grpc.PolicyServicer):
    def __init__(self, backbone: SyntheticBackbone, controls: PeerControls):
        self.backbone = backbone
        self.controls = controls
        self.last_observation: tensor_pb2.Observation | None = None
        self.resets: list[str] = []
        self.instructions: list[str] = []
        # Set: each chunk's first action dimension is the observation's state[0], so a test can tell whose
        # observation a chunk answers (pipelining: chunks of different episodes never mix).
        self.echo_state = False
        self.chunk_episodes: list[
            str
        ] = []  # the episode of every PredictChunk, in order (which replica served it)
        # Real-time chunking: (rtc_prefix or None, rtc_inference_delay) of every PredictChunk, in order. The
        # synthetic policy only records them (its chunks are not conditioned); rtc_supported False refuses them
        # as a backbone without RTC does (FAILED_PRECONDITION).
        self.rtc_requests: list[tuple[np.ndarray | None, int]] = []
        self.rtc_supported = True

    def Reset(
        self, request: policy_pb2.ResetRequest, context: grpc.ServicerContext
    ) -> policy_pb2.ResetResponse:
        self.controls.enter("Reset", context)
        self.resets.append(request.episode_id)
        self.controls.finish("Reset")
        return policy_pb2.ResetResponse()

    def PredictChunk(
        self, request: policy_pb2.PredictChunkRequest, context: grpc.ServicerContext
    ) -> policy_pb2.PredictChunkResponse:
        self.controls.enter("PredictChunk", context)
        with rpc_errors(context):
            self.last_observation = request.observation  # as PredictChunk got it: its frames as sent
            decoded = observation_from_proto(request.observation, self.backbone.spec)
            self.instructions.append(decoded.instruction)
            self.chunk_episodes.append(request.episode_id)
            prefix = (
                from_proto(request.rtc_prefix, "rtc_prefix", ndim=2)
                if request.HasField("rtc_prefix")
                else None
            )
            if prefix is not None and not self.rtc_supported:
                context.abort(
                    grpc.StatusCode.FAILED_PRECONDITION, "synthetic backbone has no real-time chunking"
                )
            self.rtc_requests.append(
                (None if prefix is None else np.array(prefix), request.rtc_inference_delay)
            )
            n = request.chunk_length or self.backbone.chunk_length
            actions = np.zeros((n, self.backbone.action_dim), np.float32)
            actions[:, -1] = -1.0  # gripper open
            if self.echo_state:  # and actions[i, 1] = i: a chunk's slices tell apart
                actions[:, 0] = decoded.state[0]
                actions[:, 1] = np.arange(n)
            z_vis = self.backbone.vision_of(decoded.instruction, decoded.images)
            self.controls.finish("PredictChunk")
            return policy_pb2.PredictChunkResponse(actions=to_proto(actions), z_vis=to_proto(z_vis[None, :]))

    def GetBackboneInfo(
        self, request: tensor_pb2.GetBackboneInfoRequest, context: grpc.ServicerContext
    ) -> tensor_pb2.BackboneInfo:
        return self.backbone.info()


@dataclass
class SyntheticPeer:
    port: int
    handle: ServerHandle
    controls: PeerControls
    servicer: Any

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.controls.release.set()
        self.handle.stop(None)


def start_synthetic_embedding(
    backbone: SyntheticBackbone, config: ServerConfig | None = None
) -> SyntheticPeer:
    controls = PeerControls()
    servicer = SyntheticEmbeddingServicer(backbone, controls)
    _server, port, handle = build_server(
        config or ServerConfig(),
        lambda s: embedding_pb2_grpc.add_EmbeddingServicer_to_server(servicer, s),
        [service_full_name(embedding_pb2, "Embedding")],
    )
    handle.mark_serving()
    return SyntheticPeer(port, handle, controls, servicer)


def start_synthetic_policy(backbone: SyntheticBackbone, config: ServerConfig | None = None) -> SyntheticPeer:
    controls = PeerControls()
    servicer = SyntheticPolicyServicer(backbone, controls)
    _server, port, handle = build_server(
        config or ServerConfig(),
        lambda s: policy_pb2_grpc.add_PolicyServicer_to_server(servicer, s),
        [service_full_name(policy_pb2, "Policy")],
    )
    handle.mark_serving()
    return SyntheticPeer(port, handle, controls, servicer)


def synthetic_dataset(
    path: str | Path, backbone: SyntheticBackbone, n: int = 160, shift: float = 3.0, seed: int = 0
) -> Path:
    """Rollouts of two clusters: successes around the origin, failures shifted by ``shift`` (detector format)."""
    from detector import save_dataset

    rng = np.random.default_rng(seed)
    z_vis = rng.normal(size=(n, backbone.vision_dim)).astype(np.float32)
    z_text = rng.normal(size=(n, backbone.text_dim)).astype(np.float32)
    half = n // 2
    z_vis[half:] += shift
    z_text[half:] += shift
    outcome = np.r_[np.ones(half), np.zeros(n - half)].astype(np.int8)
    return save_dataset(
        path,
        z_vis=z_vis,
        z_text=z_text,
        outcome=outcome,
        episode_id=np.array([f"synthetic-{i}" for i in range(n)]),
        suite=np.array(["synthetic"] * n),
        variant=np.array(["base"] * half + ["shifted"] * (n - half)),
        meta={"backbone_id": backbone.backbone_id, "created_by": "testing.synthetic"},
    )


def synthetic_bundle(
    directory: str | Path, backbone: SyntheticBackbone, *, config: str = "gmm_fused", seed: int = 0
) -> Path:
    """A real bundle (detector.calibrate) fitted on ``synthetic_dataset``, saved to ``directory``."""
    from detector import DetectorSettings, TrainSettings, calibrate, load_dataset

    directory = Path(directory)
    data = load_dataset(synthetic_dataset(directory.with_suffix(".dataset.npz"), backbone, seed=seed))
    bundle = calibrate(
        data,
        config,
        seed=seed,
        detector_settings=DetectorSettings(pca_dim=8, n_init=1),
        train_settings=TrainSettings(max_epochs=60),
        evaluate=False,
    )
    bundle.save(directory)
    return directory


def bundle_around(
    directory: str | Path,
    backbone_id: str,
    z_vis: np.ndarray,
    z_text: np.ndarray,
    *,
    n: int = 160,
    seed: int = 0,
) -> Path:
    """A real bundle on which a real backbone's observations Act, without rollouts: successes scattered tightly
    around the given embeddings (B, D), failures around them shifted by several of their own spreads. For
    benchmarks and tests that need a stack on any checkpoint to Act (bench/gpu_check.py); says so in its meta.
    Raises ValueError if the fitted bundle does not Act on the given embeddings."""
    from detector import DetectorSettings, TrainSettings, calibrate, load_dataset, save_dataset

    rng = np.random.default_rng(seed)
    z_vis, z_text = np.atleast_2d(z_vis).astype(np.float32), np.atleast_2d(z_text).astype(np.float32)
    half = n // 2

    def rows(z: np.ndarray) -> np.ndarray:
        scale = float(np.std(z)) or 1.0
        centres = z[rng.integers(0, len(z), n)]
        out = centres + rng.normal(scale=0.05 * scale, size=centres.shape)
        out[half:] += 3.0 * scale * np.sign(rng.normal(size=z.shape[1]))
        return out.astype(np.float32)

    directory = Path(directory)
    data = load_dataset(
        save_dataset(
            directory.with_suffix(".dataset.npz"),
            z_vis=rows(z_vis),
            z_text=rows(z_text),
            outcome=np.r_[np.ones(half), np.zeros(n - half)].astype(np.int8),
            episode_id=np.array([f"around-{i}" for i in range(n)]),
            suite=np.array(["around"] * n),
            variant=np.array(["base"] * half + ["shifted"] * (n - half)),
            meta={"backbone_id": backbone_id, "created_by": "testing.synthetic.bundle_around"},
        )
    )
    bundle = calibrate(
        data,
        "gmm_fused",
        seed=seed,
        detector_settings=DetectorSettings(pca_dim=8, n_init=1),
        train_settings=TrainSettings(max_epochs=60),
        evaluate=False,
    )
    bundle.save(directory)
    decisions = np.argmax(bundle.classify(bundle.score_vector(z_vis, z_text)), axis=1)
    if (decisions != 0).any():
        raise ValueError(
            f"bundle_around: the bundle does not Act on the given embeddings ({decisions.tolist()})"
        )
    return directory


def embeddings_by_decision(
    bundle: Any, backbone: SyntheticBackbone, seed: int = 0
) -> Mapping[int, tuple[np.ndarray, np.ndarray]]:
    """One (z_vis, z_text) pair per decision the bundle's MLP makes (0 Act, 1 Think, 2 Abstain), searched on
    lines between the synthetic clusters. Lets tests and benchmarks drive the router to a chosen decision."""
    rng = np.random.default_rng(seed)
    found: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(20):
        a_v, a_t = rng.normal(size=backbone.vision_dim), rng.normal(size=backbone.text_dim)
        b_v, b_t = a_v + 3.0 + rng.normal(size=a_v.shape), a_t + 3.0 + rng.normal(size=a_t.shape)
        lam = np.linspace(0.0, 1.5, 61)[:, None]
        z_vis = ((1 - lam) * a_v + lam * b_v).astype(np.float32)
        z_text = ((1 - lam) * a_t + lam * b_t).astype(np.float32)
        decisions = np.argmax(bundle.classify(bundle.score_vector(z_vis, z_text)), axis=1)
        for d in (0, 1, 2):
            if d not in found and (decisions == d).any():
                i = int(np.flatnonzero(decisions == d)[0])
                found[d] = (z_vis[i], z_text[i])
        if len(found) == 3:
            break
    return found


def think_texts_by_resolution(
    bundle: Any, z_vis: np.ndarray, backbone: SyntheticBackbone, seed: int = 0
) -> Mapping[int, np.ndarray]:
    """Post-Think text embeddings for one z_vis: {0: one the post-Think check accepts (Act), 2: one it refuses}."""
    rng = np.random.default_rng(seed)
    found: dict[int, np.ndarray] = {}
    vis = np.asarray(z_vis, np.float32).reshape(1, -1)
    for _ in range(50):
        a_t = rng.normal(size=backbone.text_dim) * 0.5
        lam = np.linspace(0.0, 2.0, 41)[:, None]
        z_text = (a_t + lam * 3.0).astype(np.float32)
        probs = bundle.classify_think(bundle.think_score_vector(np.repeat(vis, len(z_text), 0), z_text))
        top = np.argmax(probs, axis=1)
        for d, mask in ((0, top == 0), (2, top != 0)):
            if d not in found and mask.any():
                found[d] = z_text[int(np.flatnonzero(mask)[0])]
        if len(found) == 2:
            break
    return found


def cached_synthetic_bundle(
    cache_dir: str | Path, backbone: SyntheticBackbone, *, config: str = "gmm_fused", seed: int = 0
) -> Path:
    """``synthetic_bundle`` built once per (backbone shape, config, seed) under ``cache_dir``; rebuilt if the
    cached one no longer loads (e.g. after a bundle format change)."""
    from detector import BundleError, CalibrationBundle

    key = f"{backbone.backbone_id}|{backbone.vision_dim}|{backbone.text_dim}|{config}|{seed}"
    name = f"synthetic-{config}-{hashlib.sha256(key.encode()).hexdigest()[:12]}"
    path = Path(cache_dir) / "synthetic-bundles" / name
    if path.exists():
        try:
            CalibrationBundle.load(path)
            return path
        except BundleError:
            import shutil

            shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{name}.{os.getpid()}")
    synthetic_bundle(tmp, backbone, config=config, seed=seed)
    try:
        tmp.rename(path)
    except OSError:  # another process built it meanwhile
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return path


@dataclass
class SyntheticChain:
    """Synthetic embedding and policy peers in front of the real scoring, router and gateway servers, all in
    this process on loopback. ``stop`` stops them all, gateway first."""

    embedding: SyntheticPeer
    policy: SyntheticPeer
    scoring: Any  # services.scoring.server.ScoringServer
    router: Any  # services.router.server.RouterServer
    gateway: Any  # services.gateway.server.GatewayServer

    @property
    def target(self) -> str:
        """The gateway's host:port."""
        return f"127.0.0.1:{self.gateway.port}"

    def stop(self) -> None:
        self.gateway.stop(None)
        self.router.stop(None)
        self.scoring.stop(None)
        self.policy.stop()
        self.embedding.stop()


def start_chain(
    backbone: SyntheticBackbone,
    bundle: str | Path,
    *,
    bundle_root: str | Path | None = None,
    episode_store: str | Path = "",
    server: ServerConfig | None = None,
    score_in_process: bool = False,
    **gateway_options: Any,
) -> SyntheticChain:
    """The whole StartEpisode -> Step -> EndEpisode chain on port 0: synthetic embedding + policy (``backbone``),
    real scoring and router on ``bundle`` (the router's ``score_in_process`` as given), real gateway
    (``gateway_options``: further GatewayServiceConfig fields; ``route_in_process`` routes on ``bundle`` too).
    ReloadBundle names bundles under ``bundle_root`` (default: the folder ``bundle`` lies in, so its siblings
    reload by their folder names). Whatever started is stopped again if a later part fails to start."""
    from services.gateway.config import GatewayServiceConfig
    from services.gateway.server import build_gateway_server
    from services.router.server import RouterServiceConfig, build_router_server
    from services.scoring.server import ScoringServiceConfig, build_scoring_server

    def own[C](config: C) -> C:
        # server unset: each keeps its own default (the gateway and router want more threads than the rest)
        return config if server is None else dataclasses.replace(config, server=server)  # type: ignore[type-var]

    root = str(Path(bundle).parent if bundle_root is None else bundle_root)
    started: list[Any] = []
    try:
        embedding = start_synthetic_embedding(backbone, server)
        started.append(embedding.stop)
        policy = start_synthetic_policy(backbone, server)
        started.append(policy.stop)
        scoring = build_scoring_server(own(ScoringServiceConfig(bundle=str(bundle), bundle_root=root)))
        started.append(lambda: scoring.stop(None))
        router = build_router_server(
            own(
                RouterServiceConfig(
                    bundle=str(bundle),
                    bundle_root=root,
                    scoring_target=f"127.0.0.1:{scoring.port}",
                    embedding_target=embedding.target,
                    score_in_process=score_in_process,
                )
            )
        )
        started.append(lambda: router.stop(None))
        gateway_options.setdefault("startup_timeout_s", 60.0)
        gateway_options.setdefault("policy_target", policy.target)  # another policy service (benchmarks)
        if gateway_options.get("route_in_process"):
            gateway_options.setdefault("bundle", str(bundle))
        gateway_options.setdefault("bundle_root", root)  # ReloadBundle (routing in process) and ShadowBundle
        gateway = build_gateway_server(
            own(
                GatewayServiceConfig(
                    embedding_target=embedding.target,
                    router_target=f"127.0.0.1:{router.port}",
                    scoring_target=f"127.0.0.1:{scoring.port}",
                    episode_store=str(episode_store),
                    **gateway_options,
                )
            )
        )
    except BaseException:
        for stop in reversed(started):
            stop()
        raise
    return SyntheticChain(embedding, policy, scoring, router, gateway)


def monitor_around(z_vis: np.ndarray, z_text: np.ndarray, seed: int = 0, alpha: float = 0.1) -> Any:
    """A run-time monitor (detector.monitor.StepMonitor) whose successful rollouts stay near (z_vis, z_text):
    6 chunk boundaries 10 env steps apart, small noise; 40 reference and 60 calibration episodes."""
    from detector.monitor import Rollouts, StepMonitor

    rng = np.random.default_rng(seed)
    vis, text = np.asarray(z_vis, np.float32).reshape(-1), np.asarray(z_text, np.float32).reshape(-1)

    def rollouts(n: int) -> Rollouts:
        steps = 6
        return Rollouts(
            z_vis=(vis + 0.05 * rng.standard_normal((n, steps, vis.size))).astype(np.float32),
            z_text=(text + 0.01 * rng.standard_normal((n, text.size))).astype(np.float32),
            t=(np.arange(steps, dtype=np.int32)[None, :] * 10).repeat(n, axis=0),
            valid=np.ones((n, steps), dtype=bool),
            outcome=np.ones(n, dtype=np.int8),
        )

    monitor = StepMonitor(alpha=alpha, n_progress_bins=2, probe=False, random_state=seed)
    return monitor.fit(rollouts(40), rollouts(60))


def bundle_with_monitor(bundle: str | Path, monitor: Any, out: str | Path) -> Path:
    """``bundle``'s detectors and router with ``monitor`` folded in, saved to ``out``."""
    from detector import CalibrationBundle

    base = CalibrationBundle.load(bundle)
    return CalibrationBundle(
        config=base.config,
        detectors=base.detectors,
        router=base.router,
        think_router=base.think_router,
        backbone_id=base.backbone_id,
        manifest={k: v for k, v in base.manifest.items() if k not in ("bundle_id", "files")},
        baseline=base.baseline,
        monitor=monitor,
    ).save(out)


def main(argv: list[str] | None = None) -> int:
    """`python -m testing.synthetic embedding|policy --port N [--bundle DIR]` (for benchmarks)."""
    import argparse
    import logging

    from services.common.server import serve_forever

    parser = argparse.ArgumentParser(description="a synthetic, model-free embedding or policy service")
    parser.add_argument("role", choices=("embedding", "policy"))
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--max-workers", type=int, default=16)
    parser.add_argument(
        "--bundle", default="", help="map --act-instruction to embeddings this bundle Acts on"
    )
    parser.add_argument("--act-instruction", default="act task")
    parser.add_argument("--image-size", type=int, default=32, help="height and width of the camera frames")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    backbone = SyntheticBackbone(image_shape=(args.image_size, args.image_size))
    if args.bundle:
        from detector import CalibrationBundle

        backbone.embeddings[args.act_instruction] = embeddings_by_decision(
            CalibrationBundle.load(args.bundle), backbone
        )[0]
    config = ServerConfig(host=args.host, port=args.port, max_workers=args.max_workers)
    peer = (start_synthetic_embedding if args.role == "embedding" else start_synthetic_policy)(
        backbone, config
    )
    print(peer.port, flush=True)
    serve_forever(peer.handle.server, peer.handle, grace_s=1.0)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
