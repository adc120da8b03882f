"""Gateway overhead on loopback: everything that is not model compute.

Real gateway, router and scoring services (with a real bundle calibrated on synthetic embeddings) in front of
synthetic embedding and policy services that answer in microseconds, on 127.0.0.1: by default each service is
its own process, as deployed (``--in-process`` runs them all as threads of this one, sharing its GIL). So a
StartEpisode's latency here is the non-model overhead: the hops client -> gateway -> embedding, router ->
scoring, policy (PredictChunk), observation validation, GMM scoring and the MLP. With
``--speculative-first-chunk true`` the gateway sends that PredictChunk right after Embed (all hops still run;
the policy's overlaps Embed and Route), so the policy stage no longer adds to the total. With
``--score-in-process true`` the router scores with its own copy of the bundle: the router -> scoring hop goes.
With ``--route-in-process true`` the gateway routes with its own copy: the gateway -> router hop goes as well.

Prints: StartEpisode p50 / p99 (target p99 <= 5 ms), the gateway's own stage timings, Step over a direct
policy call, and N concurrent episodes (errors must be 0).

    .venv/bin/python -m bench.bench_gateway [--episodes 300] [--steps 200] [--concurrency 64] [--in-process]
        [--speculative-first-chunk true|false] [--score-in-process true|false] [--route-in-process true|false]
        [--idle-ms 0]
    .venv/bin/python -m bench.bench_gateway --compare plain,route-in-process+speculative,...
        [--rounds 3] [--idle-ms 0]   # StartEpisode only, the variants interleaved round by round
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from att_wire.client import GatewayClient, PolicyClient
from att_wire.services import SERVICE_BY_ROLE
from bench.common import latency_line, percentile_ms
from services.common.config import cache_dir
from services.common.server import ServerConfig
from services.gateway.peers import wait_until_serving
from services.gateway.settings import GatewaySettings
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
)
from tools.stack.config import free_port

ROOT = Path(__file__).resolve().parents[1]


class ProcessStack:
    """The five services as processes (`python -m ...`), like `att stack up` runs them."""

    def __init__(
        self,
        bundle_path: Path,
        workers: int,
        store: str,
        image_size: int,
        gateway_args: list[str],
        router_args: list[str],
    ):
        self.ports = {name: free_port() for name in ("embedding", "policy", "scoring", "router", "gateway")}
        t = {name: f"127.0.0.1:{port}" for name, port in self.ports.items()}
        server = lambda name: ["--server-port", str(self.ports[name]), "--server-max-workers", str(workers)]  # noqa: E731
        commands = {
            "embedding": [
                "testing.synthetic",
                "embedding",
                "--port",
                str(self.ports["embedding"]),
                "--bundle",
                str(bundle_path),
                "--max-workers",
                str(workers),
                "--image-size",
                str(image_size),
            ],
            "policy": [
                "testing.synthetic",
                "policy",
                "--port",
                str(self.ports["policy"]),
                "--max-workers",
                str(workers),
                "--image-size",
                str(image_size),
            ],
            "scoring": ["services.scoring", "--bundle", str(bundle_path), *server("scoring")],
            "router": [
                "services.router",
                "--bundle",
                str(bundle_path),
                "--scoring-target",
                t["scoring"],
                "--embedding-target",
                t["embedding"],
                *router_args,
                *server("router"),
            ],
            "gateway": [
                "services.gateway",
                "--embedding-target",
                t["embedding"],
                "--router-target",
                t["router"],
                "--policy-target",
                t["policy"],
                "--scoring-target",
                t["scoring"],
                "--episode-store",
                store,
                *gateway_args,
                *server("gateway"),
            ],
        }
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        self.logs = {name: open(Path(store) / f"{name}.log", "wb") for name in commands}  # noqa: SIM115
        self.procs = {
            name: subprocess.Popen(
                [sys.executable, "-m", *cmd],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=self.logs[name],
            )
            for name, cmd in commands.items()
        }
        import grpc

        for name in commands:
            with grpc.insecure_channel(t[name]) as channel:
                wait_until_serving(channel, SERVICE_BY_ROLE[name], 300.0)
        self.targets = t

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        for log in self.logs.values():
            log.close()


class ThreadStack:
    """The five services as servers inside this process."""

    def __init__(
        self,
        backbone: SyntheticBackbone,
        bundle_path: Path,
        workers: int,
        store: str,
        gateway_options: dict,
        score_in_process: bool,
    ):
        self.chain = start_chain(
            backbone,
            bundle_path,
            episode_store=store,
            server=ServerConfig(max_workers=workers),
            score_in_process=score_in_process,
            **gateway_options,
        )
        self.targets = {"gateway": self.chain.target, "policy": self.chain.policy.target}

    def stop(self) -> None:
        self.chain.stop()


STAGES = ("embed", "score", "route", "policy", "total")


def start_episode_latencies(
    client: GatewayClient, obs: dict, episodes: int, warmup: int, idle_s: float = 0.0
) -> tuple[list[float], dict[str, list[float]]]:
    """Client round trips of ``episodes`` sequential StartEpisode calls that Act, and the gateway's stage timings.
    ``idle_s``: a pause after each EndEpisode, as a robot resets its scene (every service is idle meanwhile)."""
    for _ in range(warmup):
        s = client.start_episode(obs)
        client.end_episode(s.episode_id, True)
    latencies: list[float] = []
    stages: dict[str, list[float]] = {k: [] for k in STAGES}
    for _ in range(episodes):
        t = time.perf_counter()
        s = client.start_episode(obs)
        latencies.append(time.perf_counter() - t)
        assert s.acts, s.reason
        for k in stages:
            stages[k].append(s.timings[k])
        client.end_episode(s.episode_id, True)
        if idle_s:
            time.sleep(idle_s)
    return latencies, stages


# --compare: a variant names the settings it turns on, joined by "+"; "plain" turns none on.
VARIANT_SETTINGS = ("score-in-process", "route-in-process", "speculative")


def parse_variants(text: str) -> list[str]:
    variants = [v.strip() for v in text.split(",") if v.strip()]
    if len(variants) < 2:
        raise argparse.ArgumentTypeError("give at least two variants, e.g. plain,score-in-process")
    for variant in variants:
        unknown = (
            set(variant.split("+")) - set(VARIANT_SETTINGS) - ({"plain"} if variant == "plain" else set())
        )
        if unknown:
            raise argparse.ArgumentTypeError(
                f"unknown setting {sorted(unknown)[0]!r} in {variant!r}; "
                f"use plain or {' / '.join(VARIANT_SETTINGS)} joined by +"
            )
    return variants


def _switch(name: str, value: str) -> str:
    """A service's switch, ``--name`` or ``--no-name``, from this script's true|false."""
    return f"--{name}" if value == "true" else f"--no-{name}"


def compare(args: argparse.Namespace, backbone: SyntheticBackbone, bundle_path: Path, workers: int) -> int:
    """StartEpisode p50 / p99 of each variant, one fresh stack per variant and round, the variants interleaved
    round by round: on a shared machine the host's speed drifts, so only figures measured this close together
    compare. The ratio column is the median over rounds of each round's p50 against the first variant's."""
    obs = backbone.observation("act task")
    runs: dict[str, list[tuple[float, float]]] = {v: [] for v in args.compare}
    print(
        f"bench_gateway --compare: {args.rounds} rounds x {len(args.compare)} variants, {args.episodes} "
        f"StartEpisodes each ({args.idle_ms:g} ms idle after each), one process per service, "
        f"{os.cpu_count()} CPU cores"
    )
    for round_index in range(args.rounds):
        for variant in args.compare:
            flag = {s: "true" if s in variant.split("+") else "false" for s in VARIANT_SETTINGS}
            gateway_args = [
                _switch("speculative-first-chunk", flag["speculative"]),
                _switch("route-in-process", flag["route-in-process"]),
                "--bundle",
                str(bundle_path),
            ]
            with tempfile.TemporaryDirectory() as store:
                stack = ProcessStack(
                    bundle_path,
                    workers,
                    store,
                    args.image_size,
                    gateway_args,
                    [_switch("score-in-process", flag["score-in-process"])],
                )
                client = GatewayClient(stack.targets["gateway"], timeout_s=30)
                try:
                    latencies, _ = start_episode_latencies(
                        client, obs, args.episodes, args.warmup, args.idle_ms / 1e3
                    )
                finally:
                    client.close()
                    stack.stop()
            runs[variant].append((percentile_ms(latencies, 50), percentile_ms(latencies, 99)))
            print(
                f"  round {round_index + 1}  {variant:32s} p50 {runs[variant][-1][0]:6.2f} ms  "
                f"p99 {runs[variant][-1][1]:6.2f} ms  (load {os.getloadavg()[0]:.1f})",
                flush=True,
            )
    first = args.compare[0]
    print(f"| StartEpisode | p50 by round | p99 by round | p50 vs {first} |")
    print("| --- | --- | --- | --- |")
    for variant, figures in runs.items():
        ratio = float(np.median([f[0] / b[0] for f, b in zip(figures, runs[first], strict=True)]))
        p50s = " / ".join(f"{f[0]:.2f}" for f in figures)
        p99s = " / ".join(f"{f[1]:.2f}" for f in figures)
        print(f"| {variant} | {p50s} ms | {p99s} ms | {ratio:.2f}x |")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=300, help="sequential StartEpisode calls measured")
    parser.add_argument(
        "--steps", type=int, default=200, help="sequential Step / direct PredictChunk calls measured"
    )
    parser.add_argument("--concurrency", type=int, default=64, help="concurrent episodes")
    parser.add_argument("--concurrent-steps", type=int, default=10, help="Steps per concurrent episode")
    parser.add_argument("--warmup", type=int, default=30, help="unmeasured calls first")
    parser.add_argument("--in-process", action="store_true", help="all services as threads of this process")
    parser.add_argument(
        "--speculative-first-chunk",
        choices=("true", "false"),
        default=None,
        help="the gateway's setting of that name (default: the gateway's default)",
    )
    parser.add_argument(
        "--score-in-process",
        choices=("true", "false"),
        default="false",
        help="the router's setting of that name: score with its own bundle, no router -> scoring hop",
    )
    parser.add_argument(
        "--route-in-process",
        choices=("true", "false"),
        default="false",
        help="the gateway's setting of that name: route with its own bundle, no gateway -> router hop",
    )
    parser.add_argument(
        "--image-size", type=int, default=32, help="camera frames (two cameras) are SIZE x SIZE"
    )
    parser.add_argument(
        "--compare",
        type=parse_variants,
        default=None,
        metavar="V1,V2,...",
        help="only StartEpisode, for each variant: plain, or settings joined by + (score-in-process, "
        "route-in-process, speculative), interleaved over --rounds",
    )
    parser.add_argument("--rounds", type=int, default=3, help="rounds of --compare")
    parser.add_argument(
        "--idle-ms",
        type=float,
        default=0.0,
        help="pause after each measured episode (0: back to back); idle processes wake up slower, on VMs most",
    )
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    if args.idle_ms < 0:
        parser.error("--idle-ms must be >= 0")
    if args.compare and args.in_process:
        parser.error("--compare runs one process per service; drop --in-process")

    import torch

    torch.set_num_threads(1)
    cache = cache_dir()
    backbone = SyntheticBackbone(image_shape=(args.image_size, args.image_size))
    bundle_path = cached_synthetic_bundle(cache, backbone, seed=0)
    from detector import CalibrationBundle

    cases = embeddings_by_decision(CalibrationBundle.load(bundle_path), backbone)
    backbone.embeddings["act task"] = cases[0]

    workers = max(8, args.concurrency)
    if args.compare:
        return compare(args, backbone, bundle_path, workers)
    gateway_options: dict = {"route_in_process": args.route_in_process == "true"}
    gateway_args = [_switch("route-in-process", args.route_in_process), "--bundle", str(bundle_path)]
    if args.speculative_first_chunk is not None:
        gateway_options["settings"] = GatewaySettings(
            speculative_first_chunk=args.speculative_first_chunk == "true"
        )
        gateway_args += [_switch("speculative-first-chunk", args.speculative_first_chunk)]
    score_in_process = args.score_in_process == "true"
    with tempfile.TemporaryDirectory() as store:
        t0 = time.perf_counter()
        stack = (
            ThreadStack(backbone, bundle_path, workers, store, gateway_options, score_in_process)
            if args.in_process
            else ProcessStack(
                bundle_path,
                workers,
                store,
                args.image_size,
                gateway_args,
                [_switch("score-in-process", args.score_in_process)],
            )
        )
        startup = time.perf_counter() - t0
        client = GatewayClient(stack.targets["gateway"], timeout_s=30)
        direct = PolicyClient(stack.targets["policy"], timeout_s=30)
        obs = backbone.observation("act task")
        try:
            mode = "threads of one process" if args.in_process else "one process per service"
            load = os.getloadavg()[0]
            print(
                f"bench_gateway: loopback, {mode} (up in {startup:.1f} s), {os.cpu_count()} CPU cores, "
                f"load average {load:.1f} at start; synthetic backbone "
                f"(cameras {backbone.cameras} {backbone.image_shape[0]}x{backbone.image_shape[1]}, "
                f"Dv={backbone.vision_dim}, Dt={backbone.text_dim}), bundle {bundle_path.name} (gmm_fused); "
                f"speculative first chunk: {args.speculative_first_chunk or 'the gateway default'}; "
                f"router scores in process: {args.score_in_process}; "
                f"gateway routes in process: {args.route_in_process}"
            )

            # 0. What one bare gRPC round trip costs here now (a health Check on the gateway's server): the
            # StartEpisode path has 5 round trips (client->gateway->embedding, ->router->scoring, ->policy), all
            # sequential unless the first chunk is speculative, so its overhead is about 5 of these plus the
            # observation checks, the scoring and the MLP.
            import grpc
            from grpc_health.v1 import health_pb2, health_pb2_grpc

            with grpc.insecure_channel(stack.targets["gateway"]) as channel:
                health = health_pb2_grpc.HealthStub(channel)
                request = health_pb2.HealthCheckRequest(service="att.v1.Gateway")
                for _ in range(args.warmup):
                    health.Check(request, timeout=5)
                hops = []
                for _ in range(args.episodes):
                    t = time.perf_counter()
                    health.Check(request, timeout=5)
                    hops.append(time.perf_counter() - t)
                    if args.idle_ms:
                        time.sleep(args.idle_ms / 1e3)
            print(
                f"bare gRPC round trip (health Check, {args.idle_ms:g} ms idle before each): {latency_line(hops)}"
            )

            # 1. StartEpisode overhead.
            latencies, stages = start_episode_latencies(
                client, obs, args.episodes, args.warmup, args.idle_ms / 1e3
            )
            p99 = percentile_ms(latencies, 99)
            print(
                f"StartEpisode (client round trip, Act with first chunk, {args.idle_ms:g} ms idle before each): "
                f"{latency_line(latencies)}"
                f"  -> target p99 <= 5 ms: {'met' if p99 <= 5.0 else 'NOT met'}"
            )
            for k, v in stages.items():
                print(f"  gateway stage {k:7s}: {latency_line(v)}")

            # 2. Step over a direct policy call.
            episode = client.start_episode(obs)
            direct.reset("direct")
            for _ in range(args.warmup):
                client.step(episode.episode_id, obs)
                direct.predict_chunk("direct", obs)
            step_lat, direct_lat = [], []
            for _ in range(args.steps):
                t = time.perf_counter()
                client.step(episode.episode_id, obs)
                step_lat.append(time.perf_counter() - t)
                t = time.perf_counter()
                direct.predict_chunk("direct", obs)
                direct_lat.append(time.perf_counter() - t)
            client.end_episode(episode.episode_id, True)
            print(f"Step via gateway:        {latency_line(step_lat)}")
            print(f"PredictChunk direct:     {latency_line(direct_lat)}")
            print(f"Step overhead (p50 diff): {(np.median(step_lat) - np.median(direct_lat)) * 1e3:.2f} ms")

            # 3. Concurrent episodes.
            errors: list[str] = []
            per_call: list[float] = []
            lock = threading.Lock()
            barrier = threading.Barrier(args.concurrency)

            def run_episode(i: int) -> None:
                local: list[float] = []
                try:
                    o = backbone.observation("act task", seed=i)
                    barrier.wait(timeout=60)
                    t = time.perf_counter()
                    s = client.start_episode(o)
                    local.append(time.perf_counter() - t)
                    if not s.acts:
                        raise RuntimeError(f"abstained: {s.reason}")
                    for _ in range(args.concurrent_steps):
                        t = time.perf_counter()
                        client.step(s.episode_id, o)
                        local.append(time.perf_counter() - t)
                    if not client.end_episode(s.episode_id, i % 2 == 0).recorded:
                        raise RuntimeError("not recorded")
                except Exception as exc:  # noqa: BLE001 - counted and printed
                    with lock:
                        errors.append(f"{type(exc).__name__}: {exc}")
                with lock:
                    per_call.extend(local)

            threads = [threading.Thread(target=run_episode, args=(i,)) for i in range(args.concurrency)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.perf_counter() - t0
            calls = args.concurrency * (2 + args.concurrent_steps)
            print(
                f"{args.concurrency} concurrent episodes x (Start + {args.concurrent_steps} Steps + End): "
                f"{len(errors)} errors, {wall:.2f} s wall, {calls / wall:.0f} calls/s; "
                f"Start/Step latency {latency_line(per_call)}"
            )
            for e in errors[:5]:
                print("  error:", e)
            return 1 if errors else 0
        finally:
            client.close()
            direct.close()
            stack.stop()


if __name__ == "__main__":
    sys.exit(main())
