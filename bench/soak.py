"""Load and soak: N robots in parallel, each looping StartEpisode -> Steps -> EndEpisode for a bounded time.

Against the stack `make up` runs (the default run dir's stack.json) when one runs and its gateway records
episodes (``--episode-store``); otherwise against a stack this starts itself as bench/faults.py does (free
ports, the campaign's bundle, on which episodes of its first instruction Act and are recorded), stopped at the
end. Each robot is a thread with its own GatewayClient; three in four episodes use observations that Act, one in
four one that abstains. (`make up`'s default bootstrap bundle routes these random frames to Think and then
Abstain, so against it few outcomes are recorded and StartEpisode includes a Think; the stack started here Acts.) Every EndEpisode answered recorded=true is counted as acknowledged; at the end the store's
records of this run (tag ``soak``) are counted: the two must be equal.

Prints per-RPC p50 / p99, errors by status code, acknowledged vs stored, and each service's RSS, threads and
open descriptors after the warm-up and at the end (RSS growth must stay under 10%); a progress line every
``--progress-s`` seconds on stderr; last, one JSON line with ``errors``, ``acknowledged``, ``stored``,
``rss_growth`` (by service, a fraction) and the rest. Exit code 1 when errors > 0, acknowledged != stored, or a
service's RSS grew 10% or more.

    .venv/bin/python -m bench.soak [--robots 64] [--minutes 10] [--steps 4] [--warmup-s 30] [--progress-s 10]
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import grpc

from att_wire.client import GatewayClient
from bench.common import percentile_ms
from bench.faults import (
    ABSTAIN_INSTRUCTION,
    observation,
    proc_counts,
    proc_rss_bytes,
    start_campaign,
    stop_campaign,
)
from services.gateway.store import EpisodeStore
from tools.stack import supervisor
from tools.stack.config import default_run_dir

RPCS = ("StartEpisode", "Step", "EndEpisode")
RSS_GROWTH_LIMIT = 0.10


class Tally:
    """Latencies by RPC, errors by status code, acknowledged episode ids; shared by the robot threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seconds: dict[str, list[float]] = {r: [] for r in RPCS}
        self.errors: Counter[str] = Counter()
        self.acked: list[str] = []
        self.episodes = 0
        self.measuring = False

    def call(self, rpc: str, fn: Any) -> Any:
        started = time.perf_counter()
        try:
            answer = fn()
        except grpc.RpcError as exc:
            with self.lock:
                self.errors[exc.code().name] += 1
            return None
        elapsed = time.perf_counter() - started
        with self.lock:
            if self.measuring:
                self.seconds[rpc].append(elapsed)
        return answer


def robot(
    target: str,
    tally: Tally,
    observations: Sequence[dict[str, Any]],
    steps: int,
    tag: str,
    until: float,
    seed: int,
) -> None:
    rng = random.Random(seed)
    with GatewayClient(target, timeout_s=60) as client:
        while time.monotonic() < until:
            obs = observations[rng.randrange(len(observations))]
            start = tally.call("StartEpisode", lambda o=obs: client.start_episode(o, tags={"soak": tag}))
            if start is None:
                continue
            if start.acts:
                for _ in range(steps):
                    if tally.call("Step", lambda s=start, o=obs: client.step(s.episode_id, o)) is None:
                        break
            end = tally.call(
                "EndEpisode", lambda s=start: client.end_episode(s.episode_id, success=rng.random() < 0.5)
            )
            with tally.lock:
                tally.episodes += 1
                if end is not None and end.recorded:
                    tally.acked.append(start.episode_id)


