"""The local stack (`att stack up|down|status`): real service processes (four in the default shared topology, five
separate) on free ports in a temp run dir."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from att_wire.options import add_dataclass_arguments, dataclass_from_args, to_argv
from services.common.config import cache_dir
from tools.stack import supervisor
from tools.stack.artifacts import resolve_bundle, resolve_checkpoint
from tools.stack.cli import config_from_args, register, serve_config
from tools.stack.config import (
    DEFAULT_METRICS_PORTS,
    DEFAULT_PORTS,
    SERVICE_NAMES,
    Artifacts,
    StackConfig,
    StackError,
    parse_service_options,
    resolve_ports,
    service_config,
)
from tools.stack.supervisor import service_argv

FREE = {name: 0 for name in SERVICE_NAMES}


def all_free(run_dir: Path, **kw: object) -> StackConfig:
    return StackConfig(run_dir=str(run_dir), ports=dict(FREE), metrics_ports=dict(FREE), **kw)  # type: ignore[arg-type]


# ---- configuration, no processes -----------------------------------------------------------------------------


def test_ports_default_then_env_then_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in SERVICE_NAMES:
        monkeypatch.delenv(f"ATT_{name.upper()}_PORT", raising=False)
        monkeypatch.delenv(f"ATT_{name.upper()}_METRICS_PORT", raising=False)
    ports, metrics = resolve_ports(StackConfig())
    assert ports == DEFAULT_PORTS and metrics == DEFAULT_METRICS_PORTS
    assert ports == {"gateway": 50051, "embedding": 50052, "scoring": 50053, "router": 50054, "policy": 50055}
    assert list(metrics.values()) == [9101, 9102, 9103, 9104, 9105]
    monkeypatch.setenv("ATT_ROUTER_PORT", "6054")
    monkeypatch.setenv("ATT_SCORING_METRICS_PORT", "7103")
    ports, metrics = resolve_ports(StackConfig(ports={"gateway": 6051}))
    assert ports["router"] == 6054 and metrics["scoring"] == 7103 and ports["gateway"] == 6051
    # A flag beats the environment.
    ports, _ = resolve_ports(StackConfig(ports={"router": 6999}))
    assert ports["router"] == 6999
    monkeypatch.setenv("ATT_POLICY_PORT", "fifty")
    with pytest.raises(ValueError, match="ATT_POLICY_PORT"):
        resolve_ports(StackConfig())


def test_port_zero_becomes_distinct_free_ports_and_duplicates_are_refused() -> None:
    ports, metrics = resolve_ports(StackConfig(ports=dict(FREE), metrics_ports=dict(FREE)))
    chosen = list(ports.values()) + list(metrics.values())
    assert 0 not in chosen and len(set(chosen)) == 10
    with pytest.raises(StackError, match="also used by"):
        resolve_ports(StackConfig(ports={"gateway": 6100, "router": 6100}))
    with pytest.raises(ValueError, match="ports: unknown service 'gatewy'"):
        StackConfig(ports={"gatewy": 1})
    with pytest.raises(ValueError, match=r"metrics_ports\['policy'\]"):
        StackConfig(metrics_ports={"policy": 70000})


def parse_service_flags(name: str, argv: list[str]) -> object:
    """Parses the stack's flags with the service's own config dataclass, as its __main__ does."""
    import importlib

    module = importlib.import_module(f"services.{name}.server")
    cls = getattr(module, f"{name.capitalize()}ServiceConfig")
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, cls)
    return dataclass_from_args(cls, parser.parse_args(argv))


def test_every_service_accepts_the_flags_the_stack_passes(tmp_path: Path) -> None:
    config = StackConfig(
        run_dir=str(tmp_path), extra_args={"gateway": ["--episode-ttl-s", "30"]}, topology="separate"
    )
    ports = {n: 7000 + i for i, n in enumerate(SERVICE_NAMES)}
    metrics = {n: 8000 + i for i, n in enumerate(SERVICE_NAMES)}
    artifacts = Artifacts(
        checkpoint=str(tmp_path / "ckpt"), bundle=str(tmp_path / "bundle"), bundle_kind="bootstrap"
    )
    parsed = {}
    for name in SERVICE_NAMES:
        options = parse_service_options(name, config.extra_args.get(name, ()))
        built = service_config(name, config, ports, metrics, artifacts, options)
        argv = service_argv(config.python, name, built)
        assert argv[1:3] == ["-m", f"services.{name}"]
        parsed[name] = cfg = parse_service_flags(name, argv[3:])
        assert cfg == built  # the child rebuilds the very configuration the stack built
        assert cfg.server.port == ports[name] and cfg.server.metrics_port == metrics[name]  # type: ignore[attr-defined]
        assert cfg.server.host == "127.0.0.1"  # type: ignore[attr-defined]
    gateway = parsed["gateway"]
    assert gateway.embedding_target == f"127.0.0.1:{ports['embedding']}"  # type: ignore[attr-defined]
    assert gateway.router_target == f"127.0.0.1:{ports['router']}"  # type: ignore[attr-defined]
    assert gateway.policy_target == f"127.0.0.1:{ports['policy']}"  # type: ignore[attr-defined]
    assert gateway.settings.episode_ttl_s == 30  # type: ignore[attr-defined]
    assert gateway.episode_store == str(tmp_path / "episodes")  # type: ignore[attr-defined]
    assert parsed["router"].scoring_target == f"127.0.0.1:{ports['scoring']}"  # type: ignore[attr-defined]
    assert parsed["scoring"].bundle == parsed["router"].bundle == artifacts.bundle  # type: ignore[attr-defined]
    # The gateway gets the bundle too, used only with --route-in-process true.
    assert gateway.bundle == artifacts.bundle and not gateway.route_in_process  # type: ignore[attr-defined]
    for name in ("embedding", "policy"):
        assert parsed[name].backbone.checkpoint == artifacts.checkpoint  # type: ignore[attr-defined]
        assert parsed[name].backbone.num_threads == 1  # type: ignore[attr-defined]
    assert parsed["policy"].backend == "lerobot"  # type: ignore[attr-defined]
    assert not parsed["embedding"].serve_policy  # type: ignore[attr-defined]


def test_the_shared_topology_serves_policy_from_the_embedding_process(tmp_path: Path) -> None:
    config = StackConfig(run_dir=str(tmp_path))
    assert config.topology == "shared"
    assert config.processes == ("gateway", "embedding", "scoring", "router")
    ports = {n: 7000 + i for i, n in enumerate(SERVICE_NAMES)}
    artifacts = Artifacts(checkpoint="ckpt", bundle=str(tmp_path / "bundle"), bundle_kind="configured")

    def built(name: str) -> Any:
        cfg = service_config(name, config, ports, ports, artifacts, parse_service_options(name, []))
        assert parse_service_flags(name, service_argv(config.python, name, cfg)[3:]) == cfg
        return cfg

    assert built("embedding").serve_policy
    assert built("gateway").policy_target == f"127.0.0.1:{ports['embedding']}"
    with pytest.raises(ValueError, match="topology: must be one of shared, separate"):
        StackConfig(topology="both")
    # A policy option has no process to go to: refused before anything starts, saying what to do.
    with pytest.raises(StackError, match="policy: .*shared topology.*--topology separate"):
        supervisor.stack_up(all_free(tmp_path, extra_args={"policy": ["--chunk-length=4"]}), progress=False)
    assert not (tmp_path / "stack.json").exists()
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["stack", "up", "--run-dir", str(tmp_path), "--topology", "separate"])
    assert config_from_args(args).processes == SERVICE_NAMES


def test_service_options_override_the_wiring_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    flags = [
        "--service-arg",
        "gateway=--route-in-process=true",
        "--service-arg",
        "gateway=--server-host=0.0.0.0",
    ]
    config = config_from_args(parser.parse_args(["stack", "up", "--run-dir", str(tmp_path), *flags]))
    assert config.extra_args == {"gateway": ["--route-in-process=true", "--server-host=0.0.0.0"]}
    ports = {n: 7000 + i for i, n in enumerate(SERVICE_NAMES)}
    artifacts = Artifacts(checkpoint="ckpt", bundle=str(tmp_path / "bundle"), bundle_kind="configured")
    options = parse_service_options("gateway", config.extra_args["gateway"])
    gateway = service_config("gateway", config, ports, ports, artifacts, options)
    assert gateway.route_in_process and gateway.bundle == artifacts.bundle
    assert gateway.server.host == "0.0.0.0" and gateway.server.port == ports["gateway"]
    # The gateway's own default of server threads survives the stack's wiring of its server.
    assert gateway.server.max_workers == parse_service_flags("gateway", []).server.max_workers  # type: ignore[attr-defined]
    with pytest.raises(
        StackError, match="gateway: argument --episode-ttl-s: --episode-ttl-s: could not convert"
    ):
        parse_service_options("gateway", ["--episode-ttl-s", "soon"])
    with pytest.raises(StackError, match="router: unrecognized arguments: --no-such-flag"):
        parse_service_options("router", ["--no-such-flag"])
    # A check of the service's configuration names the service and the field.
    with pytest.raises(StackError, match="policy: backend: must be one of"):
        service_config(
            "policy", config, ports, ports, artifacts, parse_service_options("policy", ["--backend=x"])
        )
    # stack_up refuses a bad option before anything starts.
    with pytest.raises(StackError, match="scoring: argument --max-batch"):
        supervisor.stack_up(
            all_free(tmp_path, extra_args={"scoring": ["--max-batch", "many"]}), progress=False
        )
    assert not (tmp_path / "stack.json").exists() and not (tmp_path / "logs").exists()


def test_serve_fills_in_stack_defaults_but_keeps_given_flags(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ATT_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("ATT_GATEWAY_PORT", "6061")
    cfg = serve_config("gateway", ["--router-target=router:1", "--server-host", "0.0.0.0"])
    assert parse_service_flags("gateway", to_argv(cfg)) == cfg  # what `att serve` runs the service with
    assert cfg.server.port == 6061 and cfg.server.metrics_port == DEFAULT_METRICS_PORTS["gateway"]
    assert cfg.server.host == "0.0.0.0" and cfg.router_target == "router:1"
    assert cfg.policy_target == f"127.0.0.1:{DEFAULT_PORTS['embedding']}"  # the shared topology
    assert cfg.bundle == ""  # routing through the router: no bundle to build
    # A given bundle is used as is: nothing is built.
    bundle = tmp_path / "given-bundle"
    assert serve_config("scoring", ["--bundle", str(bundle)]).bundle == str(bundle)
    cfg = serve_config("gateway", ["--route-in-process", "yes", "--bundle", str(bundle)])
    assert cfg.route_in_process and cfg.bundle == str(bundle)
    # A gateway that routes in process is given the stack's bundle (here ATT_BUNDLE's), as the router is.
    bundle.mkdir()
    monkeypatch.setenv("ATT_BUNDLE", str(bundle))
    cfg = serve_config("gateway", ["--route-in-process=true"])
    assert cfg.route_in_process and cfg.bundle == str(bundle)
    # The last --route-in-process wins, as in the service's own parser: then no bundle is given.
    cfg = serve_config("gateway", ["--route-in-process=true", "--route-in-process", "false"])
    assert not cfg.route_in_process and cfg.bundle == ""
    assert not (tmp_path / "bootstrap").exists()
    with pytest.raises(
        StackError, match="gateway: argument --route-in-process: --route-in-process: expected"
    ):
        serve_config("gateway", ["--route-in-process=perhaps"])


def test_a_checkpoint_without_a_bundle_starts_in_collection_mode(tmp_path: Path) -> None:
    assert resolve_bundle(StackConfig(checkpoint=str(tmp_path)), str(tmp_path)) == ("", "collection")
    config = StackConfig(checkpoint=str(tmp_path), bundle_root=str(tmp_path / "reg"))
    ports = {n: 1000 + i for i, n in enumerate(SERVICE_NAMES)}
    artifacts = Artifacts(str(tmp_path), "", "collection")
    for name in ("scoring", "router", "gateway"):
        built = service_config(name, config, ports, ports, artifacts, parse_service_options(name, []))
        assert built.bundle == "" and built.bundle_root == str((tmp_path / "reg").resolve())
    with pytest.raises(ValueError, match="checkpoint: .* does not exist"):
        StackConfig(checkpoint=str(tmp_path / "missing"))
    assert StackConfig(checkpoint="lerobot/smolvla_base").checkpoint == "lerobot/smolvla_base"  # a hub id


def test_a_busy_port_is_reported_before_anything_starts(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        config = all_free(tmp_path)
        config.ports["router"] = port
        with pytest.raises(
            StackError, match=rf"router port 127\.0\.0\.1:{port} is already in use.*ATT_ROUTER_PORT"
        ):
            supervisor.stack_up(config)
    assert not (tmp_path / "stack.json").exists() and not (tmp_path / "logs").exists()


def test_status_and_down_without_a_stack(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert supervisor.stack_status(tmp_path) == []
    assert supervisor.stack_down(tmp_path) == []
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["stack", "status", "--run-dir", str(tmp_path)])
    assert args.func(args) == 1
    assert "no stack recorded" in capsys.readouterr().out


def test_a_recycled_pid_is_not_ours(tmp_path: Path) -> None:
    # stack.json naming this very test process (not a services.* module) must never be signalled.
    record = supervisor.ServiceProcess("gateway", os.getpid(), 1, 2, str(tmp_path / "log"), ["python"])
    (tmp_path / "stack.json").write_text(json.dumps({"services": [record.__dict__], "host": "127.0.0.1"}))
    assert supervisor.running_services(tmp_path) == []
    assert supervisor.stack_down(tmp_path, grace_s=0.1) == []
    assert not (tmp_path / "stack.json").exists()


# ---- the real thing --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def artifacts() -> Artifacts:
    """The offline tiny checkpoint and the cached bootstrap bundle (built on first use: a few minutes), even in a
    checkout where `make demo` has left its bundle (which the stack would prefer)."""
    from tools.bootstrap import bootstrap_bundle

    checkpoint = resolve_checkpoint(StackConfig())
    bundle = bootstrap_bundle(Path(checkpoint), cache_dir(), device="cpu", progress=False)
    return Artifacts(checkpoint, str(bundle), "bootstrap")


def test_the_demo_bundle_is_preferred_over_the_bootstrap(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ATT_CACHE_DIR", str(tmp_path))
    demo = tmp_path / "demo" / "bundle"
    demo.mkdir(parents=True)
    (demo / "manifest.json").write_text("{}")
    assert resolve_bundle(StackConfig(), "unused-checkpoint") == (str(demo), "demo")
    given = tmp_path / "given"
    given.mkdir()
    assert resolve_bundle(StackConfig(bundle=str(given)), "") == (str(given), "configured")


def pids_alive(pids: list[int]) -> list[int]:
    return [pid for pid in pids if supervisor._pid_alive(pid)]


@pytest.fixture
def started_pids(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Pids of every process the stack starts during the test (its own records are gone after a failure)."""
    pids: list[int] = []
    original = supervisor._start_process

    def recording(*args: object, **kwargs: object) -> supervisor.ServiceProcess:
        proc = original(*args, **kwargs)  # type: ignore[arg-type]
        pids.append(proc.pid)
        return proc

    monkeypatch.setattr(supervisor, "_start_process", recording)
    return pids


