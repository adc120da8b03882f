"""Sim client benchmark: LIBERO env step time without cameras, with cameras rendered, with cameras skipped;
then episodes per minute of the runner, rendering every step against rendering only the frames sent (chunk
boundaries), in a single process and with parallel workers.

The runner part uses a trivial policy: an in-process gRPC Policy server (loopback, port 0) answering every
PredictChunk with a zero-motion chunk of --chunk actions, so the figures measure the runner (env processes,
stepping, rendering, observation transport), not a model. Episodes are capped with --max-steps. Env
construction is included in the episode rate (each worker builds its own env).

    .venv/bin/python -m bench.bench_sim [--steps 20] [--image-size 64] [--episodes 4] [--max-steps 150] \
        [--chunk 50] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from concurrent import futures
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import grpc  # noqa: E402
import numpy as np  # noqa: E402

from att_wire.pb import policy_pb2, policy_pb2_grpc  # noqa: E402
from att_wire.tensors import to_proto  # noqa: E402
from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from clients.sim.planning import RunConfig  # noqa: E402
from clients.sim.records import EpisodeSpec  # noqa: E402
from clients.sim.runner import run_episodes  # noqa: E402

ZERO = np.zeros(7, np.float64)
ZERO[6] = -1.0


class ZeroPolicy(policy_pb2_grpc.PolicyServicer):
    def __init__(self, chunk_length: int) -> None:
        chunk = np.zeros((chunk_length, 7), np.float32)
        chunk[:, 6] = -1.0
        self.response = policy_pb2.PredictChunkResponse(actions=to_proto(chunk))

    def Reset(self, request, context):  # noqa: N802 (generated servicer name)
        return policy_pb2.ResetResponse()

    def PredictChunk(self, request, context):  # noqa: N802
        return self.response


def bench_env_steps(task, image_size: int, steps: int) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for name, cameras, render in (
        ("camera-less env", False, False),
        (f"cameras {image_size}px x2, rendered", True, True),
        (f"cameras {image_size}px x2, skipped", True, False),
    ):
        t0 = time.perf_counter()
        env = LiberoEpisodeEnv(
            task, render=cameras, image_size=image_size, settle_steps=2, max_steps=steps + 5
        )
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        env.reset(0)
        reset = time.perf_counter() - t0
        env.step(ZERO)  # the first step of a process pays numba / renderer warm-up
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            env.step(ZERO, render=render)
            times.append(time.perf_counter() - t0)
        env.close()
        out[name] = {
            "build_s": build,
            "reset_s": reset,
            "step_median_ms": 1e3 * statistics.median(times),
            "step_mean_ms": 1e3 * statistics.fmean(times),
        }
    return out


def bench_runner(
    args: argparse.Namespace, target: str, workers: int, specs: list[EpisodeSpec], every_step: bool
) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(
            suites=specs[0].suite,
            variants="base",
            modes="baseline",
            workers=workers,
            image_size=args.image_size,
            max_steps=args.max_steps,
            settle_steps=2,
            policy=target,
            cache_path=str(Path(tmp) / "episodes.jsonl"),
            progress=False,
            timeout_s=60.0,
            render_every_step=every_step,
        )
        summary = run_episodes(config, specs)
    if summary.errored:
        raise RuntimeError(
            f"{summary.errored} episodes errored: {[r.error for r in summary.records if r.errored]}"
        )
    per_ep = [r.inference_s for r in summary.records if r.inference_s is not None]
    return {
        "episodes": len(specs),
        "wall_s": summary.wall_s,
        "episodes_per_min": 60 * len(specs) / summary.wall_s,
        "episode_mean_s": statistics.fmean(per_ep),
        "steps": sum(r.steps for r in summary.records),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--steps", type=int, default=20, help="timed env steps per setting")
    parser.add_argument("--image-size", type=int, default=64, help="camera pixels (the demo's backbone: 64)")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per runner setting")
    parser.add_argument("--max-steps", type=int, default=150, help="env steps per episode")
    parser.add_argument("--chunk", type=int, default=50, help="zero-policy chunk length (the demo's: 50)")
    parser.add_argument("--workers", type=int, default=2, help="env processes of the parallel setting")
    parser.add_argument("--skip-runner", action="store_true")
    args = parser.parse_args()

    tasks = list_tasks(args.suite)
    print(
        f"== env step time ({args.suite} task 0, {args.steps} steps after one warm-up step, cpu count {os.cpu_count()})"
    )
    for name, r in bench_env_steps(tasks[0], args.image_size, args.steps).items():
        print(
            f"  {name:34s} step median {r['step_median_ms']:7.1f} ms  mean {r['step_mean_ms']:7.1f} ms"
            f"  (build {r['build_s']:.1f} s, reset {r['reset_s']:.1f} s)"
        )
    if args.skip_runner:
        return 0

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    policy_pb2_grpc.add_PolicyServicer_to_server(ZeroPolicy(args.chunk), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    target = f"127.0.0.1:{port}"
    # two tasks, so that the parallel setting has one task per worker (each worker builds one env)
    specs = [
        EpisodeSpec(args.suite, "base", t, e, 0, "baseline")
        for t in (0, 1)
        for e in range(args.episodes // 2)
    ]
    print(
        f"== runner, baseline mode, zero-action gRPC policy, {len(specs)} episodes x {args.max_steps} steps, "
        f"chunks of {args.chunk}, {args.image_size}px, env builds included"
    )
    try:
        results = {}
        for every_step in (True, False):
            for label, workers in (("single process", 0), (f"{args.workers} spawn workers", args.workers)):
                name = f"{'every step' if every_step else 'chunk boundaries'}, {label}"
                r = bench_runner(args, target, workers, specs, every_step)
                results[(every_step, workers)] = r
                print(
                    f"  render {name:38s} {r['episodes_per_min']:6.2f} episodes/min  (wall {r['wall_s']:.1f} s, "
                    f"episode mean {r['episode_mean_s']:.2f} s, {r['steps']} steps)"
                )
        for workers in (0, args.workers):
            print(
                f"  chunk-boundary rendering speed-up, {'single' if workers == 0 else 'parallel'}: "
                f"{results[(False, workers)]['episodes_per_min'] / results[(True, workers)]['episodes_per_min']:.1f}x"
            )
        print(
            f"  parallel speed-up (chunk boundaries): "
            f"{results[(False, args.workers)]['episodes_per_min'] / results[(False, 0)]['episodes_per_min']:.2f}x"
        )
    finally:
        server.stop(None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
