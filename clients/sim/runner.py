"""The entry point of a run: :func:`run_episodes` runs the planned episodes that the cache does not hold yet
(in the worker processes of :mod:`clients.sim.pool`), appends every finished episode as one JSON line to the
cache, and skips the episodes already there, so an interrupted run continues where it stopped."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from clients.sim.planning import RunConfig, plan_episodes
from clients.sim.pool import episode_results
from clients.sim.records import EpisodeRecord, EpisodeSpec, append_cache, read_cache

logger = logging.getLogger(__name__)


@dataclass
class RunSummary:
    records: list[EpisodeRecord]
    ran: int
    cached: int
    errored: int
    wall_s: float


def _rerun(config: RunConfig, cached: EpisodeRecord) -> bool:
    """An errored episode with --retry-errored; a collected one that lacks the Think that --think-offline asks;
    one whose frames travelled in another encoding than --image-encoding says (the detector saw other pixels; a
    record from before encodings were recorded, which sent raw frames, is kept)."""
    if cached.errored:
        return config.retry_errored
    if cached.frame_encoding and cached.frame_encoding != config.frames.label():
        return True
    return config.think_offline and not cached.think_offline


def run_episodes(
    config: RunConfig,
    specs: Iterable[EpisodeSpec] | None = None,
    env_factory: Callable[..., Any] | None = None,
) -> RunSummary:
    """Runs every planned episode that the cache does not hold yet; returns all records of the plan."""
    plan = list(specs) if specs is not None else plan_episodes(config)
    cache = read_cache(config.cache_path)
    todo = [s for s in plan if s.key not in cache or _rerun(config, cache[s.key])]
    cached = len(plan) - len(todo)
    logger.info("%d episodes planned, %d in the cache, %d to run", len(plan), cached, len(todo))
    t0 = time.perf_counter()
    ran = errored = 0
    bar = None
    if config.progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="episodes", unit="ep", dynamic_ncols=True)
    try:
        for record in episode_results(config, todo, env_factory):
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