@pytest.fixture
def up(tmp_path: Path, artifacts: Artifacts) -> Iterator[supervisor.Stack]:
    config = all_free(tmp_path / "run", bundle=artifacts.bundle, startup_timeout_s=600, stop_grace_s=20)
    running = supervisor.stack_up(config, progress=False)
    try:
        yield running
    finally:
        supervisor.stop_processes(running.services, 5)


@pytest.mark.slow
def test_bootstrap_bundle_says_it_is_a_bootstrap(artifacts: Artifacts) -> None:
    from detector import CalibrationBundle
    from tools.bootstrap import BOOTSTRAP_NOTE

    bundle = CalibrationBundle.load(artifacts.bundle)
    assert bundle.manifest["calibration"] == BOOTSTRAP_NOTE == "bootstrap: labelled by source, not by outcome"
    info = bundle.manifest["bootstrap"]
    assert (
        info["act_rows"] > 0
        and info["abstain_rows"] > 0
        and info["rows"] == info["act_rows"] + info["abstain_rows"]
    )
    dataset = np.load(Path(artifacts.bundle).parent / "dataset.npz", allow_pickle=False)
    variants, outcome = dataset["variant"], dataset["outcome"]
    assert set(variants[outcome == 1]) == {"base"} and set(variants[outcome == 0]) == {"swap", "task"}
    assert bundle.backbone_id.startswith("smolvla:")


