"""Dynamic batching and the one-backbone topology, measured on real local stacks (tiny SmolVLA on this CPU).

Three stacks run at once from `att stack up`'s supervisor, each on free ports, all on a bundle fitted around the
benchmark observation (testing.synthetic.bundle_around) so that every StartEpisode Acts and carries its first
chunk (its latency is the time to first action):

- ``shared/off``: the default topology (the embedding process serves Policy), batching off (max batch 1);
- ``shared/on``: the default topology, batching on (the services' defaults);
- ``separate/on``: a policy process of its own (five processes), batching on.

Part 1, batching: N robots (threads) each run StartEpisode -> EndEpisode back to back, for 1, 16 and 64 robots;
throughput (StartEpisode/s) and p50 / p99, shared/off and shared/on interleaved round by round.
Part 2, topology: one robot, sequential StartEpisodes, shared/on and separate/on interleaved: the time to first
action and the gateway's embed / policy stages (the separate policy pays its own vision pass).

    .venv/bin/python -m bench.bench_batching [--robots 1,16,64] [--rounds 3] [--calls 4] [--episodes 30]

``--calls``: StartEpisodes per robot per round (at least 16 per round in all). A CPU with two cores gains less
than a GPU would (a batched forward costs nearly as much per row here); the GPU's gain is not measured by this.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from bench.bench_backbone import _observation
from bench.common import percentile_ms, start_stack

STACKS = {
    "shared/off": ("shared", ["--batching-max-batch=1"]),
    "shared/on": ("shared", []),
    "separate/on": ("separate", []),
}


def start_stacks(root: Path, checkpoint: str, bundle: str) -> dict:
    """The three stacks, started at once (each waits for its own SERVING); all stopped if one fails."""

    def up(label: str) -> object:
        topology, batching = STACKS[label]
        extra = {"embedding": list(batching)}
        if topology == "separate":
            extra["policy"] = list(batching)
        stack = start_stack(
            root / label.replace("/", "-"),
            checkpoint,
            bundle,
            topology=topology,
            extra_args=extra,
            startup_timeout_s=600,
        )
        print(f"  {label:<12} up: {len(stack.services)} processes", flush=True)
        return stack

    with ThreadPoolExecutor(len(STACKS)) as pool:
        futures = {label: pool.submit(up, label) for label in STACKS}
    stacks, errors = {}, []
    for label, future in futures.items():
        try:
            stacks[label] = future.result()
        except BaseException as exc:  # noqa: BLE001  stop the others, then report
            errors.append(exc)
    if errors:
        stop_stacks(stacks)
        raise errors[0]
    return stacks


def stop_stacks(stacks: dict) -> None:
    from tools.stack import supervisor

    for stack in stacks.values():
        supervisor.stack_down(stack.run_dir, grace_s=10)


def burst(client, obs: dict, robots: int, calls: int) -> tuple[float, list[float]]:
    """``robots`` threads, ``calls`` StartEpisode -> EndEpisode each: (wall seconds, StartEpisode latencies)."""
    latencies: list[float] = []
    lock = threading.Lock()

    def robot(_: int) -> None:
        for _ in range(calls):
            t = time.perf_counter()
            start = client.start_episode(obs)
            dt = time.perf_counter() - t
            assert start.acts, start.reason
            client.end_episode(start.episode_id, True)
            with lock:
                latencies.append(dt)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(robots) as pool:
        list(pool.map(robot, range(robots)))
    return time.perf_counter() - t0, latencies


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", default="1,16,64", help="concurrent robots, comma-separated")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds per level")
    parser.add_argument("--calls", type=int, default=4, help="StartEpisodes per robot per round")
    parser.add_argument(
        "--episodes", type=int, default=30, help="sequential StartEpisodes per topology (part 2)"
    )
    args = parser.parse_args()
    levels = [int(x) for x in args.robots.split(",")]

    from att_wire.client import GatewayClient
    from backbone import BackboneConfig, load_backbone
    from services.common.config import cache_dir
    from testing.checkpoints import tiny_smolvla_checkpoint
    from testing.synthetic import bundle_around

    checkpoint = str(tiny_smolvla_checkpoint(cache_dir() / "checkpoints"))
    with tempfile.TemporaryDirectory(prefix="att-bench-batching-") as tmp:
        backbone = load_backbone(BackboneConfig(checkpoint=checkpoint))
        decoded = _observation(size=backbone.info.image_height)
        z_vis, z_text = backbone.embed([decoded])
        bundle = bundle_around(Path(tmp) / "bundle", backbone.info.backbone_id, z_vis, z_text)
        del backbone
        obs = {"images": decoded.images, "state": decoded.state, "instruction": decoded.instruction}
        print("starting three stacks (tiny SmolVLA, CPU, 1 torch thread per backbone process):", flush=True)
        stacks = start_stacks(Path(tmp), checkpoint, str(bundle))
        clients = {label: GatewayClient(s.target("gateway"), timeout_s=300) for label, s in stacks.items()}
        try:
            for client in clients.values():  # warm-up: first calls pay lazy initialisation
                for _ in range(3):
                    s = client.start_episode(obs)
                    client.end_episode(s.episode_id, True)

            print(
                "\nPart 1: dynamic batching, shared topology, StartEpisode (each Acts with its first chunk)"
            )
            print(f"{'robots':>6}  {'batching':<8} {'StartEpisode/s':>14} {'p50 ms':>9} {'p99 ms':>9}")
            for robots in levels:
                calls = max(args.calls, -(-16 // robots))
                walls = {"shared/off": 0.0, "shared/on": 0.0}
                lats: dict[str, list[float]] = {"shared/off": [], "shared/on": []}
                for _ in range(args.rounds):
                    for label in walls:  # interleaved: both see the same machine state
                        wall, samples = burst(clients[label], obs, robots, calls)
                        walls[label] += wall
                        lats[label] += samples
                for label in walls:
                    rate = len(lats[label]) / walls[label]
                    print(
                        f"{robots:>6}  {label.split('/')[1]:<8} {rate:>14.1f} "
                        f"{percentile_ms(lats[label], 50):>9.1f} {percentile_ms(lats[label], 99):>9.1f}",
                        flush=True,
                    )
                ratio = (len(lats["shared/on"]) / walls["shared/on"]) / (
                    len(lats["shared/off"]) / walls["shared/off"]
                )
                print(f"{'':>6}  throughput on/off: {ratio:.2f}x", flush=True)

            print("\nPart 2: time to first action, one robot, batching on (interleaved)")
            ttfa: dict[str, list[float]] = {"shared/on": [], "separate/on": []}
            stages: dict[str, dict[str, list[float]]] = {k: {"embed": [], "policy": []} for k in ttfa}
            for _ in range(args.episodes):
                for label in ttfa:
                    t = time.perf_counter()
                    s = clients[label].start_episode(obs)
                    ttfa[label].append(time.perf_counter() - t)
                    assert s.acts, s.reason
                    for k in ("embed", "policy"):
                        stages[label][k].append(s.timings[k])
                    clients[label].end_episode(s.episode_id, True)
            print(
                f"{'topology':<10} {'processes':>9} {'TTFA p50 ms':>12} {'p99 ms':>8} {'embed':>7} {'policy':>7}"
            )
            for label in ttfa:
                embed = float(np.median(stages[label]["embed"])) * 1e3
                policy = float(np.median(stages[label]["policy"])) * 1e3
                print(
                    f"{label.split('/')[0]:<10} {len(stacks[label].services):>9} {percentile_ms(ttfa[label], 50):>12.1f} "
                    f"{percentile_ms(ttfa[label], 99):>8.1f} {embed:>7.1f} {policy:>7.1f}"
                )
            sep, shared = percentile_ms(ttfa["separate/on"], 50), percentile_ms(ttfa["shared/on"], 50)
            print(f"separate / shared TTFA p50: {sep / shared:.2f}x (one vision pass and one model fewer)")
        finally:
            for client in clients.values():
                client.close()
            stop_stacks(stacks)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
