"""Pipelined chunk execution, side by side: the sim client through the real gateway with the real
policy service (the tiny random-weight SmolVLA, plus an added per-chunk latency that stands for a GPU's or a
CPU's inference time), synchronous and pipelined, on the same LIBERO episode, paced at a robot's control rate.

Per latency and mode: control steps per second, the fraction of control ticks with no action ready (sync: the
ticks a robot at --fps would have had while the loop was blocked in its Steps; pipelined: the ticks that found
the queue dry), the episode's wall time, the median chunk age on arrival (observation sent -> chunk merged), and the action jerk at chunk seams
(the mean norm of the third difference of the executed actions at each chunk's first action). Routing is the
synthetic embedding peer's table (the episode Acts) with the real scoring, router and gateway services.

    .venv/bin/python -m bench.bench_async [--latencies 0.1,0.5,2] [--steps 24] [--fps 5] [--episodes 1]

A pipelined request hides a latency up to the time the queue lasts at the threshold (threshold x chunk / fps:
0.8 s with the tiny SmolVLA's 8-action chunks at 5 Hz); beyond it the queue runs dry anyway, and each late chunk
brings only its actions after the timesteps executed meanwhile.

"async RTC" is pipelined with real-time chunking (--rtc): the policy conditions each chunk on the actions handed
out before that the robot had not executed when its observation was taken (lerobot's RTC), so its seams follow
the committed trajectory. The seam gap is the median, over seams, of |new - queued| for the seam's action: how far
each new chunk jumps from the one it replaces (sync has none: its queue is empty when a chunk arrives).

What random weights cannot show: the tiny SmolVLA's chunks are noise, so the jerk compares how each mode
stitches chunks together, not how smooth a trained policy's seams would be.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from backbone import BackboneConfig, load_backbone  # noqa: E402
from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig  # noqa: E402
from clients.sim.records import EpisodeSpec  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402
from services.common.config import cache_dir  # noqa: E402
from services.common.server import ServerConfig  # noqa: E402
from services.policy.backend import LerobotPolicyBackend  # noqa: E402
from services.policy.server import PolicyServiceConfig, build_policy_server  # noqa: E402
from testing.checkpoints import tiny_smolvla_checkpoint  # noqa: E402
from testing.synthetic import (  # noqa: E402
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
)

# (name, sync, aggregate, rtc): RTC conditions each chunk on the committed leftover, so it merges with latest.
MODES = (
    ("sync", True, "latest", False),
    ("async latest", False, "latest", False),
    ("async weighted", False, "weighted", False),
    ("async RTC", False, "latest", True),
)


class SlowedBackend(LerobotPolicyBackend):
    """The tiny SmolVLA with ``latency_s`` more per chunk (a real model's inference time on some hardware)."""

    latency_s = 0.0

    def predict_chunks(self, requests):  # type: ignore[no-untyped-def]
        time.sleep(self.latency_s)
        return super().predict_chunks(requests)


class SharedEnv:
    """One LIBERO env for every run (its construction is not what is measured)."""

    def __init__(self, env: LiberoEpisodeEnv) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "seed":  # the runner reseeds the env through this attribute
            self.env.seed = value
        else:
            super().__setattr__(name, value)

    def close(self) -> None:
        pass


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--latencies", default="0.1,0.5,2", help="added seconds per chunk, comma-separated")
    parser.add_argument("--steps", type=int, default=24, help="env steps per episode")
    parser.add_argument(
        "--fps",
        type=float,
        default=5.0,
        help="control rate; the default is one the 2-core development machine's LIBERO env keeps up with "
        "while the policy computes beside it (LIBERO's own is 20 Hz)",
    )
    parser.add_argument("--episodes", type=int, default=1, help="init states (the same ones for every mode)")
    parser.add_argument("--chunk-threshold", type=float, default=0.5)
    args = parser.parse_args()
    latencies = [float(x) for x in args.latencies.split(",") if x.strip()]

    checkpoint = tiny_smolvla_checkpoint(cache_dir() / "checkpoints")
    tiny = load_backbone(BackboneConfig(checkpoint=str(checkpoint), noise_seed=0))
    info = tiny.info
    backend = SlowedBackend(tiny)
    policy = build_policy_server(
        PolicyServiceConfig(backbone=BackboneConfig(checkpoint=str(checkpoint)), server=ServerConfig(port=0)),
        backend=backend,
    )
    task = list_tasks("libero_object")[0]
    synthetic = SyntheticBackbone(
        image_shape=(info.image_height, info.image_width),
        cameras=tuple(info.cameras),
        state_dim=info.state_dim,
        action_dim=info.action_dim,
        chunk_length=info.chunk_size,
    )
    bundle = cached_synthetic_bundle(cache_dir(), synthetic)
    from detector import CalibrationBundle

    act = embeddings_by_decision(CalibrationBundle.load(bundle), synthetic)[0]
    synthetic = dataclasses.replace(synthetic, embeddings={task.language: act})
    chain = start_chain(synthetic, bundle, policy_target=f"127.0.0.1:{policy.port}")
    env = SharedEnv(
        LiberoEpisodeEnv(
            task, image_size=info.image_height, settle_steps=2, max_steps=args.steps, render=True
        )
    )
    specs = [EpisodeSpec("libero_object", "base", 0, i, 0, "routed") for i in range(args.episodes)]
    print(
        f"tiny SmolVLA ({info.chunk_size}-action chunks, {info.image_height}px x{len(info.cameras)} cameras) "
        f"through the gateway; {args.steps} env steps at {args.fps:g} Hz, threshold {args.chunk_threshold}, "
        f"{args.episodes} episode(s) per row\n"
    )
    print(
        "| added latency per chunk | mode | control steps/s | ticks with no action | episode wall time (s) "
        "| chunk age on arrival (s) | seam jerk | seam gap |"
    )
    print("|---|---|---|---|---|---|---|---|")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for latency in latencies:
                backend.latency_s = latency
                for name, sync, aggregate, rtc in MODES:
                    config = RunConfig(
                        suites="libero_object",
                        tasks=(0,),
                        modes="routed",
                        workers=0,
                        image_size=info.image_height,
                        max_steps=args.steps,
                        settle_steps=2,
                        gateway=chain.target,
                        timeout_s=max(30.0, 10 * latency),
                        cache_path=str(Path(tmp) / f"{latency}-{name}.jsonl"),
                        progress=False,
                        sync=sync,
                        aggregate=aggregate,
                        rtc=rtc,
                        chunk_threshold=args.chunk_threshold,
                        control_fps=args.fps,
                    )
                    records = run_episodes(config, specs, env_factory=lambda *a: env).records
                    bad = [r for r in records if r.errored or not r.pipeline]
                    if bad:
                        print(f"| {latency:g} s | {name} | errored: {bad[0].error} | | | | | |")
                        continue
                    walls = [r.pipeline["wall_s"] for r in records]
                    steps = [r.steps for r in records]
                    rate = sum(steps) / sum(walls)
                    # Control ticks with no action ready: pipelined, the ticks that found the queue dry; sync, the
                    # ticks a robot at this rate would have had while the loop was blocked in its Steps.
                    if sync:
                        blocked = sum(sum(r.pipeline["chunk_ages_s"]) for r in records) * args.fps
                        idle = blocked / (blocked + sum(steps))
                    else:
                        idle = sum(r.pipeline["ticks_without_action"] for r in records) / sum(
                            r.pipeline["ticks"] for r in records
                        )
                    jerks = [
                        r.pipeline["seam_jerk"] for r in records if not math.isnan(r.pipeline["seam_jerk"])
                    ]
                    jerk = f"{statistics.median(jerks):.3f}" if jerks else "n/a"
                    gaps = [g for r in records for g in r.pipeline["seam_gaps"]]
                    gap = f"{statistics.median(gaps):.3f}" if gaps else "n/a"
                    ages = [a for r in records for a in r.pipeline["chunk_ages_s"]]
                    age = f"{statistics.median(ages):.2f}" if ages else "n/a"
                    print(
                        f"| {latency:g} s | {name} | {rate:.1f} | {idle:.0%} | "
                        f"{statistics.median(walls):.2f} | {age} | {jerk} | {gap} |"
                    )
    finally:
        env.env.close()
        chain.stop()
        policy.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