@pytest.mark.slow
def test_stack_up_serves_an_episode_and_down_leaves_no_process(up: supervisor.Stack) -> None:
    from att_wire.client import GatewayClient

    run_dir = up.run_dir
    state = json.loads((run_dir / "stack.json").read_text())
    # The shared topology: four processes, Policy served by the embedding process.
    assert [s["name"] for s in state["services"]] == ["gateway", "embedding", "scoring", "router"]
    assert state["topology"] == "shared" and up.target("policy") == up.target("embedding")
    for proc in up.services:
        assert (run_dir / f"{proc.name}.pid").read_text().strip() == str(proc.pid)
        assert Path(proc.log).is_file() and proc.port != DEFAULT_PORTS[proc.name]
        assert supervisor.health_status(f"127.0.0.1:{proc.port}") == "SERVING"
    rows = supervisor.stack_status(run_dir)
    assert [r["health"] for r in rows] == ["SERVING"] * 4
    with pytest.raises(StackError, match="policy is served by the embedding process.*restart embedding"):
        supervisor.restart_service("policy", run_dir)
    # The run dir's scrape config for this stack passes promtool and points at the chosen metrics ports.
    import subprocess

    check = subprocess.run(
        ["promtool", "check", "config", str(run_dir / "prometheus.yml")], capture_output=True, text=True
    )
    assert check.returncode == 0, check.stdout + check.stderr
    scrape = (run_dir / "prometheus.yml").read_text()
    assert all(f"127.0.0.1:{p.metrics_port}" in scrape for p in up.services)
    text = supervisor.describe(up)
    assert "bootstrap bundle" in text and up.target("gateway") in text and "served by embedding" in text

    # Metrics endpoints answer on the chosen ports.
    import urllib.request

    with urllib.request.urlopen(
        f"http://127.0.0.1:{up.by_name('gateway').metrics_port}/metrics", timeout=5
    ) as r:
        assert b"grpc_server_handled_total" in r.read()

    with GatewayClient(up.target("gateway"), timeout_s=120) as client:
        info = client.backbone_info()
        rng = np.random.default_rng(0)
        observation = {
            "images": {
                cam: rng.integers(0, 256, (info["image_height"], info["image_width"], 3), dtype=np.uint8)
                for cam in info["cameras"]
            },
            "state": rng.normal(size=info["state_dim"]).astype(np.float32),
            "instruction": "pick up the black bowl and place it on the plate",
        }
        start = client.start_episode(observation, tags={"suite": "test"})
        assert start.episode_id and start.decision in ("act", "abstain") and start.reason
        assert start.bundle_id and start.timings["embed"] > 0
        if start.acts:
            assert start.first_chunk is not None and start.first_chunk.shape[1] == info["action_dim"]
            chunk = client.step(start.episode_id, observation)
            assert chunk.ndim == 2 and chunk.shape[1] == info["action_dim"] and np.isfinite(chunk).all()
        else:
            with pytest.raises(grpc.RpcError) as err:
                client.step(start.episode_id, observation)
            assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        client.end_episode(start.episode_id, success=False)

    pids = [p.pid for p in up.services]
    stopped = supervisor.stack_down(run_dir, grace_s=20)
    assert sorted(p.name for p in stopped) == sorted(p.name for p in up.services)
    assert pids_alive(pids) == []
    assert not (run_dir / "stack.json").exists()
    assert not any(run_dir.glob("*.pid"))
    for proc in up.services:
        assert supervisor.health_status(f"127.0.0.1:{proc.port}", timeout_s=0.5) == "UNREACHABLE"


