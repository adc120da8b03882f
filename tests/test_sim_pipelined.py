"""A pipelined LIBERO episode through the real gateway, router and scoring services: the next chunk
is asked in the background at the chunk threshold, with the observation's timestep; the small CI setting of
tests/test_sim_stack.py (64 px, synthetic embedding and policy peers with 4-action chunks)."""

from __future__ import annotations

import os
from pathlib import Path

import grpc
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from test_sim_stack import SharedEnv, stack  # noqa: E402, F401  (stack is a fixture)

from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig  # noqa: E402
from clients.sim.records import EpisodeSpec, RunnerError  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402

STEPS = 12


@pytest.fixture(scope="module")
def env():
    shared = SharedEnv(
        LiberoEpisodeEnv(list_tasks("libero_object")[0], image_size=64, settle_steps=2, max_steps=STEPS)
    )
    yield shared
    shared.env.close()


def _config(stack, tmp_path: Path, **changes) -> RunConfig:  # noqa: F811
    return RunConfig(
        suites="libero_object",
        tasks=(0,),
        modes="routed",
        workers=0,
        image_size=64,
        max_steps=STEPS,
        settle_steps=2,
        gateway=stack["gateway"],
        timeout_s=20.0,
        cache_path=str(tmp_path / "episodes.jsonl"),
        progress=False,
        **changes,
    )


def test_a_pipelined_episode_asks_ahead_and_runs_to_the_end(stack, env, tmp_path: Path) -> None:  # noqa: F811
    config = _config(stack, tmp_path, sync=False, chunk_threshold=0.5, aggregate="weighted")
    specs = [
        EpisodeSpec("libero_object", "base", 0, 0, 0, "routed"),
        EpisodeSpec("libero_object", "base", 0, 1, 0, "routed"),
    ]

    def kill_policy(init: int, step: int) -> None:  # the second episode's policy dies after 6 steps
        if init == 1 and step == 6:
            stack["policy"].controls.fail_code = grpc.StatusCode.UNAVAILABLE

    env.on_step = kill_policy
    try:
        summary = run_episodes(config, specs, env_factory=lambda task, *a: env)
    finally:
        env.on_step = None
        stack["policy"].controls.fail_code = None
    ok, dead = summary.records
    assert (ok.status, ok.decision, ok.steps) == ("ok", "act", STEPS), ok.error
    p = ok.pipeline
    assert not p["sync"] and p["aggregate"] == "weighted" and p["ticks"] >= STEPS
    # Asked whenever the 4-action queue fell to 2 or fewer, one chunk at a time; every chunk took effect at a
    # later timestep than the one before, and only executed timesteps' actions were dropped.
    assert p["queue_at_request"] and all(q <= 2 for q in p["queue_at_request"])
    assert p["seams"] == sorted(p["seams"]) and len(set(p["seams"])) == len(p["seams"])
    assert ok.n_chunks == 1 + len(p["seams"]) and len(p["chunk_ages_s"]) == len(p["seams"])
    assert all(age > 0 for age in p["chunk_ages_s"])
    # The failing Step errors the episode as in the synchronous loop; what ran before it stays counted.
    assert (dead.status, dead.error_stage, dead.success) == ("errored", "gateway", False)
    assert 6 <= dead.steps < STEPS and "UNAVAILABLE" in dead.error


def test_pipelining_options_are_checked(stack, tmp_path: Path) -> None:  # noqa: F811
    with pytest.raises(RunnerError, match="chunk_threshold: must be in"):
        _config(stack, tmp_path, sync=False, chunk_threshold=2.0)
    with pytest.raises(RunnerError, match="aggregate: must be one of"):
        _config(stack, tmp_path, sync=False, aggregate="median")
    with pytest.raises(RunnerError, match="control_fps: must be >= 0"):
        _config(stack, tmp_path, control_fps=-1.0)
    with pytest.raises(RunnerError, match="rtc: needs pipelining"):
        _config(stack, tmp_path, rtc=True)
    with pytest.raises(RunnerError, match="rtc: the new chunk already continues"):
        _config(stack, tmp_path, sync=False, rtc=True, aggregate="average")


def test_an_rtc_episode_sends_the_leftover_and_a_policy_without_rtc_refuses_it(
    stack,  # noqa: F811
    env,
    tmp_path: Path,
) -> None:
    """--pipelined --rtc end to end: the gateway forwards the committed leftover of each Step to the policy; the
    synthetic policy only records it (its chunks are constant), so what this shows is the wiring."""
    policy = stack["policy"].servicer
    config = _config(stack, tmp_path, sync=False, chunk_threshold=0.5, rtc=True)
    spec = [EpisodeSpec("libero_object", "base", 0, 0, 0, "routed")]
    seen = len(policy.rtc_requests)
    (ok,) = run_episodes(config, spec, env_factory=lambda task, *a: env).records
    assert (ok.status, ok.steps) == ("ok", STEPS) and ok.pipeline["rtc"], ok.error
    sent = policy.rtc_requests[seen + 1 :]  # after StartEpisode's chunk: the Steps'
    assert sent and all(
        prefix is not None and 1 <= len(prefix) <= 2 for prefix, _ in sent
    )  # asked at <= 2 left
    policy.rtc_supported = False
    try:
        (refused,) = run_episodes(
            _config(stack, tmp_path / "refused", sync=False, rtc=True), spec, env_factory=lambda task, *a: env
        ).records
    finally:
        policy.rtc_supported = True
    assert refused.status == "errored" and "rtc: the policy cannot" in refused.error
