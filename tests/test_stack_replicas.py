"""`att stack up --replicas embedding=2,policy=2`: replicas on consecutive ports, the gateway given the target
lists, status / down / restart over replicas; and, on real processes, one policy replica killed mid-run."""

from __future__ import annotations

import os
import signal
import urllib.request
from typing import Any

import pytest

from tools.stack import supervisor
from tools.stack.cli import config_from_args, register
from tools.stack.config import (
    SERVICE_NAMES,
    Artifacts,
    StackConfig,
    StackError,
    parse_replicas,
    parse_service_options,
    replica_ports,
    replica_targets,
    resolve_ports,
    service_config,
)

ARTIFACTS = Artifacts("ckpt", "bundle", "configured")


def _stack_args(argv: list[str]) -> Any:
    import argparse

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["stack", *argv])


def test_replicas_flag_parses_and_bad_ones_are_refused():
    config = config_from_args(
        _stack_args(["up", "--topology", "separate", "--replicas", "embedding=2,policy=3"])
    )
    assert config.replicas == {"embedding": 2, "policy": 3}
    for bad in ("gateway=2", "policy", "policy=two"):
        with pytest.raises(ValueError, match="replicas"):
            parse_replicas(bad)
    with pytest.raises(ValueError, match=r"replicas\['policy'\]"):
        StackConfig(topology="separate", replicas={"policy": 0})
    # the shared topology (the default) has no policy process: its policy replicas are embedding replicas
    with pytest.raises(ValueError, match="policy has no process of its own in the shared topology"):
        StackConfig(replicas={"policy": 2})
    with pytest.raises(ValueError, match="cannot be replicated"):
        StackConfig(replicas={"scoring": 2})


def test_replicas_take_consecutive_ports_and_the_gateway_gets_the_lists():
    config = StackConfig(topology="separate", replicas={"embedding": 2, "policy": 2})
    ports, metrics = resolve_ports(config)
    extra = replica_ports(config, ports, metrics)
    assert extra == {"embedding-2": (50056, 9106), "policy-2": (50057, 9107)}
    targets = {s: replica_targets(config, s, ports, extra) for s in ("embedding", "policy")}
    assert targets == {
        "embedding": "127.0.0.1:50052,127.0.0.1:50056",
        "policy": "127.0.0.1:50055,127.0.0.1:50057",
    }
    gateway = service_config(
        "gateway", config, ports, metrics, ARTIFACTS, parse_service_options("gateway", []), targets=targets
    )
    assert gateway.policy_target == targets["policy"] and gateway.embedding_target == targets["embedding"]
    # the config a replica's process rebuilds from its argv is the same one on its own ports
    replica = service_config(
        "policy",
        config,
        ports | {"policy": 50057},
        metrics | {"policy": 9107},
        ARTIFACTS,
        parse_service_options("policy", []),
        targets=targets,
    )
    assert (replica.server.port, replica.server.metrics_port) == (50057, 9107)


def test_in_the_shared_topology_embedding_replicas_serve_policy_as_one_pool():
    config = StackConfig(replicas={"embedding": 2})
    ports, metrics = resolve_ports(config)
    extra = replica_ports(config, ports, metrics)
    assert list(extra) == ["embedding-2"]
    targets = {s: replica_targets(config, s, ports, extra) for s in ("embedding", "policy")}
    gateway = service_config(
        "gateway", config, ports, metrics, ARTIFACTS, parse_service_options("gateway", []), targets=targets
    )
    # equal lists: the gateway keeps one pool, so an episode's chunks run where it was embedded
    assert gateway.policy_target == gateway.embedding_target == "127.0.0.1:50052,127.0.0.1:50056"


def test_a_busy_replica_port_is_reported_before_anything_starts(tmp_path, monkeypatch):
    config = StackConfig(run_dir=str(tmp_path), topology="separate", replicas={"policy": 2})
    monkeypatch.setattr(supervisor, "port_in_use", lambda host, port: port == 50056)
    with pytest.raises(StackError, match="policy-2 port 127.0.0.1:50056 is already in use"):
        supervisor.stack_up(config, progress=False)