@pytest.mark.slow
def test_a_service_that_dies_is_named_with_its_log_and_nothing_is_left(
    tmp_path: Path, artifacts: Artifacts, started_pids: list[int]
) -> None:
    # The last --bundle wins: scoring gets a path that does not exist and exits.
    config = all_free(
        tmp_path,
        bundle=artifacts.bundle,
        extra_args={"scoring": ["--bundle", str(tmp_path / "no-such-bundle")]},
    )
    started = time.monotonic()
    with pytest.raises(StackError) as err:
        supervisor.stack_up(config, progress=False)
    message = str(err.value)
    assert message.startswith("scoring exited with code")
    assert str(tmp_path / "logs" / "scoring.log") in message and "no-such-bundle" in message
    assert time.monotonic() - started < 300
    assert len(started_pids) == len(config.processes) and pids_alive(started_pids) == []
    assert not (tmp_path / "stack.json").exists()


@pytest.mark.slow
def test_a_service_past_the_deadline_is_named_and_everything_is_stopped(
    tmp_path: Path, artifacts: Artifacts, started_pids: list[int]
) -> None:
    config = all_free(tmp_path, bundle=artifacts.bundle, startup_timeout_s=0.5, stop_grace_s=5)
    with pytest.raises(StackError, match=r"did not report SERVING within 0\.5 s .*log: .*\.log") as err:
        supervisor.stack_up(config, progress=False)
    named = str(err.value).split(" ", 1)[0]
    assert named in SERVICE_NAMES and str(tmp_path / "logs" / f"{named}.log") in str(err.value)
    logged = {p.name for p in (tmp_path / "logs").iterdir()}
    assert logged == {f"{n}.log" for n in config.processes}
    assert len(started_pids) == len(config.processes) and pids_alive(started_pids) == []


