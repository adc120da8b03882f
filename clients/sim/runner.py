"""LIBERO / LIBERO-PRO episode runners: ``baseline`` (policy service direct) and ``routed`` (through the gateway).

One episode is named by :class:`EpisodeSpec` (suite, variant, task, init state, seed, mode) and ends as one
:class:`EpisodeRecord`. :func:`run_episodes` runs many of them in parallel environment processes (spawn; each
worker owns its LIBERO env and its own gRPC channels), appends every finished episode as one JSON line to a
cache file, and skips the episodes already in that cache, so an interrupted run continues where it stopped.

Time accounting (per episode, wall clock, ``time.perf_counter``):

- ``inference_s``: from the first request of the episode (Reset / StartEpisode) to its end, env steps
  included: the paper's T_inf. An Abstain ends the episode right after StartEpisode.
- ``ttfa_s``: from that first request until the first action is in hand (None when no action came).
- ``policy_s``: time inside policy / gateway calls only.
- ``saved_steps``: on Abstain, the suite's step limit (nothing was executed). The report turns it into time
  saved against the baseline run of the same episode when both were run.

A policy or gateway call that fails (gRPC error, timeout, malformed chunk) marks the episode ``errored``,
never successful, and the run goes on with the next episode.

Rendering: the cameras render only for the observations a service gets (the first frame, and the frame after
the last executed action of each chunk that is followed by another request) and for videos; the other env steps
skip the renderer (~8 ms instead of ~130 ms per step at 64 px on this CPU) and the frames sent are the ones a
fully rendered run would send (``clients.sim.libero_env``, tests/test_sim_render.py).

Rollout collection: with ``collect_dir`` set, every finished episode also stores its first-timestep
embeddings (z_vis, z_text from the Embedding service on the first observation, and z_text_think from the
gateway's Think trace where Think ran) in a small ``.npz`` next to the cache; :func:`write_collection` turns
them into the detector's dataset file (``detector.save_dataset``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

MODES = ("baseline", "routed")
STATUS_OK = "ok"
STATUS_ERRORED = "errored"
ACTION_DIM = 7


class RunnerError(ValueError):
    """Bad runner configuration or a malformed cache line, naming the field."""


class ChunkError(ValueError):
    """A policy / gateway answered with an action chunk the env cannot execute."""


# --------------------------------------------------------------------------------------------------------------
# Episode identity and results


@dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    variant: str
    task_id: int
    init_index: int
    seed: int
    mode: str

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise RunnerError(f"mode: {self.mode!r} is not one of {', '.join(MODES)}")
        if self.task_id < 0 or self.init_index < 0 or self.seed < 0:
            raise RunnerError(
                f"task_id/init_index/seed: must be >= 0, got {self.task_id}/{self.init_index}/{self.seed}"
            )

    @property
    def key(self) -> str:
        return episode_key(self.suite, self.variant, self.task_id, self.init_index, self.seed, self.mode)

    @property
    def pair_key(self) -> str:
        """The key without the mode: the same episode under the other mode shares it."""
        return episode_pair_key(self.suite, self.variant, self.task_id, self.init_index, self.seed)


def episode_pair_key(suite: str, variant: str, task_id: int, init_index: int, seed: int) -> str:
    return f"{suite}/{variant}/{task_id}/{init_index}/{seed}"


def episode_key(suite: str, variant: str, task_id: int, init_index: int, seed: int, mode: str) -> str:
    return f"{episode_pair_key(suite, variant, task_id, init_index, seed)}/{mode}"


@dataclass
class EpisodeRecord:
    """One finished (or errored) episode; one JSON line in the cache."""

    suite: str
    variant: str
    task_id: int
    init_index: int
    seed: int
    mode: str
    status: str = STATUS_OK  # "ok" | "errored"
    success: bool = False
    steps: int = 0
    max_steps: int = 0
    # Routed only: the final decision ("act" | "abstain") and the MLP's first one ("act" | "think" | "abstain").
    decision: str | None = None
    initial_decision: str | None = None
    think_ran: bool = False
    think_parsed: bool | None = None
    reason: str = ""
    inference_s: float | None = None
    ttfa_s: float | None = None
    policy_s: float = 0.0
    n_chunks: int = 0
    saved_steps: int = 0
    episode_id: str = ""
    instruction: str = ""
    bundle_id: str = ""
    gateway_timings: dict[str, float] = field(default_factory=dict)
    error: str = ""
    error_stage: str = ""  # "policy" | "gateway" | "embedding" | "env" | "chunk"
    embedding_file: str = ""  # relative to the cache's directory; "" when not collected
    video_file: str = ""
    backbone_id: str = ""  # of the Embedding service that gave the collected embeddings
    finished_at: float = 0.0
    worker_pid: int = 0

    @property
    def key(self) -> str:
        return episode_key(self.suite, self.variant, self.task_id, self.init_index, self.seed, self.mode)

    @property
    def pair_key(self) -> str:
        """The key without the mode: the same episode under the other mode shares it."""
        return episode_pair_key(self.suite, self.variant, self.task_id, self.init_index, self.seed)

    @property
    def errored(self) -> bool:
        return self.status == STATUS_ERRORED

    @property
    def through_think(self) -> bool:
        return self.initial_decision == "think"

    def to_json(self) -> str:
        return json.dumps({"key": self.key, **asdict(self)}, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpisodeRecord:
        names = {f.name for f in fields(cls)}
        missing = [n for n in ("suite", "variant", "task_id", "init_index", "seed", "mode") if n not in data]
        if missing:
            raise RunnerError(f"record: missing field(s) {', '.join(missing)}")
        rec = cls(**{k: v for k, v in data.items() if k in names})
        if rec.status not in (STATUS_OK, STATUS_ERRORED):
            raise RunnerError(f"record.status: {rec.status!r} is not 'ok' or 'errored'")
        if rec.mode not in MODES:
            raise RunnerError(f"record.mode: {rec.mode!r} is not one of {', '.join(MODES)}")
        return rec


def record_for(spec: EpisodeSpec, **values: Any) -> EpisodeRecord:
    return EpisodeRecord(
        suite=spec.suite,
        variant=spec.variant,
        task_id=spec.task_id,
        init_index=spec.init_index,
        seed=spec.seed,
        mode=spec.mode,
        **values,
    )


# --------------------------------------------------------------------------------------------------------------
# Observation / action mapping


def check_chunk(actions: Any, field_name: str, action_dim: int = ACTION_DIM) -> np.ndarray:
    """A policy's chunk as float64 (T, action_dim) for LIBERO; ChunkError naming ``field_name`` otherwise."""
    if actions is None:
        raise ChunkError(f"{field_name}: no action chunk in the answer")
    arr = np.asarray(actions)
    if arr.dtype.kind != "f":
        raise ChunkError(f"{field_name}: dtype must be floating, got {arr.dtype}")
    if arr.ndim == 1 and arr.shape[0] == action_dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != action_dim or arr.shape[0] == 0:
        raise ChunkError(f"{field_name}: expected shape (T>0, {action_dim}), got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ChunkError(f"{field_name}: contains NaN or Inf")
    return arr.astype(np.float64)


def observation_for_wire(obs: dict[str, Any]) -> dict[str, Any]:
    """The env's observation as the client SDK's plain dict (HxWx3 uint8 images, float32 state, instruction)."""
    images = obs.get("images") or {}
    if not images:
        raise RunnerError(
            "observation.images: no camera frames (an env without cameras, or a step that was not rendered)"
        )
    out_images: dict[str, np.ndarray] = {}
    for name, image in images.items():
        img = np.ascontiguousarray(image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise RunnerError(
                f"observation.images[{name!r}]: must be HxWx3 uint8, got {img.dtype} {img.shape}"
            )
        out_images[name] = img
    state = np.asarray(obs["state"], dtype=np.float32).reshape(-1)
    instruction = str(obs["instruction"])
    if not instruction.strip():
        raise RunnerError("observation.instruction: must not be empty")
    return {"images": out_images, "state": state, "instruction": instruction}


# --------------------------------------------------------------------------------------------------------------
# Configuration


def _csv(value: str | Sequence[str]) -> tuple[str, ...]:
    items = value.split(",") if isinstance(value, str) else list(value)
    return tuple(s.strip() for s in items if s.strip())


@dataclass
class RunConfig:
    suites: tuple[str, ...] = field(default=("libero_object",), metadata={"help": "LIBERO suites"})
    variants: tuple[str, ...] = field(default=("base",), metadata={"help": "base, lan, object, swap, task"})
    episodes: int = field(default=1, metadata={"help": "episodes (init states) per task and seed"})
    seeds: int = field(default=1, metadata={"help": "number of seeds (0..S-1); init states shift by seed"})
    tasks: tuple[int, ...] | None = field(default=None, metadata={"help": "task ids to run; None: all"})
    modes: tuple[str, ...] = field(default=("routed",), metadata={"help": "baseline and/or routed"})
    gateway: str = field(default="127.0.0.1:50051", metadata={"help": "gateway host:port (routed)"})
    policy: str = field(default="127.0.0.1:50055", metadata={"help": "policy service host:port (baseline)"})
    embedding: str = field(default="127.0.0.1:50052", metadata={"help": "embedding service (collection)"})
    workers: int = field(default=1, metadata={"help": "env processes; 0 runs in this process"})
    image_size: int = field(default=256, metadata={"help": "camera height = width in pixels"})
    max_steps: int | None = field(default=None, metadata={"help": "cap on env steps below the suite limit"})
    settle_steps: int = field(default=10, metadata={"help": "no-op steps after loading the init state"})
    actions_per_chunk: int | None = field(
        default=None,
        metadata={"help": "actions executed per chunk before asking again; None: the whole chunk"},
    )
    timeout_s: float = field(default=60.0, metadata={"help": "deadline of each policy / gateway call"})
    cache_path: str = field(default="sim_cache/episodes.jsonl", metadata={"help": "resumable JSONL cache"})
    collect: bool = field(default=False, metadata={"help": "store first-timestep embeddings per episode"})
    retry_errored: bool = field(default=False, metadata={"help": "rerun episodes the cache holds as errored"})
    progress: bool = field(default=True, metadata={"help": "tqdm progress bars"})
    render_every_step: bool = field(
        default=False,
        metadata={"help": "render the cameras on every env step, not only for the frames sent (benchmarks)"},
    )
    video_dir: str | None = field(
        default=None,
        metadata={
            "help": "write mp4 clips of the first episode (seed 0, first init state) of each task and mode"
        },
    )

    def __post_init__(self) -> None:
        self.suites = _csv(self.suites)
        self.variants = _csv(self.variants)
        self.modes = _csv(self.modes)
        if not self.suites:
            raise RunnerError("suites: at least one suite is required")
        if not self.variants:
            raise RunnerError("variants: at least one variant is required")
        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            raise RunnerError(f"modes: {bad or 'none'} not in {', '.join(MODES)}")
        for name in ("episodes", "seeds"):
            if int(getattr(self, name)) < 1:
                raise RunnerError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.workers < 0:
            raise RunnerError(f"workers: must be >= 0, got {self.workers}")
        if not 16 <= self.image_size <= 1024:
            raise RunnerError(f"image_size: {self.image_size} outside [16, 1024]")
        if self.max_steps is not None and self.max_steps < 1:
            raise RunnerError(f"max_steps: must be >= 1, got {self.max_steps}")
        if self.actions_per_chunk is not None and self.actions_per_chunk < 1:
            raise RunnerError(f"actions_per_chunk: must be >= 1, got {self.actions_per_chunk}")
        if self.settle_steps < 0:
            raise RunnerError(f"settle_steps: must be >= 0, got {self.settle_steps}")
        if self.timeout_s <= 0:
            raise RunnerError(f"timeout_s: must be > 0, got {self.timeout_s}")
        if self.tasks is not None:
            self.tasks = tuple(int(t) for t in self.tasks)
            if any(t < 0 for t in self.tasks):
                raise RunnerError(f"tasks: ids must be >= 0, got {self.tasks}")

    @property
    def embedding_dir(self) -> Path:
        return Path(self.cache_path).parent / "embeddings"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def plan_episodes(
    config: RunConfig,
    n_tasks: Callable[[str, str], int] | None = None,
    n_init_states: Callable[[str, str, int], int] | None = None,
) -> list[EpisodeSpec]:
    """Every episode of the run, grouped by task so that a worker reuses its env.

    Seed s runs init states (s * episodes + e) mod n_init for e < episodes: seeds differ in their scenes.
    """
    if n_tasks is None or n_init_states is None:
        from clients.sim.libero_env import list_tasks

        cache: dict[tuple[str, str], list[Any]] = {}

        def _tasks(suite: str, variant: str) -> list[Any]:
            if (suite, variant) not in cache:
                cache[(suite, variant)] = list_tasks(suite, variant)
            return cache[(suite, variant)]

        n_tasks = n_tasks or (lambda s, v: len(_tasks(s, v)))
        n_init_states = n_init_states or (lambda s, v, t: _tasks(s, v)[t].n_init_states)
    specs: list[EpisodeSpec] = []
    for suite in config.suites:
        for variant in config.variants:
            total = n_tasks(suite, variant)
            task_ids = config.tasks if config.tasks is not None else tuple(range(total))
            for t in task_ids:
                if t >= total:
                    raise RunnerError(f"tasks: task {t} out of range [0, {total}) for {suite}/{variant}")
                n_init = n_init_states(suite, variant, t)
                for seed in range(config.seeds):
                    for e in range(config.episodes):
                        init = (seed * config.episodes + e) % n_init
                        for mode in config.modes:
                            specs.append(EpisodeSpec(suite, variant, t, init, seed, mode))
    return specs


# --------------------------------------------------------------------------------------------------------------
# The resumable cache


def read_cache(path: str | Path) -> dict[str, EpisodeRecord]:
    """Records by key; a torn last line (an interrupted write) is skipped with a warning, later lines win."""
    path = Path(path)
    records: dict[str, EpisodeRecord] = {}
    if not path.exists():
        return records
    with path.open("r", encoding="utf-8") as handle:
        for lineno, line in enumerate(handle, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = EpisodeRecord.from_dict(json.loads(line))
            except (json.JSONDecodeError, TypeError, RunnerError) as exc:
                logger.warning("%s:%d: skipping unreadable cache line (%s)", path, lineno, exc)
                continue
            records[rec.key] = rec
    return records


def append_cache(path: str | Path, record: EpisodeRecord) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", encoding="utf-8") as handle:
        handle.write(record.to_json() + "\n")
        handle.flush()
        os.fsync(handle.fileno())


# --------------------------------------------------------------------------------------------------------------
# Clients and envs owned by one worker


class EpisodeWorker:
    """Runs episodes one after the other; owns one LIBERO env (rebuilt when the task changes) and its channels.

    ``env_factory(task, image_size, seed, settle_steps, max_steps)`` builds the env; the default builds
    :class:`clients.sim.libero_env.LiberoEpisodeEnv`; the runner calls ``env.reset(i)`` (rendered) and
    ``env.step(action, render=...)``, asking for camera frames only at chunk boundaries (and for videos).
    """

    def __init__(self, config: RunConfig, env_factory: Callable[..., Any] | None = None) -> None:
        self.config = config
        self.env_factory = env_factory or _default_env_factory
        self._env: Any = None
        self._env_task: tuple[str, str, int] | None = None
        self._tasks: dict[tuple[str, str], list[Any]] = {}
        self._policy: Any = None
        self._gateway: Any = None
        self._embedding: Any = None
        self._video: Any = None
        self._embedding_info: dict[str, Any] | None = None

    # clients are created lazily, in the process that uses them (gRPC channels must not cross a fork)
    @property
    def policy(self) -> Any:
        if self._policy is None:
            from att_wire.client import PolicyClient

            self._policy = PolicyClient(self.config.policy, timeout_s=self.config.timeout_s)
        return self._policy

    @property
    def gateway(self) -> Any:
        if self._gateway is None:
            from att_wire.client import GatewayClient

            self._gateway = GatewayClient(self.config.gateway, timeout_s=self.config.timeout_s)
        return self._gateway

    @property
    def embedding(self) -> Any:
        if self._embedding is None:
            from att_wire.client import EmbeddingClient

            self._embedding = EmbeddingClient(self.config.embedding, timeout_s=self.config.timeout_s)
        return self._embedding

    def _task(self, suite: str, variant: str, task_id: int) -> Any:
        if (suite, variant) not in self._tasks:
            from clients.sim.libero_env import list_tasks

            self._tasks[(suite, variant)] = list_tasks(suite, variant)
        return self._tasks[(suite, variant)][task_id]

    def env_for(self, spec: EpisodeSpec) -> Any:
        wanted = (spec.suite, spec.variant, spec.task_id)
        if self._env is None or self._env_task != wanted:
            self.close_env()
            task = self._task(*wanted)
            max_steps = (
                task.max_steps
                if self.config.max_steps is None
                else min(self.config.max_steps, task.max_steps)
            )
            self._env = self.env_factory(
                task, self.config.image_size, spec.seed, self.config.settle_steps, max_steps
            )
            self._env_task = wanted
        # the env reseeds itself from this attribute at every reset
        self._env.seed = spec.seed
        return self._env

    def close_env(self) -> None:
        if self._env is not None:
            try:
                self._env.close()
            finally:
                self._env, self._env_task = None, None

    def close(self) -> None:
        self.close_env()
        for name in ("_policy", "_gateway", "_embedding"):
            client = getattr(self, name)
            if client is not None:
                try:
                    client.close()
                except Exception:  # closing a dead channel can raise; nothing left to do with it
                    logger.debug("closing %s failed", name, exc_info=True)
                setattr(self, name, None)

    # ----------------------------------------------------------------------------------------------------------

    def run(self, spec: EpisodeSpec) -> EpisodeRecord:
        """One episode; never raises for policy / gateway / env failures (the record says errored)."""
        try:
            env = self.env_for(spec)
            obs = env.reset(spec.init_index)
        except Exception as exc:  # a broken env must not stop the run; it is reported like any failure
            logger.warning("%s: env failed: %s", spec.key, exc)
            self.close_env()
            return record_for(
                spec, status=STATUS_ERRORED, error=_describe(exc), error_stage="env", finished_at=time.time()
            )
        embeddings: dict[str, np.ndarray] = {}
        if self.config.collect:
            try:
                z_vis, z_text = self.embedding.embed([observation_for_wire(obs)])
                embeddings = {
                    "z_vis": np.asarray(z_vis, np.float32),
                    "z_text": np.asarray(z_text, np.float32),
                }
            except Exception as exc:  # the rollout is worthless for D without its embeddings
                return record_for(
                    spec,
                    status=STATUS_ERRORED,
                    error=_describe(exc),
                    error_stage="embedding",
                    max_steps=env.max_steps,
                    instruction=env.instruction,
                    finished_at=time.time(),
                )
        self._video = self._video_for(spec)
        if self._video is not None:
            self._video.label = spec.mode
            self._video.add(obs)
        try:
            if spec.mode == "baseline":
                record = self._run_baseline(spec, env, obs)
            else:
                record = self._run_routed(spec, env, obs, embeddings)
        finally:
            video, self._video = self._video, None
            if video is not None:
                video.close()
        if video is not None and video.frames:
            record.video_file = str(video.path)
            if record.inference_s is not None:  # encoding is not inference
                record.inference_s = max(record.inference_s - video.seconds, 0.0)
        record.finished_at = time.time()
        record.worker_pid = os.getpid()
        if self.config.collect and embeddings and not record.errored:
            record.embedding_file = self._save_embeddings(record, embeddings)
            record.backbone_id = str(self._embedding_backbone().get("backbone_id", ""))
        return record

    def _embedding_backbone(self) -> dict[str, Any]:
        """The Embedding service's BackboneInfo, asked once per worker; {} when it cannot tell."""
        if self._embedding_info is None:
            try:
                self._embedding_info = dict(self.embedding.backbone_info())
            except Exception as exc:  # only metadata: the dataset is still valid without it
                logger.warning(
                    "Embedding.GetBackboneInfo failed (%s); backbone_id left empty", _describe(exc)
                )
                self._embedding_info = {}
        return self._embedding_info

    def _video_for(self, spec: EpisodeSpec) -> Any:
        if not self.config.video_dir or spec.seed != 0 or spec.init_index != 0:
            return None
        from clients.sim.video import EpisodeVideo

        name = f"{spec.suite}_{spec.variant}_task{spec.task_id}_init{spec.init_index}_seed{spec.seed}_{spec.mode}.mp4"
        return EpisodeVideo(Path(self.config.video_dir) / name)

    def _execute(self, env: Any, chunk: np.ndarray, record: EpisodeRecord) -> tuple[dict[str, Any], bool]:
        """Steps the env through (part of) a chunk; returns the last observation and whether the episode ended."""
        n = (
            len(chunk)
            if self.config.actions_per_chunk is None
            else min(len(chunk), self.config.actions_per_chunk)
        )
        obs: dict[str, Any] = {}
        for i, action in enumerate(chunk[:n]):
            # The cameras render only for the frame the next request carries (the last action of the chunk,
            # unless the step limit ends the episode there) and for videos; the services see the same frames.
            render = (
                self.config.render_every_step
                or self._video is not None
                or (i == n - 1 and record.steps + 1 < env.max_steps)
            )
            obs, success, done = env.step(action, render=render)
            record.steps += 1
            if self._video is not None:
                self._video.add(obs)
            if done:
                record.success = bool(success)
                return obs, True
        return obs, False

    def _run_baseline(self, spec: EpisodeSpec, env: Any, obs: dict[str, Any]) -> EpisodeRecord:
        record = record_for(spec, max_steps=env.max_steps, instruction=env.instruction, episode_id=spec.key)
        t0 = time.perf_counter()
        stage = "policy"
        try:
            self.policy.reset(spec.key)
            record.policy_s += time.perf_counter() - t0
            while True:
                stage = "policy"
                t_call = time.perf_counter()
                raw = self.policy.predict_chunk(spec.key, observation_for_wire(obs))
                record.policy_s += time.perf_counter() - t_call
                stage = "chunk"
                chunk = check_chunk(raw, "PredictChunk.actions")
                record.n_chunks += 1
                if record.ttfa_s is None:
                    record.ttfa_s = time.perf_counter() - t0
                stage = "env"
                obs, ended = self._execute(env, chunk, record)
                if ended:
                    break
        except Exception as exc:
            return self._errored(record, stage, exc, t0)
        record.inference_s = time.perf_counter() - t0
        return record

    def _run_routed(
        self, spec: EpisodeSpec, env: Any, obs: dict[str, Any], embeddings: dict[str, np.ndarray]
    ) -> EpisodeRecord:
        record = record_for(spec, max_steps=env.max_steps, instruction=env.instruction)
        tags = {
            "suite": spec.suite,
            "variant": spec.variant,
            "task_id": str(spec.task_id),
            "init_index": str(spec.init_index),
            "seed": str(spec.seed),
            "sim_key": spec.key,
        }
        t0 = time.perf_counter()
        stage = "gateway"
        try:
            start = self.gateway.start_episode(observation_for_wire(obs), tags=tags)
            record.policy_s += time.perf_counter() - t0
            record.episode_id = start.episode_id
            record.decision = str(start.decision).lower()
            record.initial_decision = str(start.initial_decision).lower()
            record.reason = str(getattr(start, "reason", "") or "")
            record.bundle_id = str(getattr(start, "bundle_id", "") or "")
            record.gateway_timings = {k: float(v) for k, v in (getattr(start, "timings", None) or {}).items()}
            think = getattr(start, "think", None) or {}
            record.think_ran = bool(think.get("ran", False))
            record.think_parsed = bool(think["parsed"]) if record.think_ran and "parsed" in think else None
            z_think = think.get("z_text_think") if record.think_ran else None
            if embeddings and z_think is not None and np.asarray(z_think).size:
                embeddings["z_text_think"] = np.asarray(z_think, np.float32).reshape(1, -1)
            if record.decision not in ("act", "abstain"):
                raise ChunkError(
                    f"StartEpisode.decision: expected 'act' or 'abstain', got {record.decision!r}"
                )
            if self._video is not None:
                label = "think -> " if record.initial_decision == "think" else ""
                self._video.label = f"routed: {label}{record.decision}"
            if record.decision == "abstain":
                if self._video is not None:
                    self._video.add(obs, repeat=20)  # the scene it refused, for one second
                # Never Act without evidence: the episode ends here, and the whole step budget is saved.
                record.saved_steps = env.max_steps
                record.inference_s = time.perf_counter() - t0
                self._end(record, success=False)
                return record
            stage = "chunk"
            chunk = check_chunk(start.first_chunk, "StartEpisode.first_chunk")
            record.n_chunks = 1
            record.ttfa_s = time.perf_counter() - t0
            while True:
                stage = "env"
                obs, ended = self._execute(env, chunk, record)
                if ended:
                    break
                stage = "gateway"
                t_call = time.perf_counter()
                raw = self.gateway.step(record.episode_id, observation_for_wire(obs))
                record.policy_s += time.perf_counter() - t_call
                stage = "chunk"
                chunk = check_chunk(raw, "Step.actions")
                record.n_chunks += 1
        except Exception as exc:
            errored = self._errored(record, stage, exc, t0)
            if record.episode_id:
                self._end(errored, success=False)
            return errored
        record.inference_s = time.perf_counter() - t0
        stage = "gateway"
        self._end(record, success=record.success)
        return record

    def _end(self, record: EpisodeRecord, success: bool) -> None:
        """EndEpisode is bookkeeping: its failure is logged, it does not change the episode's outcome."""
        try:
            self.gateway.end_episode(record.episode_id, success=success)
        except Exception as exc:
            logger.warning("%s: EndEpisode failed: %s", record.key, _describe(exc))

    def _errored(self, record: EpisodeRecord, stage: str, exc: BaseException, t0: float) -> EpisodeRecord:
        logger.warning("%s: errored in %s: %s", record.key, stage, _describe(exc))
        if stage == "env":
            logger.debug("env failure", exc_info=True)
            self.close_env()
        record.status = STATUS_ERRORED
        record.success = False  # never a success, whatever the env said last
        record.error = _describe(exc)
        record.error_stage = stage
        record.inference_s = time.perf_counter() - t0
        return record

    def _save_embeddings(self, record: EpisodeRecord, embeddings: dict[str, np.ndarray]) -> str:
        out_dir = self.config.embedding_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        name = hashlib.sha1(record.key.encode()).hexdigest()[:16] + ".npz"
        tmp = out_dir / (name + ".tmp.npz")
        np.savez(tmp, **embeddings)  # type: ignore[arg-type]
        os.replace(tmp, out_dir / name)
        return str(Path("embeddings") / name)


def _default_env_factory(task: Any, image_size: int, seed: int, settle_steps: int, max_steps: int) -> Any:
    from clients.sim.libero_env import LiberoEpisodeEnv

    return LiberoEpisodeEnv(
        task, render=True, image_size=image_size, seed=seed, settle_steps=settle_steps, max_steps=max_steps
    )


def _describe(exc: BaseException) -> str:
    """grpc.RpcError as 'CODE: details'; anything else as 'Type: message'."""
    code = getattr(exc, "code", None)
    details = getattr(exc, "details", None)
    if callable(code) and callable(details):
        try:
            return f"{code().name}: {details()}"
        except Exception:  # not a real RpcError after all
            pass
    return f"{type(exc).__name__}: {exc}"


# --------------------------------------------------------------------------------------------------------------
# Worker processes (spawn). Only JSON-able plain data crosses the process boundary.

_WORKER: EpisodeWorker | None = None


def _worker_init(config_json: str, env_factory: Callable[..., Any] | None) -> None:
    global _WORKER
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.basicConfig(level=logging.WARNING)
    data = json.loads(config_json)
    data["progress"] = False
    _WORKER = EpisodeWorker(RunConfig(**data), env_factory=env_factory)


def _worker_run(spec_json: str) -> str:
    assert _WORKER is not None, "worker not initialised"
    spec = EpisodeSpec(**json.loads(spec_json))
    try:
        return _WORKER.run(spec).to_json()
    except Exception as exc:  # a bug in the runner itself: still one errored record, the run goes on
        logger.error("%s: runner failure\n%s", spec.key, traceback.format_exc())
        return record_for(
            spec, status=STATUS_ERRORED, error=_describe(exc), error_stage="runner", finished_at=time.time()
        ).to_json()


def _spec_json(spec: EpisodeSpec) -> str:
    return json.dumps(asdict(spec))


def _results(
    config: RunConfig, todo: list[EpisodeSpec], env_factory: Callable[..., Any] | None
) -> Iterator[EpisodeRecord]:
    if config.workers == 0:
        worker = EpisodeWorker(config, env_factory=env_factory)
        try:
            for spec in todo:
                yield worker.run(spec)
        finally:
            worker.close()
        return
    ctx = multiprocessing.get_context("spawn")
    n = min(config.workers, len(todo))
    with ctx.Pool(n, initializer=_worker_init, initargs=(json.dumps(config.to_dict()), env_factory)) as pool:
        # Contiguous blocks keep one task on one worker, so each env is built once per block.
        for line in pool.imap(_worker_run, [_spec_json(s) for s in _interleave_blocks(todo, n)], chunksize=1):
            yield EpisodeRecord.from_dict(json.loads(line))


def _interleave_blocks(todo: list[EpisodeSpec], n: int) -> list[EpisodeSpec]:
    """Orders episodes so that, dealt round-robin to n workers, consecutive episodes of a worker share a task."""
    if n <= 1:
        return list(todo)
    size = -(-len(todo) // n)
    blocks = [todo[i * size : (i + 1) * size] for i in range(n)]
    out: list[EpisodeSpec] = []
    for i in range(size):
        out.extend(b[i] for b in blocks if i < len(b))
    return out


@dataclass
class RunSummary:
    records: list[EpisodeRecord]
    ran: int
    cached: int
    errored: int
    wall_s: float


def preflight(
    config: RunConfig, cameras: Sequence[str] = ("image", "wrist_image"), check_image_size: bool = True
) -> dict[str, Any]:
    """What the services expect (BackboneInfo of the gateway for routed runs, of the policy for baseline ones),
    checked against the run: image size, cameras, state and action sizes. RunnerError names the mismatch.

    A service that cannot answer (down, or without GetBackboneInfo) is only logged: its episodes will be
    marked errored and the run goes on.
    """
    from att_wire.client import GatewayClient, PolicyClient

    infos: dict[str, Any] = {}
    for mode, target, cls in (
        ("routed", config.gateway, GatewayClient),
        ("baseline", config.policy, PolicyClient),
    ):
        if mode not in config.modes:
            continue
        client = cls(target, timeout_s=min(config.timeout_s, 10.0))
        try:
            info = client.backbone_info()
        except Exception as exc:
            logger.warning("%s at %s: GetBackboneInfo failed (%s); not checked", mode, target, _describe(exc))
            continue
        finally:
            client.close()
        infos[mode] = info
        h, w = int(info.get("image_height", 0)), int(info.get("image_width", 0))
        if check_image_size and (h or w) and (h, w) != (config.image_size, config.image_size):
            raise RunnerError(
                f"image_size: the {mode} service at {target} expects {h}x{w} camera frames, the run renders "
                f"{config.image_size}x{config.image_size}"
            )
        want = tuple(info.get("cameras", ()) or ())
        if want and set(want) != set(cameras):
            raise RunnerError(
                f"cameras: the {mode} service expects {sorted(want)}, LIBERO gives {sorted(cameras)}"
            )
        for key, ours in (("state_dim", 8), ("action_dim", ACTION_DIM)):
            theirs = int(info.get(key, 0) or 0)
            if theirs and theirs != ours:
                raise RunnerError(f"{key}: the {mode} service expects {theirs}, LIBERO has {ours}")
    return infos


def run_episodes(
    config: RunConfig,
    specs: Iterable[EpisodeSpec] | None = None,
    env_factory: Callable[..., Any] | None = None,
) -> RunSummary:
    """Runs every planned episode that the cache does not hold yet; returns all records of the plan."""
    plan = list(specs) if specs is not None else plan_episodes(config)
    cache = read_cache(config.cache_path)
    todo = [s for s in plan if s.key not in cache or (config.retry_errored and cache[s.key].errored)]
    cached = len(plan) - len(todo)
    logger.info("%d episodes planned, %d in the cache, %d to run", len(plan), cached, len(todo))
    t0 = time.perf_counter()
    ran = errored = 0
    bar = None
    if config.progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="episodes", unit="ep", dynamic_ncols=True)
    try:
        for record in _results(config, todo, env_factory):
            append_cache(config.cache_path, record)
            cache[record.key] = record
            ran += 1
            errored += int(record.errored)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(ok=ran - errored, errored=errored, refresh=False)
    finally:
        if bar is not None:
            bar.close()
    return RunSummary(
        records=[cache[s.key] for s in plan if s.key in cache],
        ran=ran,
        cached=cached,
        errored=errored,
        wall_s=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------------------------------------------
# Rollout collection -> the detector's dataset file


@dataclass
class CollectionSummary:
    path: Path | None
    rows: int
    skipped_errored: int
    skipped_abstained: int
    skipped_missing: int


def write_collection(
    records: Iterable[EpisodeRecord],
    cache_path: str | Path,
    out_path: str | Path,
    *,
    include_abstained: bool = False,
    meta: dict[str, Any] | None = None,
) -> CollectionSummary:
    """The detector's dataset D from the episodes' stored embeddings (``detector.save_dataset``).

    One row per executed rollout with its real outcome. Abstained routed episodes never ran, so their outcome
    is unknown: they are left out unless ``include_abstained`` (then as failures). Errored episodes are left out.
    """
    from detector.dataset import save_dataset

    base = Path(cache_path).parent
    rows: dict[str, list[Any]] = {
        k: [] for k in ("z_vis", "z_text", "z_text_think", "outcome", "episode_id", "suite", "variant")
    }
    skipped = {"errored": 0, "abstained": 0, "missing": 0}
    any_think = False
    backbones: set[str] = set()
    for rec in records:
        if rec.errored:
            skipped["errored"] += 1
            continue
        if rec.decision == "abstain" and not include_abstained:
            skipped["abstained"] += 1
            continue
        if not rec.embedding_file or not (base / rec.embedding_file).is_file():
            skipped["missing"] += 1
            continue
        with np.load(base / rec.embedding_file, allow_pickle=False) as npz:
            z_vis = np.asarray(npz["z_vis"], np.float32).reshape(-1)
            z_text = np.asarray(npz["z_text"], np.float32).reshape(-1)
            z_think = (
                np.asarray(npz["z_text_think"], np.float32).reshape(-1) if "z_text_think" in npz else None
            )
        any_think |= z_think is not None
        backbones.add(rec.backbone_id)
        rows["z_vis"].append(z_vis)
        rows["z_text"].append(z_text)
        rows["z_text_think"].append(z_think)
        rows["outcome"].append(1 if rec.success else 0)
        rows["episode_id"].append(rec.key)
        rows["suite"].append(rec.suite)
        rows["variant"].append(rec.variant)
    n = len(rows["outcome"])
    summary = CollectionSummary(None, n, skipped["errored"], skipped["abstained"], skipped["missing"])
    if n == 0:
        logger.warning("no rollout with embeddings to collect; %s not written", out_path)
        return summary
    dt = rows["z_text"][0].shape[0]
    think = None
    if any_think:
        think = np.full((n, dt), np.nan, dtype=np.float32)
        for i, z in enumerate(rows["z_text_think"]):
            if z is not None:
                think[i] = z
    if len(backbones - {""}) > 1:
        raise RunnerError(
            f"backbone_id: the episodes were embedded by different backbones {sorted(backbones)}"
        )
    backbone = next(iter(backbones - {""}), "")
    full_meta = {
        "created_by": "clients.sim",
        "backbone_id": backbone,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "embedding_source": "Embedding.Embed on the first observation",
        **(meta or {}),
    }
    summary.path = save_dataset(
        out_path,
        z_vis=np.stack(rows["z_vis"]).astype(np.float32),
        z_text=np.stack(rows["z_text"]).astype(np.float32),
        z_text_think=think,
        outcome=np.asarray(rows["outcome"], dtype=np.int8),
        episode_id=np.asarray(rows["episode_id"], dtype=np.str_),
        suite=np.asarray(rows["suite"], dtype=np.str_),
        variant=np.asarray(rows["variant"], dtype=np.str_),
        meta=full_meta,
    )
    return summary