def snapshot(pids: dict[str, int]) -> dict[str, dict[str, int]]:
    out = {}
    for name, pid in pids.items():
        threads, fds = proc_counts(pid)
        out[name] = {"rss_bytes": proc_rss_bytes(pid), "threads": threads, "fds": fds}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", type=int, default=64, help="robots (threads) in parallel")
    parser.add_argument("--minutes", type=float, default=10.0, help="how long they loop, after the warm-up")
    parser.add_argument("--steps", type=int, default=4, help="Steps per acting episode")
    parser.add_argument("--warmup-s", type=float, default=30.0, help="load before the first measurement")
    parser.add_argument("--progress-s", type=float, default=10.0, help="seconds between progress lines")
    args = parser.parse_args(argv)
    if args.robots < 1 or args.minutes <= 0 or args.steps < 0:
        parser.error("--robots >= 1, --minutes > 0 and --steps >= 0")

    campaign = None
    running = supervisor.running_services(default_run_dir())
    store_dir = ""
    if running:
        gateway = next(p for p in running if p.name == "gateway")
        store_dir = next((a.split("=", 1)[1] for a in gateway.argv if a.startswith("--episode-store=")), "")
    if running and store_dir:
        which = f"the running `make up` stack ({default_run_dir()})"
        pids = {p.name: p.pid for p in running}
        target = f"127.0.0.1:{gateway.port}"
        with GatewayClient(target, timeout_s=60) as client:
            info = client.backbone_info()
        acting = [observation(info, seed) for seed in range(8)]
    else:
        if running:
            print(
                "[soak] the running stack records no episodes (no --episode-store): starting one",
                file=sys.stderr,
            )
        run_dir = Path(tempfile.mkdtemp(prefix="att-soak-"))
        campaign = start_campaign(run_dir, progress=True, mount=False)
        which = f"a stack started by bench/soak.py (run dir {run_dir})"
        pids = {p.name: p.pid for p in supervisor.read_state(campaign.run_dir)}
        target = campaign.target("gateway")
        store_dir = str(campaign.fs.store)
        info = campaign.info
        acting = [observation(info, seed) for seed in campaign.acting_seeds]
    observations = acting * 3 + [observation(info, 9000 + i, ABSTAIN_INSTRUCTION) for i in range(len(acting))]
    tag = f"soak-{int(time.time())}"
    tally = Tally()
    started = time.monotonic()
    until = started + args.warmup_s + args.minutes * 60
    print(
        f"[soak] {args.robots} robots for {args.warmup_s:g}s warm-up + {args.minutes:g} min against {which}",
        file=sys.stderr,
    )
    threads = [
        threading.Thread(
            target=robot, args=(target, tally, observations, args.steps, tag, until, i), daemon=True
        )
        for i in range(args.robots)
    ]
    try:
        for t in threads:
            t.start()
        time.sleep(args.warmup_s)
        first = snapshot(pids)
        with tally.lock:
            tally.measuring = True
        next_line = time.monotonic() + args.progress_s
        while any(t.is_alive() for t in threads):
            time.sleep(0.5)
            if time.monotonic() >= next_line:
                next_line += args.progress_s
                with tally.lock:
                    n = {r: len(v) for r, v in tally.seconds.items()}
                    line = (
                        f"[soak] {time.monotonic() - started:5.0f}s episodes {tally.episodes} "
                        f"start {n['StartEpisode']} step {n['Step']} end {n['EndEpisode']} "
                        f"acknowledged {len(tally.acked)} errors {dict(tally.errors) or 0}"
                    )
                print(line, file=sys.stderr, flush=True)
        for t in threads:
            t.join()
        last = snapshot(pids)
        stored = sum(1 for r in EpisodeStore(store_dir).records() if r.get("tags", {}).get("soak") == tag)
    finally:
        if campaign is not None:
            stop_campaign(campaign)
            shutil.rmtree(campaign.run_dir.parent, ignore_errors=True)

    growth = {n: last[n]["rss_bytes"] / first[n]["rss_bytes"] - 1 for n in pids}
    acknowledged = len(tally.acked)
    print(
        f"soak: {args.robots} robots, {args.minutes:g} min after a {args.warmup_s:g}s warm-up, {args.steps} Steps per acting episode, against {which}"
    )
    print(f"{'rpc':<14}{'n':>8}{'p50 ms':>10}{'p99 ms':>10}")
    for rpc in RPCS:
        v = tally.seconds[rpc]
        print(f"{rpc:<14}{len(v):>8}{percentile_ms(v, 50):>10.1f}{percentile_ms(v, 99):>10.1f}")
    print(f"episodes {tally.episodes}; errors by status code: {dict(tally.errors) or 'none'}")
    print(
        f"acknowledged (recorded=true) {acknowledged}, stored {stored}: {'equal' if acknowledged == stored else 'DIFFERENT'}"
    )
    print(f"{'service':<11}{'RSS MiB start':>14}{'end':>8}{'growth':>8}{'threads':>12}{'fds':>10}")
    for n in pids:
        a, b = first[n], last[n]
        print(
            f"{n:<11}{a['rss_bytes'] / 2**20:>14.1f}{b['rss_bytes'] / 2**20:>8.1f}{growth[n]:>8.1%}"
            f"{a['threads']:>6}->{b['threads']:<5}{a['fds']:>5}->{b['fds']:<4}"
        )
    ok = not tally.errors and acknowledged == stored and all(g < RSS_GROWTH_LIMIT for g in growth.values())
    summary = {
        "robots": args.robots,
        "minutes": args.minutes,
        "stack": "make up" if campaign is None else "own",
        "episodes": tally.episodes,
        "rpc": {
            r: {
                "n": len(v),
                "p50_ms": round(percentile_ms(v, 50), 2),
                "p99_ms": round(percentile_ms(v, 99), 2),
            }
            for r, v in tally.seconds.items()
        },
        "errors": dict(tally.errors),
        "acknowledged": acknowledged,
        "stored": stored,
        "rss_growth": {n: round(g, 4) for n, g in growth.items()},
        "threads": {n: [first[n]["threads"], last[n]["threads"]] for n in pids},
        "fds": {n: [first[n]["fds"], last[n]["fds"]] for n in pids},
        "ok": ok,
    }
    print(json.dumps(summary))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
