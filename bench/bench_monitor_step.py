"""Step with and without the run-time monitor, through the real gateway on loopback (its +1 ms target).

One synthetic chain (synthetic embedding and policy services that answer in microseconds, the real scoring and
router services on a synthetic bundle, all threads of this process on 127.0.0.1), and two real gateways in
front of it: one plain, one with ``--monitor-bundle`` (the same bundle with a monitor folded in, on_alarm log
so that no episode ends early). Each round starts an episode on both and then interleaves their Steps, A then
B, so both see the same machine state; the Steps' client-side latencies are compared by p50 and p99.

    .venv/bin/python -m bench.bench_monitor_step [--episodes 20] [--steps 50]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from att_wire.client import GatewayClient
from bench.common import percentile_ms
from services.common.config import cache_dir
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import build_gateway_server
from services.gateway.settings import GatewaySettings
from testing.synthetic import (
    SyntheticBackbone,
    bundle_with_monitor,
    cached_synthetic_bundle,
    embeddings_by_decision,
    monitor_around,
    start_chain,
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=50)
    args = parser.parse_args()
    from detector import CalibrationBundle

    backbone = SyntheticBackbone()
    bundle_path = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    backbone.embeddings["act task"] = embeddings_by_decision(CalibrationBundle.load(bundle_path), backbone)[0]
    z_vis, z_text = backbone.embedding_of("act task")
    with tempfile.TemporaryDirectory() as tmp:
        monitored = bundle_with_monitor(bundle_path, monitor_around(z_vis, z_text), Path(tmp) / "monitored")
        chain = start_chain(backbone, bundle_path)
        base = chain.gateway
        options = {
            "embedding_target": chain.embedding.target,
            "router_target": f"127.0.0.1:{chain.router.port}",
            "policy_target": chain.policy.target,
            "scoring_target": f"127.0.0.1:{chain.scoring.port}",
            "startup_timeout_s": 60.0,
        }
        watched = build_gateway_server(
            GatewayServiceConfig(
                **options, monitor_bundle=str(monitored), settings=GatewaySettings(on_alarm="log")
            )
        )
        plain = GatewayClient(f"127.0.0.1:{base.port}", timeout_s=10.0)
        with_monitor = GatewayClient(f"127.0.0.1:{watched.port}", timeout_s=10.0)
        obs = backbone.observation("act task")
        latencies: dict[str, list[float]] = {"without": [], "with": []}
        alarms = 0
        try:
            for _ in range(args.episodes):
                a = plain.start_episode(obs)
                b = with_monitor.start_episode(obs)
                for _ in range(args.steps):
                    for name, client, episode in (("without", plain, a), ("with", with_monitor, b)):
                        t0 = time.perf_counter()
                        client.step(episode.episode_id, obs)
                        latencies[name].append(time.perf_counter() - t0)
                plain.end_episode(a.episode_id, success=True)
                with_monitor.end_episode(b.episode_id, success=True)
            alarms = int(sum(ep.watch.alarms for ep in watched.gateway.table.episodes() if ep.watch))
        finally:
            plain.close()
            with_monitor.close()
            watched.stop()
            chain.stop()

    def ms(name: str, q: float) -> float:
        return round(percentile_ms(latencies[name], q), 3)

    print(
        json.dumps(
            {
                "steps_each": len(latencies["with"]),
                "step_without_monitor_ms": {"p50": ms("without", 50), "p99": ms("without", 99)},
                "step_with_monitor_ms": {"p50": ms("with", 50), "p99": ms("with", 99)},
                "p50_added_ms": round(ms("with", 50) - ms("without", 50), 3),
                "alarms": alarms,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