# ---- TLS and tokens (`att stack up --server-tls-dir DIR --server-auth-tokens FILE`) -----------------------


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """Real certificates (att certs) and a token file with a robot and an admin token (att tokens)."""
    from tools.certs import make_certificates
    from tools.tokens import add_token

    folder = tmp_path_factory.mktemp("secured")
    make_certificates(folder / "tls")
    tokens = folder / "tokens.json"
    robot = add_token(tokens, "arm-1", "robot")
    admin = add_token(tokens, "ops", "admin")
    return {"tls": folder / "tls", "tokens": tokens, "robot": robot, "admin": admin}


def test_stack_passes_the_tls_dir_and_its_own_token_file_to_every_service(
    tmp_path: Path, secured: dict[str, object]
) -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["stack", "up", "--run-dir", str(tmp_path), "--server-tls-dir", str(secured["tls"])]
        + ["--server-auth-tokens", str(secured["tokens"])]
    )
    config = config_from_args(args)
    assert config.tls_dir == str(secured["tls"]) and config.auth_tokens == str(secured["tokens"])
    ports = {n: 7000 + i for i, n in enumerate(SERVICE_NAMES)}
    artifacts = Artifacts(checkpoint="ckpt", bundle=str(tmp_path / "bundle"), bundle_kind="configured")
    for name in SERVICE_NAMES:
        built = service_config(name, config, ports, ports, artifacts, parse_service_options(name, []))
        assert built.server.tls_dir == str(Path(str(secured["tls"])).resolve())
        # The services read the run dir's file (the user's tokens and the stack's service token), not the user's.
        assert built.server.auth_tokens == str(tmp_path.resolve() / "auth_tokens.json")
        assert parse_service_flags(name, service_argv(config.python, name, built)[3:]) == built
    # Without the flags nothing changes: plaintext, no tokens.
    plain = service_config("gateway", StackConfig(run_dir=str(tmp_path)), ports, ports, artifacts, args)
    assert plain.server.tls_dir is None and plain.server.auth_tokens is None
    with pytest.raises(ValueError, match="tls_dir: .* is not a directory"):
        StackConfig(tls_dir=str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="auth_tokens: .* is not a file"):
        StackConfig(auth_tokens=str(tmp_path))


