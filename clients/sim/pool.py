"""The episodes of a run in parallel environment processes (spawn; each process owns one
:class:`clients.sim.worker.EpisodeWorker`: its LIBERO env and its own gRPC channels), or in this process with
``workers=0``. Only JSON-able plain data crosses the process boundary."""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict
from typing import Any

from clients.sim.planning import RunConfig
from clients.sim.records import STATUS_ERRORED, EpisodeRecord, EpisodeSpec, describe_error, record_for
from clients.sim.worker import EpisodeWorker

logger = logging.getLogger(__name__)

_WORKER: EpisodeWorker | None = None


def _worker_init(config_json: str, env_factory: Callable[..., Any] | None, token: str | None) -> None:
    """``token`` travels apart from the configuration (which leaves it out), through the pool's pipe."""
    global _WORKER
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.basicConfig(level=logging.WARNING)
    data = json.loads(config_json)
    data["progress"] = False
    data["token"] = token
    _WORKER = EpisodeWorker(RunConfig(**data), env_factory=env_factory)


def _worker_run(spec_json: str) -> str:
    assert _WORKER is not None, "worker not initialised"  # noqa: S101  set by the pool initialiser
    spec = EpisodeSpec(**json.loads(spec_json))
    try:
        return _WORKER.run(spec).to_json()
    except Exception as exc:  # a bug in the runner itself: still one errored record, the run goes on
        logger.error("%s: runner failure\n%s", spec.key, traceback.format_exc())
        return record_for(
            spec,
            status=STATUS_ERRORED,
            error=describe_error(exc),
            error_stage="runner",
            finished_at=time.time(),
        ).to_json()


def _spec_json(spec: EpisodeSpec) -> str:
    return json.dumps(asdict(spec))


def episode_results(
    config: RunConfig, todo: list[EpisodeSpec], env_factory: Callable[..., Any] | None
) -> Iterator[EpisodeRecord]:
    """The record of each episode of ``todo``: in this process when ``config.workers`` is 0, else in that many
    spawned processes (at most one per episode)."""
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
    with ctx.Pool(
        n, initializer=_worker_init, initargs=(json.dumps(config.to_dict()), env_factory, config.token)
    ) as pool:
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
