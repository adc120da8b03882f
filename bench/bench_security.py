"""What the network boundary costs per episode: the whole chain on loopback (synthetic embedding and policy, real
scoring, router and gateway, all in this process) plaintext, with tokens only (over plaintext loopback), and with
mutual TLS + tokens (what `att certs` folders give a stack: ca.pem beside the server pair). Every hop of the chain (client -> gateway -> embedding, router -> scoring, policy) pays the variant.

Prints, per variant, the median and p90 of StartEpisode and of Step (an acting episode: one PredictChunk hop) and
their difference to plaintext; the variants run interleaved round by round, so load on the machine hits all alike.

    .venv/bin/python -m bench.bench_security [--rounds 5] [--episodes 40]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from att_wire.client import GatewayClient
from bench.common import percentile_ms
from detector import CalibrationBundle
from services.common.config import cache_dir
from services.common.security import SERVICE_TOKEN_ENV
from services.common.server import ServerConfig
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
)
from tools.certs import make_certificates
from tools.tokens import add_token

VARIANTS = ("plaintext", "tokens", "mtls+tokens")
TLS_FILES = {"tls_ca": "ca.pem", "tls_cert": "client.pem", "tls_key": "client.key"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=40, help="episodes per variant and round")
    args = parser.parse_args(argv)

    backbone = SyntheticBackbone()
    bundle = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    backbone.embeddings["act task"] = embeddings_by_decision(CalibrationBundle.load(bundle), backbone)[0]
    obs = backbone.observation("act task")
    with tempfile.TemporaryDirectory(prefix="bench-security-") as work:
        return run(args, backbone, bundle, obs, Path(work))


def run(args: argparse.Namespace, backbone: SyntheticBackbone, bundle: Path, obs: dict, work: Path) -> int:
    make_certificates(work / "mtls")
    tokens = work / "tokens.json"
    robot, service = add_token(tokens, "arm", "robot"), add_token(tokens, "services", "service")
    os.environ[SERVICE_TOKEN_ENV] = service

    chains, clients = {}, {}
    try:
        for variant in VARIANTS:
            tls_dir = work / "mtls" if variant == "mtls+tokens" else None
            server = ServerConfig(
                tls_dir=None if tls_dir is None else str(tls_dir),
                auth_tokens=None if variant == "plaintext" else str(tokens),
            )
            chains[variant] = start_chain(backbone, bundle, server=server)
            security = {} if variant == "plaintext" else {"token": robot}
            if tls_dir is not None:
                security |= {name: str(tls_dir / f) for name, f in TLS_FILES.items()}
            clients[variant] = GatewayClient(chains[variant].target, timeout_s=30, **security)
        starts: dict[str, list[float]] = {v: [] for v in VARIANTS}
        steps: dict[str, list[float]] = {v: [] for v in VARIANTS}
        for variant in VARIANTS:  # warm-up: connections, handshakes, first-call paths
            clients[variant].end_episode(clients[variant].start_episode(obs).episode_id, True)
        for _round in range(args.rounds):
            for variant in VARIANTS:
                client = clients[variant]
                for _ in range(args.episodes):
                    t = time.perf_counter()
                    start = client.start_episode(obs)
                    starts[variant].append(time.perf_counter() - t)
                    if start.decision != "act":
                        raise RuntimeError(f"{variant}: expected act, got {start.decision} ({start.reason})")
                    t = time.perf_counter()
                    client.step(start.episode_id, obs)
                    steps[variant].append(time.perf_counter() - t)
                    client.end_episode(start.episode_id, True)
    finally:
        for client in clients.values():
            client.close()
        for chain in chains.values():
            chain.stop()

    base_start, base_step = np.median(starts["plaintext"]), np.median(steps["plaintext"])
    print(
        f"{'variant':<14} {'StartEpisode p50':>17} {'p90':>9} {'vs plain':>9} {'Step p50':>10} {'p90':>9} {'vs plain':>9}"
    )
    for variant in VARIANTS:
        s, p = np.asarray(starts[variant]) * 1e3, np.asarray(steps[variant]) * 1e3
        print(
            f"{variant:<14} {np.median(s):14.2f} ms {percentile_ms(starts[variant], 90):6.2f} ms "
            f"{np.median(s) - base_start * 1e3:+6.2f} ms {np.median(p):7.2f} ms {percentile_ms(steps[variant], 90):6.2f} ms "
            f"{np.median(p) - base_step * 1e3:+6.2f} ms"
        )
    print(
        f"({args.rounds} rounds x {args.episodes} episodes per variant, interleaved; n={len(starts['plaintext'])})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