def test_the_stack_makes_a_service_token_known_only_to_its_children(
    tmp_path: Path, secured: dict[str, object]
) -> None:
    from services.common.security import SERVICE_TOKEN_ENV, TokenTable, read_token_file
    from tools.stack.security import SERVICE_TOKEN_NAME, write_stack_tokens

    user_file = Path(str(secured["tokens"]))
    before = user_file.read_text()
    config = StackConfig(run_dir=str(tmp_path), auth_tokens=str(user_file))
    env = write_stack_tokens(config)
    assert set(env) == {SERVICE_TOKEN_ENV}
    path = tmp_path / "auth_tokens.json"
    assert path.stat().st_mode & 0o777 == 0o600
    assert env[SERVICE_TOKEN_ENV] not in path.read_text()  # hashes only
    table = TokenTable.load(path)
    entry = table.lookup(env[SERVICE_TOKEN_ENV])
    assert entry is not None and (entry.name, entry.role) == (SERVICE_TOKEN_NAME, "service")
    robot = table.lookup(str(secured["robot"]))
    assert robot is not None and robot.role == "robot"  # the user's tokens are all there
    assert user_file.read_text() == before  # and the user's file is left as it was
    # A second stack makes a new token.
    assert write_stack_tokens(config)[SERVICE_TOKEN_ENV] != env[SERVICE_TOKEN_ENV]
    assert write_stack_tokens(StackConfig(run_dir=str(tmp_path))) == {}
    # The stack's name is reserved.
    from services.common.security import write_token_file

    clash = tmp_path / "clash.json"
    write_token_file(clash, [*read_token_file(user_file), *read_token_file(path)[-1:]])
    with pytest.raises(StackError, match=f"named '{SERVICE_TOKEN_NAME}'"):
        write_stack_tokens(StackConfig(run_dir=str(tmp_path / "other"), auth_tokens=str(clash)))


