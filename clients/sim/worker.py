"""One episode at a time in one LIBERO env: :class:`EpisodeWorker` runs an :class:`EpisodeSpec` against the
policy service (``baseline``) or through the gateway (``routed``) and returns its :class:`EpisodeRecord`.

A policy or gateway call that fails (gRPC error, timeout, malformed chunk) marks the episode ``errored``,
never successful, and the run goes on with the next episode.

Rendering: the cameras render only for the observations a service gets (the first frame, and the frame after
the last executed action of each chunk that is followed by another request) and for videos; the other env steps
skip the renderer (~8 ms instead of ~130 ms per step at 64 px on this CPU) and the frames sent are the ones a
fully rendered run would send (``clients.sim.libero_env``, tests/test_sim_render.py).

Rollout collection: with ``collect`` set, every finished episode also stores its first-timestep embeddings
(z_vis, z_text from the Embedding service on the first observation, and z_text_think from the gateway's Think
trace where Think ran, or with ``think_offline`` from Embedding.Think on that first frame where its answer parsed)
in a small ``.npz`` next to the cache, for :func:`clients.sim.collection.write_collection`.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from att_wire.client import MonitorStopped
from att_wire.frames import size_label
from clients.pipelining import ChunkPipeline, seam_jerk
from clients.sim.collection import StepTrace
from clients.sim.libero_env import ACTION_DIM, LiberoEpisodeEnv, list_tasks, parse_perturbations
from clients.sim.planning import RunConfig
from clients.sim.records import (
    STATUS_ERRORED,
    EpisodeRecord,
    EpisodeSpec,
    RunnerError,
    describe_error,
    record_for,
)
from clients.sim.video import EpisodeVideo

logger = logging.getLogger(__name__)


def monitor_stopped(record: EpisodeRecord, stopped: MonitorStopped, max_steps: int) -> None:
    """The gateway's monitor ended the episode at a Step: not a success, and the steps left are saved."""
    record.monitor_stop_step = int(stopped.step_index)
    record.monitor_stop_env_step = record.steps
    record.monitor_reason = str(stopped.monitor.get("reason", ""))
    record.success = False
    record.saved_steps = max(max_steps - record.steps, 0)


class ChunkError(ValueError):
    """A policy / gateway answered with an action chunk the env cannot execute."""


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