def test_the_scrape_config_lists_every_replica(tmp_path):
    metrics = {name: 9101 + i for i, name in enumerate(SERVICE_NAMES)}
    text = supervisor.write_prometheus_config(tmp_path, "127.0.0.1", metrics, {"policy-2": 9107}).read_text()
    assert '"127.0.0.1:9107"' in text and "replica: policy-2" in text


# ---- on real processes -------------------------------------------------------------------------------------------


def predict_chunks(metrics_port: int) -> float:
    """PredictChunk calls a policy replica handled, from its metrics endpoint."""
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as page:  # noqa: S310
        text = page.read().decode()
    return sum(
        float(line.rpartition(" ")[2])
        for line in text.splitlines()
        if line.startswith("grpc_server_handled_total{") and 'grpc_method="PredictChunk"' in line
    )


@pytest.mark.slow
def test_a_killed_policy_replica_moves_its_episodes_and_new_ones_go_to_the_live_one(tmp_path):
    from att_wire.client import GatewayClient
    from bench import faults
    from tools.stack.artifacts import resolve_checkpoint

    checkpoint = resolve_checkpoint(StackConfig())
    config = StackConfig(
        run_dir=str(tmp_path / "run"),
        ports=dict.fromkeys(SERVICE_NAMES, 0),
        metrics_ports=dict.fromkeys(SERVICE_NAMES, 0),
        checkpoint=checkpoint,
        bundle=str(faults.fault_bundle(checkpoint)),
        topology="separate",
        replicas={"embedding": 2, "policy": 2},
        startup_timeout_s=600,
        stop_grace_s=10,
    )
    up = supervisor.stack_up(config, progress=False)
    try:
        names = [p.name for p in up.services]
        assert names == [*SERVICE_NAMES, "embedding-2", "policy-2"]
        policies = [up.by_name("policy"), up.by_name("policy-2")]
        with GatewayClient(up.target("gateway"), timeout_s=60) as client:
            info = client.backbone_info()
            acting: list[tuple[str, dict]] = []
            for seed in range(40):  # the tiny backbone's random weights: find observations that Act
                obs = faults.observation(info, seed)
                start = client.start_episode(obs)
                if start.acts:
                    acting.append((start.episode_id, obs))
                else:
                    client.end_episode(start.episode_id, success=False)
                if len(acting) == 4:
                    break
            assert len(acting) >= 2, "no acting episodes on the faults bundle"
            for episode_id, obs in acting:
                client.step(episode_id, obs)
            before = [predict_chunks(p.metrics_port) for p in policies]
            assert min(before) > 0, f"PredictChunk per policy replica: {before} (not spread)"

            os.kill(policies[1].pid, signal.SIGKILL)  # mid-run: its episodes are open
            for episode_id, obs in acting:  # every Step answers: moved episodes on the live replica
                assert client.step(episode_id, obs).shape[1] == info["action_dim"]
            fresh = None
            for seed in range(40, 80):
                start = client.start_episode(faults.observation(info, seed))
                if start.acts:
                    fresh = start.episode_id
                    break
                client.end_episode(start.episode_id, success=False)
            after = predict_chunks(policies[0].metrics_port)
            # every Step after the kill, and the new episode's first chunk, on the live replica
            assert after - before[0] == len(acting) + (fresh is not None)
            for episode_id, _obs in acting:
                client.end_episode(episode_id, success=True)

        rows = {r["name"]: r for r in supervisor.stack_status(up.run_dir)}
        assert rows["policy-2"]["health"] == "STOPPED" and rows["policy"]["health"] == "SERVING"
        restarted = supervisor.restart_service("policy-2", up.run_dir, grace_s=10, timeout_s=300)
        assert restarted.port == policies[1].port
        rows = {r["name"]: r for r in supervisor.stack_status(up.run_dir)}
        assert all(r["health"] == "SERVING" for r in rows.values())
    finally:
        stopped = supervisor.stack_down(up.run_dir, grace_s=10)
    assert {p.name for p in stopped} == {*SERVICE_NAMES, "embedding-2", "policy-2"}
    assert not (up.run_dir / "stack.json").exists()