def test_a_certificates_folder_without_a_server_pair_is_refused_before_anything_starts(
    tmp_path: Path,
) -> None:
    (tmp_path / "tls").mkdir()
    with pytest.raises(StackError, match="--server-tls-dir"):
        supervisor.stack_up(all_free(tmp_path / "run", tls_dir=str(tmp_path / "tls")), progress=False)
    assert not (tmp_path / "run" / "stack.json").exists() and not (tmp_path / "run" / "logs").exists()


def observation_for(info: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    size = (info["image_height"], info["image_width"], 3)
    return {
        "images": {cam: rng.integers(0, 256, size).astype(np.uint8) for cam in info["cameras"]},
        "state": rng.normal(size=info["state_dim"]).astype(np.float32),
        "instruction": "pick up the black bowl and place it on the plate",
    }


@pytest.mark.slow
def test_a_stack_with_tls_and_tokens_serves_a_robot_and_refuses_the_rest(
    tmp_path: Path, artifacts: Artifacts, secured: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    from att_wire.client import GatewayClient, ScoringClient
    from clients.connection import Connection
    from clients.robot.cli import DeadlineGateway
    from clients.sim.planning import RunConfig, preflight
    from services.common.security import SERVICE_TOKEN_ENV, hash_token
    from tools.stack.security import inherited_service_env

    tls = Path(str(secured["tls"]))
    config = all_free(
        tmp_path / "run",
        bundle=artifacts.bundle,
        tls_dir=str(tls),
        auth_tokens=str(secured["tokens"]),
        startup_timeout_s=600,
        stop_grace_s=20,
    )
    up = supervisor.stack_up(config, progress=False)
    try:
        run_dir = up.run_dir
        state = json.loads((run_dir / "stack.json").read_text())
        assert state["tls_dir"] == str(tls.resolve()) and state["auth"] is True
        assert "TLS" in supervisor.describe(up) and "tokens     required" in supervisor.describe(up)
        # The service token is in the children's environment only: not on a command line, in stack.json or a log.
        environ = Path(f"/proc/{up.by_name('gateway').pid}/environ").read_bytes().split(b"\0")
        token = next(e for e in environ if e.startswith(f"{SERVICE_TOKEN_ENV}=".encode())).split(b"=", 1)[1]
        # A service restarted into this stack takes it from a running sibling (it is kept nowhere else).
        assert inherited_service_env([p.pid for p in up.services]) == {SERVICE_TOKEN_ENV: token.decode()}
        assert hash_token(token.decode()) in (run_dir / "auth_tokens.json").read_text()
        for proc in up.services:
            assert token not in Path(f"/proc/{proc.pid}/cmdline").read_bytes()
            assert token not in Path(proc.log).read_bytes()
        assert token not in (run_dir / "stack.json").read_bytes()

        # Health and `att stack status` speak TLS (with no token); plaintext reaches nothing.
        assert [r["health"] for r in supervisor.stack_status(run_dir)] == ["SERVING"] * len(up.services)
        parser = argparse.ArgumentParser()
        register(parser.add_subparsers(dest="command"))
        args = parser.parse_args(["stack", "status", "--run-dir", str(run_dir)])
        assert args.func(args) == 0 and capsys.readouterr().out.count("SERVING") == len(up.services)
        assert supervisor.health_status(up.target("gateway"), timeout_s=2) != "SERVING"

        robot = Connection(
            str(tls / "ca.pem"), str(tls / "client.pem"), str(tls / "client.key"), str(secured["robot"])
        )
        # att sim's client code path (its preflight asks the gateway what it expects) with the robot token.
        sim = RunConfig(
            modes=("routed",), gateway=up.target("gateway"), timeout_s=60, **dataclasses.asdict(robot)
        )
        assert "token" not in sim.to_dict() and str(secured["robot"]) not in repr(sim)
        info = preflight(sim, check_image_size=False)["routed"]
        assert info["action_dim"] > 0

        # A whole episode through att robot's gateway (both its deadlines), with the robot token.
        gateway = DeadlineGateway(up.target("gateway"), 120, 60, connection=robot)
        try:
            observation = observation_for(gateway.backbone_info())
            start = gateway.start_episode(observation, tags={"suite": "test"})
            assert start.episode_id and start.decision in ("act", "abstain") and start.bundle_id
            # The gateway reached embedding, router and scoring (on Act the policy) over TLS with its token.
            if start.acts:
                assert np.isfinite(gateway.step(start.episode_id, observation)).all()
            gateway.end_episode(start.episode_id, success=False)
        finally:
            gateway.close()
        # Every hop answered (TLS and the stack's service token): no fail-safe Abstain was counted.
        import urllib.request

        page = f"http://127.0.0.1:{up.by_name('gateway').metrics_port}/metrics"
        with urllib.request.urlopen(page, timeout=5) as r:
            lines = r.read().decode().splitlines()
        failsafe = [line for line in lines if line.startswith("att_failsafe_abstains_total{")]
        assert failsafe and [line for line in failsafe if not line.endswith(" 0.0")] == []

        # No token: UNAUTHENTICATED. The robot's token on an admin call: PERMISSION_DENIED. The admin's: served.
        anonymous_tls = dataclasses.replace(robot, token=None).security
        with GatewayClient(up.target("gateway"), timeout_s=30, **anonymous_tls) as anonymous:
            with pytest.raises(grpc.RpcError) as err:
                anonymous.start_episode(observation)
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with ScoringClient(up.target("scoring"), timeout_s=30, **robot.security) as scoring:
            with pytest.raises(grpc.RpcError) as err:
                scoring.reload_bundle("bootstrap")  # refused before its argument is looked at
            assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED
        admin = dataclasses.replace(robot, token=str(secured["admin"]))
        with ScoringClient(up.target("scoring"), timeout_s=30, **admin.security) as scoring:
            assert scoring.bundle_info().bundle_id == start.bundle_id
    finally:
        pids = [p.pid for p in up.services]
        supervisor.stack_down(up.run_dir, grace_s=20)
    assert pids_alive(pids) == [] and not (up.run_dir / "auth_tokens.json").exists()