class EpisodeWorker:
    """Runs episodes one after the other; owns one LIBERO env (rebuilt when the task changes) and its channels.

    ``env_factory(task, image_size, seed, settle_steps, max_steps)`` builds the env; the default builds
    :class:`clients.sim.libero_env.LiberoEpisodeEnv`; the worker calls ``env.reset(i)`` (rendered) and
    ``env.step(action, render=...)``, asking for camera frames only at chunk boundaries (and for videos).
    """

    def __init__(self, config: RunConfig, env_factory: Callable[..., Any] | None = None) -> None:
        self.config = config
        self.env_factory = env_factory or _default_env_factory
        self._env: Any = None
        self._trace: StepTrace | None = None  # collect: the running episode's per-step arrays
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

            self._policy = PolicyClient(
                self.config.policy,
                timeout_s=self.config.timeout_s,
                encoding=self.config.frames,
                **self.config.connection.security,
            )
        return self._policy

    @property
    def gateway(self) -> Any:
        if self._gateway is None:
            from att_wire.client import GatewayClient

            self._gateway = GatewayClient(
                self.config.gateway,
                timeout_s=self.config.timeout_s,
                encoding=self.config.frames,
                **self.config.connection.security,
            )
        return self._gateway

    @property
    def embedding(self) -> Any:
        if self._embedding is None:
            from att_wire.client import EmbeddingClient

            # the gateway's frames: what is collected for calibration is what a serving gateway forwards
            self._embedding = EmbeddingClient(
                self.config.embedding,
                timeout_s=self.config.timeout_s,
                encoding=self.config.frames,
                **self.config.connection.security,
            )
        return self._embedding

    def _task(self, suite: str, variant: str, task_id: int) -> Any:
        if (suite, variant) not in self._tasks:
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
            if self.config.perturb:
                self._env.set_perturbations(parse_perturbations(self.config.perturb))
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
                spec,
                status=STATUS_ERRORED,
                error=describe_error(exc),
                error_stage="env",
                finished_at=time.time(),
            )
        embeddings: dict[str, np.ndarray] = {}
        frame_sizes: dict[str, str] = {}
        if self.config.collect:
            try:
                first = observation_for_wire(obs)
                z_vis, z_text = self.embedding.embed([first])
                frame_sizes = {
                    camera: size_label(size)
                    for camera, size in self.embedding.frames.sizes(first["images"]).items()
                }
                embeddings = {
                    "z_vis": np.asarray(z_vis, np.float32),
                    "z_text": np.asarray(z_text, np.float32),
                }
            except Exception as exc:  # the rollout is worthless for D without its embeddings
                return record_for(
                    spec,
                    status=STATUS_ERRORED,
                    error=describe_error(exc),
                    error_stage="embedding",
                    max_steps=env.max_steps,
                    instruction=env.instruction,
                    finished_at=time.time(),
                )
        self._trace = StepTrace(embeddings["z_vis"]) if embeddings else None
        think_offline: dict[str, Any] = {}
        if self.config.think_offline and embeddings:
            try:
                think_offline = self._think_offline(obs, embeddings)
            except Exception as exc:  # asked for and not got: errored, so that --retry-errored runs it again
                return record_for(
                    spec,
                    status=STATUS_ERRORED,
                    error=describe_error(exc),
                    error_stage="think",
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
        record.think_offline = think_offline
        trace, self._trace = self._trace, None
        if (
            trace is not None and record.inference_s is not None
        ):  # its Embed calls are collection, not inference
            record.inference_s = max(record.inference_s - trace.seconds, 0.0)
        if trace is not None:
            embeddings.update(trace.arrays())
        if self.config.collect and embeddings and not record.errored:
            record.embedding_file = self._save_embeddings(record, embeddings)
            record.backbone_id = str(self._embedding_backbone().get("backbone_id", ""))
            record.frame_encoding = self.config.frames.label()
            record.frame_sizes = frame_sizes
        return record

    def _think_offline(self, obs: dict[str, Any], embeddings: dict[str, np.ndarray]) -> dict[str, Any]:
        """Think on the first frame before the episode runs (not counted in its T_inf); the enriched
        instruction's embedding becomes z_text_think when the generation parsed (paper Sec. III-D: the fused
        reference set holds the CoT-augmented embeddings)."""
        t0 = time.perf_counter()
        result = self.embedding.think(observation_for_wire(obs))
        seconds = time.perf_counter() - t0
        z_think = result.get("z_text")
        parsed = bool(result.get("parsed")) and z_think is not None and np.asarray(z_think).size > 0
        if parsed:
            embeddings["z_text_think"] = np.asarray(z_think, np.float32).reshape(1, -1)
        return {"parsed": parsed, "parse_error": str(result.get("parse_error", "")), "seconds": seconds}

    def _embedding_backbone(self) -> dict[str, Any]:
        """The Embedding service's BackboneInfo, asked once per worker; {} when it cannot tell."""
        if self._embedding_info is None:
            try:
                self._embedding_info = dict(self.embedding.backbone_info())
            except Exception as exc:  # only metadata: the dataset is still valid without it
                logger.warning(
                    "Embedding.GetBackboneInfo failed (%s); backbone_id left empty", describe_error(exc)
                )
                self._embedding_info = {}
        return self._embedding_info

    def _video_for(self, spec: EpisodeSpec) -> Any:
        if not self.config.video_dir or spec.seed != 0 or spec.init_index != 0:
            return None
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
        previous: np.ndarray | None = None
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
                if previous is not None:
                    stage = "embedding"
                    self._trace_boundary(obs, record.steps, previous, chunk)
                previous = chunk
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
            if not self.config.sync or self.config.control_fps:
                stage = "gateway"  # where a pipelined loop's failure comes from, unless the env raises
                self._run_pipelined(env, obs, chunk, record)
            while not record.pipeline:
                stage = "env"
                obs, ended = self._execute(env, chunk, record)
                if ended:
                    break
                stage = "gateway"
                t_call = time.perf_counter()
                try:
                    raw = self.gateway.step(record.episode_id, observation_for_wire(obs))
                except MonitorStopped as stopped:
                    record.policy_s += time.perf_counter() - t_call
                    monitor_stopped(record, stopped, env.max_steps)
                    break
                record.policy_s += time.perf_counter() - t_call
                stage = "chunk"
                previous, chunk = chunk, check_chunk(raw, "Step.actions")
                record.n_chunks += 1
                stage = "embedding"
                self._trace_boundary(obs, record.steps, previous, chunk)
        except Exception as exc:
            errored = self._errored(record, stage, exc, t0)
            if record.episode_id:
                self._end(errored, success=False)
            return errored
        record.inference_s = time.perf_counter() - t0
        stage = "gateway"
        self._end(record, success=record.success)
        return record

    def _run_pipelined(
        self, env: Any, obs: dict[str, Any], first_chunk: np.ndarray, record: EpisodeRecord
    ) -> None:
        """The routed loop with the next chunk asked in the background (clients.pipelining); with control_fps
        paced like a robot, holding (the env not stepped) on ticks with no action ready. Raises the failure of a
        Step (the episode errors, as in the synchronous loop)."""
        config = self.config
        latest = {"obs": obs}

        def request(observation: dict[str, Any], timestep: int) -> tuple[np.ndarray, int]:
            t_call = time.perf_counter()
            rtc = {"rtc": True, "inference_delay_steps": pipe.inference_delay_steps} if config.rtc else {}
            timed = self.gateway.step_at(record.episode_id, observation, timestep, **rtc)
            record.policy_s += time.perf_counter() - t_call
            return check_chunk(timed.actions, "Step.actions"), timed.from_timestep

        pipe = ChunkPipeline(
            request,
            chunk_threshold=config.chunk_threshold,
            aggregate=config.aggregate,
            sync=config.sync,
        )
        pipe.begin(first_chunk)
        period = 1.0 / config.control_fps if config.control_fps else 0.0
        executed: list[np.ndarray] = []
        started = next_tick = time.perf_counter()
        try:
            while True:
                # A frame not rendered (a chunk that arrived left the queue low meanwhile) is asked with next tick.
                try:
                    action = pipe.tick(
                        lambda: observation_for_wire(latest["obs"]) if latest["obs"].get("images") else None
                    )
                except MonitorStopped as stopped:
                    monitor_stopped(record, stopped, env.max_steps)
                    break
                if action is None:
                    if not period:
                        pipe.wait(config.timeout_s)  # unpaced: nothing to hold against, wait for the chunk
                else:
                    # The cameras render only for the frame the next tick sends (~130 ms a rendered step here).
                    render = config.render_every_step or self._video is not None or pipe.wants_chunk()
                    latest["obs"], success, done = env.step(action, render=render)
                    executed.append(action)
                    record.steps += 1
                    if self._video is not None:
                        self._video.add(latest["obs"])
                    if done:
                        record.success = bool(success)
                        break
                if period:
                    next_tick += period
                    delay = next_tick - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    elif -delay > period:  # far behind (a blocking Step): restart the schedule, never rush
                        next_tick = time.perf_counter()
        finally:
            pipe.close(config.timeout_s)
            stats = pipe.stats
            record.n_chunks = 1 + len(stats.seams)
            record.pipeline = {
                "sync": config.sync,
                "aggregate": config.aggregate,
                "rtc": config.rtc,
                "chunk_threshold": config.chunk_threshold,
                "control_fps": config.control_fps,
                "wall_s": time.perf_counter() - started,
                "ticks": stats.ticks,
                "ticks_without_action": stats.ticks_without_action,
                "stale_actions_dropped": stats.stale_actions_dropped,
                "queue_at_request": stats.queue_at_request,
                "chunk_ages_s": stats.chunk_ages_s,
                "seams": stats.seams,
                "seam_gaps": stats.seam_gaps,
                "seam_jerk": seam_jerk(np.asarray(executed), stats.seams) if executed else float("nan"),
            }

    def _end(self, record: EpisodeRecord, success: bool) -> None:
        """EndEpisode is bookkeeping: its failure is logged, it does not change the episode's outcome."""
        try:
            self.gateway.end_episode(record.episode_id, success=success)
        except Exception as exc:
            logger.warning("%s: EndEpisode failed: %s", record.key, describe_error(exc))

    def _errored(self, record: EpisodeRecord, stage: str, exc: BaseException, t0: float) -> EpisodeRecord:
        logger.warning("%s: errored in %s: %s", record.key, stage, describe_error(exc))
        if stage == "env":
            logger.debug("env failure", exc_info=True)
            self.close_env()
        record.status = STATUS_ERRORED
        record.success = False  # never a success, whatever the env said last
        record.error = describe_error(exc)
        record.error_stage = stage
        record.inference_s = time.perf_counter() - t0
        return record

    def _trace_boundary(self, obs: dict[str, Any], t: int, previous: np.ndarray, chunk: np.ndarray) -> None:
        """collect: the per-step arrays at a chunk boundary (the frame the new chunk was asked for)."""
        if self._trace is None:
            return
        t0 = time.perf_counter()
        z_vis, _ = self.embedding.embed([observation_for_wire(obs)])
        executed = (
            len(previous)
            if self.config.actions_per_chunk is None
            else min(len(previous), self.config.actions_per_chunk)
        )
        self._trace.add(z_vis, t, previous, executed, chunk)
        self._trace.seconds += time.perf_counter() - t0

    def _save_embeddings(self, record: EpisodeRecord, embeddings: dict[str, np.ndarray]) -> str:
        out_dir = self.config.embedding_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        name = hashlib.sha1(record.key.encode(), usedforsecurity=False).hexdigest()[:16] + ".npz"
        tmp = out_dir / (name + ".tmp.npz")
        np.savez(tmp, **embeddings)  # type: ignore[arg-type]
        os.replace(tmp, out_dir / name)
        return str(Path("embeddings") / name)


def _default_env_factory(task: Any, image_size: int, seed: int, settle_steps: int, max_steps: int) -> Any:
    return LiberoEpisodeEnv(
        task, render=True, image_size=image_size, seed=seed, settle_steps=settle_steps, max_steps=max_steps
    )
