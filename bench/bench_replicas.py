"""StartEpisode+Step throughput with one and with two policy replicas, on loopback, CPU, tiny backbone.

One real stack (`att stack up --topology separate --replicas policy=2`: embedding, scoring, router, gateway and two policy processes,
the offline tiny SmolVLA, the fault campaign's bundle so that episodes Act) plus a second gateway, in this
process, whose policy target is the first replica alone. The two gateways share every other service, so the only
difference is the number of policy replicas; they are measured in turns, round by round (interleaved). Each robot
runs episodes of one StartEpisode and ``--steps`` Steps on an observation that Acts.

Prints per variant: episodes/s and Steps/s (medians over rounds), Step p50 / p99, errors; and the PredictChunk
calls each policy replica handled during the two-replica rounds, read from its own metrics endpoint (the spread).
On the shared 2-core machine the replicas compete for the same cores as everything else, so the throughput gain
is bounded by the CPU; on hosts with a core (or a GPU) per replica it is what replicas buy.

    .venv/bin/python -m bench.bench_replicas [--robots 4] [--episodes 3] [--steps 3] [--rounds 3]
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from att_wire.client import GatewayClient
from bench import faults
from bench.common import percentile_ms, start_stack
from services.common.server import ServerConfig
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import build_gateway_server
from tools.stack import supervisor
from tools.stack.artifacts import resolve_checkpoint
from tools.stack.config import StackConfig


def predict_chunks(metrics_port: int) -> float:
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as page:  # noqa: S310
        text = page.read().decode()
    return sum(
        float(line.rpartition(" ")[2])
        for line in text.splitlines()
        if line.startswith("grpc_server_handled_total{") and 'grpc_method="PredictChunk"' in line
    )


def acting_observations(target: str, observation: Any, want: int) -> list[dict]:
    with GatewayClient(target, timeout_s=120) as client:
        info = client.backbone_info()
        found = []
        for seed in range(60):
            obs = observation(info, seed)
            start = client.start_episode(obs)
            client.end_episode(start.episode_id, success=start.acts)
            if start.acts:
                found.append(obs)
            if len(found) == want:
                break
    if not found:
        raise RuntimeError("no observation Acts on the bundle")
    return found


def run_round(
    target: str, observations: list[dict], robots: int, episodes: int, steps: int
) -> dict[str, Any]:
    """``robots`` concurrent robots, each ``episodes`` episodes of StartEpisode + ``steps`` Steps."""
    step_s: list[float] = []  # list.append is atomic: the robots' threads share it

    def robot(index: int) -> tuple[int, int, int]:
        done_eps = done_steps = errors = 0
        with GatewayClient(target, timeout_s=60) as client:
            for k in range(episodes):
                obs = observations[(index + k) % len(observations)]
                try:
                    start = client.start_episode(obs)
                    if start.acts:
                        for _ in range(steps):
                            t = time.perf_counter()
                            client.step(start.episode_id, obs)
                            step_s.append(time.perf_counter() - t)
                            done_steps += 1
                    client.end_episode(start.episode_id, success=True)
                    done_eps += 1
                except Exception:  # noqa: BLE001 - counted and printed: a benchmark reports failures
                    errors += 1
        return done_eps, done_steps, errors

    t0 = time.perf_counter()
    with ThreadPoolExecutor(robots) as pool:
        results = list(pool.map(robot, range(robots)))
    wall = time.perf_counter() - t0
    return {
        "episodes_per_s": sum(r[0] for r in results) / wall,
        "steps_per_s": sum(r[1] for r in results) / wall,
        "step_s": step_s,
        "errors": sum(r[2] for r in results),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", type=int, default=4, help="concurrent robots")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per robot per round")
    parser.add_argument("--steps", type=int, default=3, help="Steps per episode")
    parser.add_argument("--rounds", type=int, default=3, help="rounds; each measures both variants in turn")
    args = parser.parse_args()

    checkpoint = resolve_checkpoint(StackConfig())
    bundle = faults.fault_bundle(checkpoint)
    run_dir = Path(tempfile.mkdtemp(prefix="bench-replicas-"))
    print("starting the stack (policy=2) ...", flush=True)
    stack = start_stack(
        run_dir,
        checkpoint,
        bundle,
        topology="separate",  # policy processes of their own (the shared topology has none to replicate)
        replicas={"policy": 2},
        startup_timeout_s=600,
        stop_grace_s=10,
    )
    single = None
    try:
        policies = [stack.by_name("policy"), stack.by_name("policy-2")]
        single = build_gateway_server(
            GatewayServiceConfig(
                embedding_target=stack.target("embedding"),
                router_target=stack.target("router"),
                scoring_target=stack.target("scoring"),
                policy_target=stack.target("policy"),
                server=ServerConfig(max_workers=64),
            )
        )
        targets = {
            "1 policy replica": f"127.0.0.1:{single.port}",
            "2 policy replicas": stack.target("gateway"),
        }
        observations = acting_observations(targets["2 policy replicas"], faults.observation, 4)
        for target in targets.values():  # warm-up: connections, first-call costs
            run_round(target, observations, 1, 1, 1)
        results: dict[str, list[dict[str, Any]]] = {name: [] for name in targets}
        spread = [0.0, 0.0]
        for r in range(args.rounds):
            for name, target in targets.items():
                before = [predict_chunks(p.metrics_port) for p in policies]
                results[name].append(run_round(target, observations, args.robots, args.episodes, args.steps))
                if name == "2 policy replicas":
                    after = [predict_chunks(p.metrics_port) for p in policies]
                    spread = [s + a - b for s, a, b in zip(spread, after, before, strict=True)]
            print(f"round {r + 1}/{args.rounds} done", flush=True)
    finally:
        if single is not None:
            single.stop()
        supervisor.stack_down(stack.run_dir, grace_s=10)

    print(
        f"\n{args.robots} robots x {args.episodes} episodes x (StartEpisode + {args.steps} Steps), "
        f"{args.rounds} rounds interleaved; tiny SmolVLA on the CPU, loopback"
    )
    print(
        f"{'variant':<20} {'episodes/s':>11} {'Steps/s':>9} {'Step p50':>10} {'Step p99':>10} {'errors':>7}"
    )
    for name, rounds in results.items():
        steps = [s for r in rounds for s in r["step_s"]]
        print(
            f"{name:<20} {statistics.median(r['episodes_per_s'] for r in rounds):>11.2f} "
            f"{statistics.median(r['steps_per_s'] for r in rounds):>9.2f} "
            f"{percentile_ms(steps, 50):>8.1f}ms {percentile_ms(steps, 99):>8.1f}ms "
            f"{sum(r['errors'] for r in rounds):>7}"
        )
    total = sum(spread) or 1.0
    print(
        "PredictChunk per policy replica in the 2-replica rounds (their metrics): "
        + ", ".join(
            f"{p.name} {n:.0f} ({100 * n / total:.0f}%)" for p, n in zip(policies, spread, strict=True)
        )
    )
    with contextlib.suppress(OSError):
        run_dir.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
