"""LIBERO episodes through the real gateway, router and scoring services (loopback, port 0).

The embedding and policy peers are the project's synthetic ones (testing.synthetic: embeddings from a
table per instruction, zero-motion chunks), so that the real router, fed a real calibration bundle, makes a
chosen decision per task: Act on libero_object task 0, Abstain on task 1.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from sim_env_wrapper import WrappedEnv

from clients.sim.collection import write_collection  # noqa: E402
from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig, preflight  # noqa: E402
from clients.sim.records import EpisodeSpec, RunnerError  # noqa: E402
from clients.sim.report import build_report  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402
from detector.dataset import load_dataset  # noqa: E402
from services.common.config import cache_dir
from testing.synthetic import (  # noqa: E402
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
)
from tools import cli as att_cli  # noqa: E402

SIM_BACKBONE = SyntheticBackbone(image_shape=(64, 64), state_dim=8, action_dim=7, chunk_length=4)
CACHE = cache_dir()
MAX_STEPS = 5


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    from detector import CalibrationBundle

    bundle = cached_synthetic_bundle(CACHE, SIM_BACKBONE)
    found = embeddings_by_decision(CalibrationBundle.load(bundle), SIM_BACKBONE)
    assert 0 in found and 2 in found, "the synthetic bundle must yield an Act and an Abstain embedding"
    tasks = list_tasks("libero_object")
    backbone = dataclasses.replace(
        SIM_BACKBONE, embeddings={tasks[0].language: found[0], tasks[1].language: found[2]}
    )
    chain = start_chain(backbone, bundle, episode_store=tmp_path_factory.mktemp("store"))
    try:
        yield {
            "gateway": chain.target,
            "policy": chain.policy,
            "embedding": chain.embedding,
            "found": found,
        }
    finally:
        chain.stop()


class SharedEnv(WrappedEnv):
    """The real env of one task, kept across episodes (built once per module); ``on_step(init, step)`` hook."""

    def __init__(self, env: LiberoEpisodeEnv) -> None:
        super().__init__(env)
        self.init = -1
        self.on_step: Callable[[int, int], None] | None = None

    def reset(self, index: int) -> dict[str, Any]:
        self.init = index
        return self.env.reset(index)

    def step(self, action: np.ndarray, *, render: bool | None = None) -> tuple[dict[str, Any], bool, bool]:
        out = self.env.step(action, render=render)
        if self.on_step is not None:
            self.on_step(self.init, self.env.steps)
        return out

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def envs() -> Iterator[dict[int, SharedEnv]]:
    tasks = list_tasks("libero_object")
    shared = {
        t: SharedEnv(LiberoEpisodeEnv(tasks[t], image_size=64, settle_steps=2, max_steps=MAX_STEPS))
        for t in (0, 1)
    }
    yield shared
    for s in shared.values():
        s.env.close()


def test_routed_and_baseline_through_the_real_gateway(stack, envs, tmp_path: Path) -> None:
    config = RunConfig(
        suites="libero_object",
        variants="base",
        tasks=(0, 1),
        modes="baseline,routed",
        workers=0,
        image_size=64,
        max_steps=MAX_STEPS,
        settle_steps=2,
        gateway=stack["gateway"],
        policy=stack["policy"].target,
        embedding=stack["embedding"].target,
        timeout_s=20.0,
        cache_path=str(tmp_path / "episodes.jsonl"),
        collect=True,
        progress=False,
    )
    infos = preflight(config)
    assert infos["routed"]["image_height"] == 64 and infos["baseline"]["backbone_id"] == "synthetic:loopback"
    specs = [EpisodeSpec("libero_object", "base", t, 0, 0, m) for m in ("baseline", "routed") for t in (0, 1)]
    specs.append(EpisodeSpec("libero_object", "base", 0, 1, 0, "routed"))  # the policy dies after 2 steps

    def kill_policy(init: int, step: int) -> None:
        if init == 1 and step == 2:
            stack["policy"].controls.fail_code = grpc.StatusCode.UNAVAILABLE

    envs[0].on_step = kill_policy
    try:
        summary = run_episodes(config, specs, env_factory=lambda task, *a: envs[task.task_id])
    finally:
        envs[0].on_step = None
        stack["policy"].controls.fail_code = None
    recs = {r.key: r for r in summary.records}
    base0, base1 = recs["libero_object/base/0/0/0/baseline"], recs["libero_object/base/1/0/0/baseline"]
    assert (base0.status, base0.steps, base0.success, base0.n_chunks) == ("ok", MAX_STEPS, False, 2)
    assert (base1.status, base1.steps) == ("ok", MAX_STEPS)
    act, abstain = recs["libero_object/base/0/0/0/routed"], recs["libero_object/base/1/0/0/routed"]
    assert (act.status, act.decision, act.steps, act.n_chunks) == ("ok", "act", MAX_STEPS, 2)
    assert act.bundle_id and act.gateway_timings["total"] > 0 and act.ttfa_s is not None
    assert (abstain.status, abstain.decision, abstain.steps, abstain.saved_steps) == (
        "ok",
        "abstain",
        0,
        MAX_STEPS,
    )
    assert abstain.reason
    dead = recs["libero_object/base/0/1/0/routed"]
    assert (dead.status, dead.error_stage, dead.success, dead.decision) == (
        "errored",
        "gateway",
        False,
        "act",
    )
    assert dead.steps == 4  # the first chunk ran; the Step after it failed

    row = build_report(summary.records)[0]
    assert row.routed is not None and row.baseline is not None
    assert (row.routed.act, row.routed.abstain, row.routed.errored, row.routed.prevented_failures) == (
        1,
        1,
        1,
        1,
    )
    assert row.baseline.errored == 0 and row.routed.time_saved_s is not None

    # rollout collection: the first-observation embeddings from the Embedding service, real outcomes
    coll = write_collection(summary.records, config.cache_path, tmp_path / "D.npz")
    assert (coll.rows, coll.skipped_abstained, coll.skipped_errored) == (3, 1, 1)
    ds = load_dataset(tmp_path / "D.npz")
    assert ds.backbone_id == "synthetic:loopback" and ds.vision_dim == SIM_BACKBONE.vision_dim
    rows = {str(e): i for i, e in enumerate(ds.episode_id)}
    np.testing.assert_allclose(ds.z_vis[rows[act.key]], stack["found"][0][0], rtol=1e-6)
    np.testing.assert_allclose(ds.z_vis[rows[base1.key]], stack["found"][2][0], rtol=1e-6)
    assert ds.outcome.tolist() == [0, 0, 0]


def test_preflight_refuses_a_wrong_image_size(stack) -> None:
    config = RunConfig(modes="routed", gateway=stack["gateway"], image_size=128, progress=False)
    with pytest.raises(RunnerError, match="image_size: the routed service .* expects 64x64"):
        preflight(config)


def test_att_sim_command_baseline_then_routed_into_one_report(stack, tmp_path: Path, capsys) -> None:
    out = tmp_path / "report"
    common = [
        "sim",
        "--suites",
        "libero_object",
        "--variants",
        "base",
        "--tasks",
        "1",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--report",
        str(out),
        "--gateway",
        stack["gateway"],
        "--policy",
        stack["policy"].target,
        "--workers",
        "0",
        "--max-steps",
        "3",
        "--settle-steps",
        "1",
        "--no-progress",
    ]
    assert att_cli.main([*common, "--mode", "baseline"]) == 0
    assert att_cli.main([*common, "--mode", "routed"]) == 0
    data = json.loads((out / "report.json").read_text())
    assert data["run"]["config"]["image_size"] == 64  # no --image-size: the services' size
    (row,) = data["rows"]
    assert (row["suite"], row["variant"]) == ("libero_object", "base")
    assert row["baseline"]["episodes"] == 1 and row["baseline"]["successes"] == 0
    # the routed run abstained on the task the baseline failed: one prevented failure, next to the baseline
    assert (row["routed"]["episodes"], row["routed"]["abstain"], row["routed"]["prevented_failures"]) == (
        1,
        1,
        1,
    )
    assert row["routed"]["steps_saved"] == 3
    assert (out / "report.md").is_file() and (out / "report.csv").is_file()
    assert "| Object | base |" in capsys.readouterr().out
    assert att_cli.main([*common, "--mode", "routed"]) == 0  # resumes: nothing left to run
    assert json.loads((out / "report.json").read_text())["run"]["ran"] == 0
