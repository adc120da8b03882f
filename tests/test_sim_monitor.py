"""A perturbed LIBERO episode end to end, in the small CI setting: the real env with
``--perturb``, the real gateway with a run-time monitor, the synthetic embedding and policy peers, rollout
collection with the per-step arrays.

What random / synthetic embeddings cannot show: the synthetic backbone's z_vis comes from a table per
instruction, so it does not see the moved object and the monitor does not alarm on it here; the monitor's
detection is tested on synthetic trajectories (tests/test_monitor.py) and through the gateway with scene
offsets (tests/test_gateway_monitor.py).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from clients.sim.collection import write_collection  # noqa: E402
from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig  # noqa: E402
from clients.sim.records import EpisodeSpec  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402
from detector.dataset import load_dataset  # noqa: E402
from services.common.config import cache_dir  # noqa: E402
from testing.synthetic import (  # noqa: E402
    SyntheticBackbone,
    bundle_with_monitor,
    cached_synthetic_bundle,
    embeddings_by_decision,
    monitor_around,
    start_chain,
)

pytestmark = pytest.mark.slow
BACKBONE = SyntheticBackbone(image_shape=(64, 64), state_dim=8, action_dim=7, chunk_length=4)
MAX_STEPS = 9


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    from detector import CalibrationBundle

    bundle = cached_synthetic_bundle(cache_dir(), BACKBONE)
    act = embeddings_by_decision(CalibrationBundle.load(bundle), BACKBONE)[0]
    task = list_tasks("libero_object")[0]
    backbone = dataclasses.replace(BACKBONE, embeddings={task.language: act})
    monitored = bundle_with_monitor(bundle, monitor_around(*act), tmp_path_factory.mktemp("m") / "bundle")
    running = start_chain(backbone, bundle, monitor_bundle=str(monitored), settings=_log_settings())
    try:
        yield {"chain": running, "task": task, "act": act}
    finally:
        running.stop()


def _log_settings() -> Any:
    from services.gateway.settings import GatewaySettings

    return GatewaySettings(on_alarm="log")


def test_a_perturbed_episode_runs_watched_and_collects_its_step_arrays(chain, tmp_path: Path) -> None:
    task, running = chain["task"], chain["chain"]
    env = LiberoEpisodeEnv(task, image_size=64, settle_steps=2, max_steps=MAX_STEPS)
    name = sorted(env.raw_env.env.objects_dict)[0]
    config = RunConfig(
        suites="libero_object",
        variants="base",
        tasks=(0,),
        modes="routed",
        workers=0,
        image_size=64,
        max_steps=MAX_STEPS,
        settle_steps=2,
        gateway=running.target,
        policy=running.policy.target,
        embedding=running.embedding.target,
        timeout_s=20.0,
        cache_path=str(tmp_path / "episodes.jsonl"),
        collect=True,
        progress=False,
        perturb=f"move:{name}:0.1,0.0@5",
    )
    try:
        summary = run_episodes(
            config, [EpisodeSpec("libero_object", "base", 0, 0, 0, "routed")], env_factory=lambda *a: env
        )
        (record,) = summary.records
        assert (record.status, record.decision, record.steps, record.n_chunks) == ("ok", "act", MAX_STEPS, 3)
        assert [p.spec for p in env.applied] == [f"move:{name}:0.1,0@5"]
        assert record.monitor_stop_step == 0  # logged only (and the synthetic z_vis does not see the move)
    finally:
        env.close()
    watched = [ep for ep in running.gateway.gateway.table.episodes() if ep.watch is not None]
    assert len(watched) == 1 and watched[0].watch.trace_t == [0, 4, 8]  # the gateway scored both Steps
    coll = write_collection(summary.records, config.cache_path, tmp_path / "D.npz")
    assert coll.rows == 1
    ds = load_dataset(tmp_path / "D.npz")
    assert ds.steps_t.tolist() == [[0, 4, 8]] and ds.steps_valid.tolist() == [[True, True, True]]
    np.testing.assert_allclose(ds.steps_z_vis[0], np.repeat(chain["act"][0][None], 3, axis=0), rtol=1e-6)
    # Whole chunks ran, so consecutive chunks share no timestep: the disagreement is unknown.
    assert np.isnan(ds.steps_action_disagreement).all()
