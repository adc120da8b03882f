"""deploy/: promtool-checked Prometheus config and rules, docker-compose validated without an engine, Dockerfiles,
and a real Prometheus scraping an in-process gateway chain and evaluating our recording rules.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tools.stack.config import DEFAULT_METRICS_PORTS, DEFAULT_PORTS, SERVICE_NAMES

ROOT = Path(__file__).resolve().parents[1]
PROM_DIR = ROOT / "deploy" / "prometheus"
RULES = PROM_DIR / "rules.yml"
DASHBOARD = ROOT / "deploy" / "grafana" / "dashboard.json"
COMPOSE = ROOT / "docker-compose.yml"
SECURE_COMPOSE = ROOT / "docker-compose.secure.yml"
INSECURE_FLAG = "--server-allow-insecure-network"
PROMTOOL = shutil.which("promtool") or "/usr/bin/promtool"
PROMETHEUS = shutil.which("prometheus") or "/usr/bin/prometheus"
DOCKER_COMPOSE = shutil.which("docker-compose") or "/usr/bin/docker-compose"
GPU_SERVICES = {"embedding", "policy"}


def run(*argv: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def recording_rules() -> dict[str, str]:
    groups = yaml.safe_load(RULES.read_text())["groups"]
    return {r["record"]: r["expr"] for g in groups for r in g["rules"] if "record" in r}


# ---- promtool ------------------------------------------------------------------------------------------------


def test_promtool_checks_the_scrape_config_and_its_rules() -> None:
    result = run(PROMTOOL, "check", "config", str(PROM_DIR / "prometheus.yml"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 rule files found" in result.stdout + result.stderr


def test_promtool_checks_the_rules() -> None:
    result = run(PROMTOOL, "check", "rules", str(RULES))
    assert result.returncode == 0, result.stdout + result.stderr


def test_promtool_rejects_a_broken_rule(tmp_path: Path) -> None:
    # The check above would be worthless if promtool accepted anything.
    bad = tmp_path / "bad.yml"
    bad.write_text(
        "groups:\n  - name: x\n    rules:\n      - record: att:x:rate5m\n        expr: sum(rate(x[5m]\n"
    )
    assert run(PROMTOOL, "check", "rules", str(bad)).returncode != 0


def _scrape_targets(name: str) -> dict[str, list[str]]:
    config = yaml.safe_load((PROM_DIR / name).read_text())
    return {
        job["job_name"]: [t for sc in job["static_configs"] for t in sc["targets"]]
        for job in config["scrape_configs"]
    }


def test_scrape_configs_cover_the_metrics_ports_of_both_topologies() -> None:
    # Default (shared): four processes, the policy in the embedding one; the fleet profile adds the policy's.
    shared = [n for n in SERVICE_NAMES if n != "policy"]
    assert _scrape_targets("prometheus.yml") == {
        f"att-{n}": [f"{n}:{DEFAULT_METRICS_PORTS[n]}"] for n in shared
    }
    fleet = _scrape_targets("prometheus-fleet.yml")
    assert fleet == {f"att-{n}": [f"{n}:{DEFAULT_METRICS_PORTS[n]}"] for n in SERVICE_NAMES}
    assert run(PROMTOOL, "check", "config", str(PROM_DIR / "prometheus-fleet.yml")).returncode == 0


def test_recording_rules_compute_rates_ratios_and_ttfa_percentiles(tmp_path: Path) -> None:
    """promtool's rule unit tests: fixed input series -> the exact values our recording rules must give."""
    tests = {
        "rule_files": [str(RULES)],
        "evaluation_interval": "1m",
        "tests": [
            {
                "interval": "1m",
                # 10 min of traffic: per minute 6 act + 2 abstain finals; 4 act + 2 think + 2 abstain initials;
                # TTFA observations: per minute 4 in (0, 0.1], 2 in (0.1, 0.5], 2 in (0.5, 1].
                "input_series": [
                    {"series": 'att_decisions_total{decision="act"}', "values": "0+6x10"},
                    {"series": 'att_decisions_total{decision="abstain"}', "values": "0+2x10"},
                    {"series": 'att_initial_decisions_total{decision="act"}', "values": "0+4x10"},
                    {"series": 'att_initial_decisions_total{decision="think"}', "values": "0+2x10"},
                    {"series": 'att_initial_decisions_total{decision="abstain"}', "values": "0+2x10"},
                    {"series": 'att_time_to_first_action_seconds_bucket{le="0.1"}', "values": "0+4x10"},
                    {"series": 'att_time_to_first_action_seconds_bucket{le="0.5"}', "values": "0+6x10"},
                    {"series": 'att_time_to_first_action_seconds_bucket{le="1.0"}', "values": "0+8x10"},
                    {"series": 'att_time_to_first_action_seconds_bucket{le="+Inf"}', "values": "0+8x10"},
                ],
                "promql_expr_test": [
                    {
                        "expr": "att:decisions:rate5m",
                        "eval_time": "10m",
                        "exp_samples": [
                            {"labels": 'att:decisions:rate5m{decision="act"}', "value": 0.1},
                            {"labels": 'att:decisions:rate5m{decision="abstain"}', "value": 2 / 60},
                        ],
                    },
                    {
                        "expr": "att:abstain:ratio_rate5m",
                        "eval_time": "10m",
                        "exp_samples": [{"labels": "att:abstain:ratio_rate5m", "value": 0.25}],
                    },
                    {
                        "expr": "att:think:ratio_rate5m",
                        "eval_time": "10m",
                        "exp_samples": [{"labels": "att:think:ratio_rate5m", "value": 0.25}],
                    },
                    {
                        "expr": "att:think:rate5m",
                        "eval_time": "10m",
                        "exp_samples": [{"labels": "att:think:rate5m", "value": 2 / 60}],
                    },
                    # Median: rank 4 of 8 per minute falls at the top of the (0, 0.1] bucket.
                    {
                        "expr": "att:time_to_first_action_seconds:p50_5m",
                        "eval_time": "10m",
                        "exp_samples": [{"labels": "att:time_to_first_action_seconds:p50_5m", "value": 0.1}],
                    },
                    # p95: rank 7.6 of 8 -> 0.5 + (7.6 - 6) / 2 * 0.5 = 0.9 s in the (0.5, 1] bucket; p99 0.98 s.
                    # In milliseconds and rounded, since promtool 2.42 compares floats exactly.
                    {
                        "expr": "round(att:time_to_first_action_seconds:p95_5m * 1000)",
                        "eval_time": "10m",
                        "exp_samples": [{"labels": "{}", "value": 900}],
                    },
                    {
                        "expr": "round(att:time_to_first_action_seconds:p99_5m * 1000)",
                        "eval_time": "10m",
                        "exp_samples": [{"labels": "{}", "value": 980}],
                    },
                ],
            },
            {
                # No traffic at all: the ratio records nothing (no NaN sample on the dashboard).
                "interval": "1m",
                "input_series": [{"series": 'att_decisions_total{decision="act"}', "values": "0x10"}],
                "promql_expr_test": [
                    {"expr": "att:abstain:ratio_rate5m", "eval_time": "10m", "exp_samples": []}
                ],
            },
        ],
    }
    path = tmp_path / "rules_test.yml"
    path.write_text(yaml.safe_dump(tests))
    result = run(PROMTOOL, "test", "rules", str(path))
    assert result.returncode == 0, result.stdout + result.stderr


# ---- docker-compose and Dockerfiles ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    result = run(DOCKER_COMPOSE, "-f", str(COMPOSE), "config")
    assert result.returncode == 0, result.stderr
    return yaml.safe_load(result.stdout)


def test_compose_config_validates_with_five_services_prometheus_and_grafana(compose: dict[str, Any]) -> None:
    assert set(SERVICE_NAMES) | {"prometheus", "grafana"} <= set(compose["services"])


def test_compose_rejects_a_broken_file(tmp_path: Path) -> None:
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(COMPOSE.read_text().replace("    healthcheck:\n", "    healthcheks:\n", 1))
    assert run(DOCKER_COMPOSE, "-f", str(broken), "config", cwd=tmp_path).returncode != 0


def published_ports(service: dict[str, Any]) -> set[tuple[str, int, int]]:
    """(host ip, published, target) of each port, from either form `docker-compose config` writes."""
    ports = set()
    for entry in service["ports"]:
        if isinstance(entry, dict):
            ports.add((entry.get("host_ip", ""), int(entry["published"]), int(entry["target"])))
        else:
            host, published, target = str(entry).removesuffix("/tcp").rsplit(":", 2)
            ports.add((host, int(published), int(target)))
    return ports


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_compose_service_ports_health_check_and_gpu(compose: dict[str, Any], name: str) -> None:
    service = compose["services"][name]
    port, metrics = DEFAULT_PORTS[name], DEFAULT_METRICS_PORTS[name]
    # Plaintext on the compose network (the flag says so), so nothing is published beyond this host.
    assert published_ports(service) == {("127.0.0.1", port, port), ("127.0.0.1", metrics, metrics)}
    assert "--server-host=0.0.0.0" in service["command"] and INSECURE_FLAG in service["command"]
    assert not any(arg.startswith(("--server-tls-dir", "--server-auth-tokens")) for arg in service["command"])
    assert f"--server-port={port}" in service["command"]
    assert f"--server-metrics-port={metrics}" in service["command"]
    test = service["healthcheck"]["test"]
    assert test[:2] == ["CMD", "grpc_health_probe"] and f"-addr=127.0.0.1:{port}" in test
    devices = service.get("deploy", {}).get("resources", {}).get("reservations", {}).get("devices", [])
    if name in GPU_SERVICES:
        assert devices and devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    else:
        assert not devices
    dockerfile = ROOT / service["build"]["dockerfile"]
    assert dockerfile.is_file() and dockerfile.name == f"{name}.Dockerfile"


def test_compose_gateway_reaches_its_peers_by_service_name(compose: dict[str, Any]) -> None:
    command = compose["services"]["gateway"]["command"]
    for peer in ("embedding", "scoring", "router"):
        assert f"--{peer}-target={peer}:{DEFAULT_PORTS[peer]}" in command
    # One backbone on one GPU: the embedding container serves Policy, batching on, and is the policy target.
    assert f"--policy-target=embedding:{DEFAULT_PORTS['embedding']}" in command
    embedding = compose["services"]["embedding"]["command"]
    assert {"--serve-policy=true", "--batching-max-batch=16"} <= set(embedding)
    assert set(compose["services"]["gateway"]["depends_on"]) == {"embedding", "scoring", "router"}
    # The hop-saving settings are off unless the deployment turns them on (ATT_GATEWAY_* in the environment).
    assert {"--route-in-process=false", "--speculative-first-chunk=false"} <= set(command)
    mounts = " ".join(str(v) for v in compose["services"]["prometheus"]["volumes"])
    assert "deploy/prometheus" in mounts


def test_compose_service_commands_parse_with_the_services_own_configs() -> None:
    """Every att container's command is accepted by its service's own parser (a misspelt flag fails here), with
    the run-time monitor off by default and on through ATT_MONITOR_BUNDLE / ATT_ON_ALARM."""
    import importlib

    from att_wire.options import parse_config

    configs = {
        "embedding": ("services.embedding.server", "EmbeddingServiceConfig"),
        "policy": ("services.policy.server", "PolicyServiceConfig"),
        "scoring": ("services.scoring.server", "ScoringServiceConfig"),
        "router": ("services.router.server", "RouterServiceConfig"),
        "gateway": ("services.gateway.config", "GatewayServiceConfig"),
    }
    env = {"ATT_MONITOR_BUNDLE": "/var/cache/att/demo/bundle-monitor", "ATT_ON_ALARM": "think"}
    for extra in ({}, env):
        result = run(
            DOCKER_COMPOSE, "-f", str(COMPOSE), "--profile", "fleet", "config", env=dict(os.environ) | extra
        )
        assert result.returncode == 0, result.stderr
        services = yaml.safe_load(result.stdout)["services"]
        for name, (module, cls) in configs.items():
            command = list(services[name]["command"])
            if "--backbone-device=cuda" in command:  # checked against this machine's torch: no GPU here
                command.append("--backbone-device=cpu")
            config = parse_config(getattr(importlib.import_module(module), cls), command)
            if name == "gateway":
                assert config.monitor_bundle == extra.get("ATT_MONITOR_BUNDLE", "")
                assert config.settings.on_alarm == extra.get("ATT_ON_ALARM", "stop")


def test_the_fleet_profile_runs_a_policy_container_of_its_own() -> None:
    env = {
        "ATT_EMBEDDING_SERVE_POLICY": "false",
        "ATT_POLICY_TARGET": "policy:50055",
        "ATT_PROMETHEUS_CONFIG": "prometheus-fleet.yml",
    }
    result = run(
        DOCKER_COMPOSE, "-f", str(COMPOSE), "--profile", "fleet", "config", env=dict(os.environ) | env
    )
    assert result.returncode == 0, result.stderr
    fleet = yaml.safe_load(result.stdout)["services"]
    assert fleet["policy"]["profiles"] == ["fleet"]
    assert "--serve-policy=false" in fleet["embedding"]["command"]
    assert f"--policy-target=policy:{DEFAULT_PORTS['policy']}" in fleet["gateway"]["command"]
    assert "--config.file=/etc/prometheus/prometheus-fleet.yml" in fleet["prometheus"]["command"]


def test_compose_prometheus_and_grafana_stay_on_this_host(compose: dict[str, Any]) -> None:
    assert published_ports(compose["services"]["prometheus"]) == {("127.0.0.1", 9090, 9090)}
    assert published_ports(compose["services"]["grafana"]) == {("127.0.0.1", 3000, 3000)}


# ---- the secure override ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Real certificates (att certs), a real token file with a service and a robot token (att tokens), and the
    service token's env file, as docker-compose.secure.yml documents them."""
    from tools.certs import make_certificates
    from tools.tokens import add_token

    folder = tmp_path_factory.mktemp("secrets")
    make_certificates(folder / "tls")
    tokens = folder / "tokens.json"
    service_token = add_token(tokens, "compose", "service")
    add_token(tokens, "arm-1", "robot")
    env_file = folder / "service.env"
    env_file.write_text(f"ATT_SERVICE_TOKEN={service_token}\n")
    env = {
        **os.environ,  # as the base file's `config` sees it, so the two compare
        "ATT_TLS_DIR": str(folder / "tls"),
        "ATT_AUTH_TOKENS": str(tokens),
        "ATT_SERVICE_ENV_FILE": str(env_file),
    }
    return {"folder": folder, "tokens": tokens, "service_token": service_token, "env": env}


@pytest.fixture(scope="module")
def secure_compose(secrets: dict[str, Any]) -> dict[str, Any]:
    result = run(DOCKER_COMPOSE, "-f", str(COMPOSE), "-f", str(SECURE_COMPOSE), "config", env=secrets["env"])
    assert result.returncode == 0, result.stderr
    return yaml.safe_load(result.stdout)


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_secure_override_turns_on_tls_and_tokens_on_every_service(
    compose: dict[str, Any], secure_compose: dict[str, Any], secrets: dict[str, Any], name: str
) -> None:
    from services.common.security import TokenTable, load_server_tls, peer_channel_security

    base, service = compose["services"][name], secure_compose["services"][name]
    command = service["command"]
    assert {"--server-tls-dir=/run/att/tls", "--server-auth-tokens=/run/secrets/att_tokens"} <= set(command)
    assert INSECURE_FLAG not in command
    # Everything else of the base's command is kept (the override restates the list, which replaces it).
    assert [a for a in command if not a.startswith(("--server-tls-dir", "--server-auth-tokens"))] == [
        a for a in base["command"] if a != INSECURE_FLAG
    ]
    assert f"{secrets['folder'] / 'tls'}:/run/att/tls:ro" in service["volumes"]
    assert [s["source"] for s in service["secrets"]] == ["att_tokens"]
    assert Path(secure_compose["secrets"]["att_tokens"]["file"]) == secrets["tokens"]
    # The service token reaches the process in its environment only: never on a command line.
    token = secrets["service_token"]
    assert service["environment"]["ATT_SERVICE_TOKEN"] == token
    assert not any(token in arg for arg in command + service["healthcheck"]["test"])
    entry = TokenTable.load(secrets["tokens"]).lookup(token)
    assert entry is not None and entry.role == "service"
    # The mounted folder is one a server and its outbound hops accept (mutual TLS: ca.pem and a client pair).
    assert load_server_tls(secrets["folder"] / "tls") is not None
    assert peer_channel_security(secrets["folder"] / "tls", environ={}).get("tls_cert")
    test = service["healthcheck"]["test"]
    assert test[:2] == ["CMD", "grpc_health_probe"] and f"-addr=127.0.0.1:{DEFAULT_PORTS[name]}" in test
    assert {
        "-tls",
        "-tls-ca-cert=/run/att/tls/ca.pem",
        "-tls-client-cert=/run/att/tls/client.pem",
        "-tls-client-key=/run/att/tls/client.key",
        f"-tls-server-name={name}",
    } <= set(test)
    # Ports and the GPU reservation are the base's.
    assert published_ports(service) == published_ports(base)
    assert service.get("deploy") == base.get("deploy")


def test_secure_override_leaves_prometheus_grafana_and_the_bootstrap_alone(
    compose: dict[str, Any], secure_compose: dict[str, Any]
) -> None:
    def normalised(
        service: dict[str, Any],
    ) -> dict[str, Any]:  # docker-compose lists volumes in no fixed order
        return {**service, "volumes": sorted(service.get("volumes", []))}

    for name in ("prometheus", "grafana", "bootstrap"):
        assert normalised(secure_compose["services"][name]) == normalised(compose["services"][name])


def test_secure_override_needs_the_service_token_file(secrets: dict[str, Any], tmp_path: Path) -> None:
    env = dict(secrets["env"], ATT_SERVICE_ENV_FILE=str(tmp_path / "missing.env"))
    result = run(DOCKER_COMPOSE, "-f", str(COMPOSE), "-f", str(SECURE_COMPOSE), "config", env=env)
    assert result.returncode != 0 and "missing.env" in result.stderr


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_dockerfile_builds_the_project_with_constraints_and_a_health_probe(name: str) -> None:
    text = (ROOT / "deploy" / "docker" / f"{name}.Dockerfile").read_text()
    stages = re.findall(r"^FROM (\S+)", text, flags=re.MULTILINE)
    assert stages[-1] == "python:3.12-slim"
    assert "-c constraints.txt" in text and "scripts/gen_proto.py" in text
    port, metrics = DEFAULT_PORTS[name], DEFAULT_METRICS_PORTS[name]
    assert re.search(rf"^EXPOSE {port} {metrics}$", text, flags=re.MULTILINE)
    assert re.search(rf'HEALTHCHECK .*\n\s+CMD \["grpc_health_probe", "-addr=127\.0\.0\.1:{port}"', text)
    assert f'ENTRYPOINT ["att", "serve", "{name}"]' in text
    # Every file the image copies exists in the build context (and it copies the code: wire, libraries, services).
    copies = re.findall(r"^COPY (?!--from)(.+) \S+$", text, flags=re.MULTILINE)
    copied = {item.rstrip("/") for source in copies for item in source.split()}
    assert {"wire", "detector", "backbone", "services", "tools"} <= copied, (
        f"{name}.Dockerfile copies {copied}"
    )
    for source in copies:
        for item in source.split():
            assert (ROOT / item).exists(), f"{name}.Dockerfile copies missing {item}"


# ---- Grafana ---------------------------------------------------------------------------------------------------


def exported_metric_names() -> set[str]:
    """The metric families of the gateway and of every server's gRPC interceptor (what the rules and dashboard read)."""
    from prometheus_client import CollectorRegistry

    from services.common.server import MetricsInterceptor
    from services.gateway.servicer import GatewayMetrics

    registry = CollectorRegistry()
    GatewayMetrics(registry)
    MetricsInterceptor(registry)
    names = set()
    for family in registry.collect():
        names.add(family.name)
        names.update(sample.name for sample in family.samples)
    for kind in ("counter", "histogram"):
        suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count")}[kind]
        names |= {n + s for n in list(names) for s in suffixes}
    return names


PROMQL_WORDS = {
    "sum",
    "rate",
    "by",
    "without",
    "histogram_quantile",
    "le",
    "on",
    "and",
    "or",
    "unless",
    "up",
    "job",
    "irate",
    "increase",
    "avg",
    "max",
    "min",
    "count",
    "ignoring",
    "group_left",
    "group_right",
    "offset",
    "bool",
}


def referenced_names(expr: str) -> set[str]:
    """Metric names in a PromQL expression (identifiers outside label matchers, minus functions and keywords)."""
    stripped = re.sub(r"\{[^}]*\}", "", expr)
    stripped = re.sub(r"\[[^\]]*\]", "", stripped)
    stripped = re.sub(r'"[^"]*"', "", stripped)
    stripped = re.sub(r"\b(by|without|on|ignoring)\s*\([^)]*\)", "", stripped)
    names = set(re.findall(r"[a-zA-Z_:][a-zA-Z0-9_:]*", stripped))
    return {n for n in names if n not in PROMQL_WORDS and not re.fullmatch(r"[0-9.eE+-]+", n)}


def test_dashboard_references_only_existing_metrics_and_recording_rules() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for panel in dashboard["panels"] for t in panel.get("targets", [])]
    assert exprs, "the dashboard has no queries"
    rules = recording_rules()
    known = set(rules) | exported_metric_names() | {"up"}
    for expr in exprs:
        unknown = referenced_names(expr) - known
        assert not unknown, f"dashboard query {expr!r} uses unknown {sorted(unknown)}"
    # The rules themselves only read metrics the services export.
    for record, expr in rules.items():
        unknown = referenced_names(expr) - known
        assert not unknown, f"rule {record} uses unknown {sorted(unknown)}"
    titles = " ".join(p["title"].lower() for p in dashboard["panels"])
    assert "routing rates" in titles and "abstain rate" in titles and "time to first action" in titles
    used = " ".join(exprs)
    for quantile in ("p50", "p95", "p99"):
        assert f"att:time_to_first_action_seconds:{quantile}_5m" in used
    assert {p["datasource"]["uid"] for p in dashboard["panels"]} == {"att-prometheus"}
    provisioned = yaml.safe_load(
        (ROOT / "deploy/grafana/provisioning/datasources/prometheus.yml").read_text()
    )
    assert provisioned["datasources"][0]["uid"] == "att-prometheus"


def test_dashboard_shows_frame_bytes_and_decode_time_by_service_and_encoding() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    panels = {p["title"]: [t["expr"] for t in p["targets"]] for p in dashboard["panels"]}
    [per_observation] = panels["Bytes per observation by service and encoding"]
    assert per_observation == (
        "sum by (service, encoding) (rate(att_observation_bytes_total[5m]))"
        " / sum by (service, encoding) (rate(att_observations_total[5m]))"
    )
    assert panels["Frame decode time p50 / p99 by service and encoding"] == [
        f"histogram_quantile({q}, sum by (le, service, encoding) (rate(att_frame_decode_seconds_bucket[5m])))"
        for q in ("0.5", "0.99")
    ]
    # The services label these series with exactly the two labels the panels group by.
    from prometheus_client import CollectorRegistry

    from services.common.observations import ObservationMetrics

    registry = CollectorRegistry()
    ObservationMetrics(registry).of("embedding")
    for family in registry.collect():
        for sample in family.samples:
            assert set(sample.labels) - {"le"} == {"service", "encoding"}, sample


def test_metric_name_check_catches_an_unknown_metric() -> None:
    known = set(recording_rules()) | exported_metric_names()
    assert referenced_names('sum by (decision) (rate(att_decisionz_total{decision="act"}[5m]))') - known == {
        "att_decisionz_total"
    }


# ---- a real Prometheus against an in-process chain -------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def http_json(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


def poll(what: str, check: Any, timeout_s: float, interval_s: float = 0.25) -> Any:
    """Polls ``check()`` until it returns a truthy value, with a bounded deadline."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, ValueError):
            last = check()
            if last:
                return last
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} (last: {last!r})")


@contextlib.contextmanager
def prometheus(tmp_path: Path, targets: dict[str, str]) -> Iterator[str]:
    port = free_port()
    config = {
        "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
        "rule_files": [str(RULES)],
        "scrape_configs": [
            {"job_name": job, "static_configs": [{"targets": [target]}]} for job, target in targets.items()
        ],
    }
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
    log = (tmp_path / "prometheus.log").open("w")
    proc = subprocess.Popen(
        [
            PROMETHEUS,
            f"--config.file={tmp_path / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        poll(
            "Prometheus to be ready",
            lambda: urllib.request.urlopen(f"{url}/-/ready", timeout=2).status == 200,
            60,
        )
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()


def query(url: str, promql: str) -> list[dict[str, Any]]:
    reply = http_json(f"{url}/api/v1/query?{urllib.parse.urlencode({'query': promql})}")
    assert reply["status"] == "success", reply
    return reply["data"]["result"]


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """Embedding (also serving Policy), scoring, router and gateway in this process, on port 0, with metrics."""
    import torch
    from backbone_fixtures import checkpoint_cache_dir
    from detector_synthetic import make_three_regime_dataset

    from backbone import BackboneConfig
    from detector import calibrate
    from services.common.server import ServerConfig
    from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
    from services.gateway.config import GatewayServiceConfig
    from services.gateway.server import build_gateway_server
    from services.router.server import RouterServiceConfig, build_router_server
    from services.scoring.server import ScoringServiceConfig, build_scoring_server
    from testing.checkpoints import tiny_smolvla_checkpoint

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("chain")
    servers: list[Any] = []

    def server(**kw: Any) -> ServerConfig:
        return ServerConfig(port=0, metrics_port=0, max_workers=4, shutdown_grace_s=0.5, **kw)

    try:
        checkpoint = tiny_smolvla_checkpoint(checkpoint_cache_dir())
        embedding = build_embedding_server(
            EmbeddingServiceConfig(
                backbone=BackboneConfig(checkpoint=str(checkpoint), noise_seed=0, think_max_new_tokens=8),
                serve_policy=True,
                server=server(),
            )
        )
        servers.append(embedding)
        info = embedding.backbone.info
        dataset = make_three_regime_dataset(
            n=240, vision_dim=info.vision_dim, text_dim=info.text_dim, backbone_id=info.backbone_id
        )
        bundle = calibrate(dataset, config="gmm_fused", seed=0).save(tmp / "bundle")
        scoring = build_scoring_server(ScoringServiceConfig(bundle=str(bundle), server=server()))
        servers.append(scoring)
        emb_target = f"127.0.0.1:{embedding.port}"
        router = build_router_server(
            RouterServiceConfig(
                bundle=str(bundle),
                scoring_target=f"127.0.0.1:{scoring.port}",
                embedding_target=emb_target,
                server=server(),
            )
        )
        servers.append(router)
        gateway = build_gateway_server(
            GatewayServiceConfig(
                embedding_target=emb_target,
                router_target=f"127.0.0.1:{router.port}",
                policy_target=emb_target,
                startup_timeout_s=60,
                server=server(),
            )
        )
        servers.append(gateway)
        yield {
            "gateway": gateway,
            "scoring": scoring,
            "info": info,
            "metrics": {
                "att-gateway": f"127.0.0.1:{gateway.handle.metrics_port}",
                "att-scoring": f"127.0.0.1:{scoring.handle.metrics_port}",
                "att-router": f"127.0.0.1:{router.handle.metrics_port}",
                "att-embedding": f"127.0.0.1:{embedding.handle.metrics_port}",
            },
        }
    finally:
        for built in reversed(servers):
            built.stop(0)


def start_episodes(gateway_port: int, info: Any, n: int, seed: int) -> list[int]:
    import grpc

    from att_wire.observation import observation_to_proto
    from att_wire.pb import gateway_pb2, gateway_pb2_grpc

    rng = np.random.default_rng(seed)
    decisions = []
    with grpc.insecure_channel(f"127.0.0.1:{gateway_port}") as channel:
        stub = gateway_pb2_grpc.GatewayStub(channel)
        for _ in range(n):
            images = {
                c: rng.integers(0, 256, (info.image_height, info.image_width, 3), dtype=np.uint8)
                for c in info.cameras
            }
            observation = observation_to_proto(
                images, rng.normal(size=info.state_dim).astype(np.float32), "put the bowl on the plate"
            )
            reply = stub.StartEpisode(gateway_pb2.StartEpisodeRequest(observation=observation), timeout=60)
            decisions.append(int(reply.decision))
    return decisions


def test_real_prometheus_scrapes_the_services_and_evaluates_recording_rules(
    chain: dict[str, Any], tmp_path: Path
) -> None:
    from att_wire.pb import tensor_pb2

    with prometheus(tmp_path, chain["metrics"]) as url:
        poll(
            "every target to be scraped (up == 1)",
            lambda: len([r for r in query(url, 'up{job=~"att-.*"} == 1')]) == len(chain["metrics"]),
            60,
        )
        # Every decision's series is there at zero from startup, so the rate rules record 0 before the first
        # episode (and the first increment is seen as one).
        zero = poll(
            "att:decisions:rate5m to record 0 for every decision before any episode",
            lambda: (
                {
                    r["metric"]["decision"]
                    for r in query(url, "att:decisions:rate5m")
                    if float(r["value"][1]) == 0
                }
                >= {"act", "think", "abstain"}
            ),
            60,
        )
        assert zero and not query(url, "sum(att_decisions_total) > 0")
        # The interceptor's grpc_ series are born at a method's first call, so rate() sees a second batch only.
        first = start_episodes(chain["gateway"].port, chain["info"], 2, seed=1)
        poll("att_decisions_total to be scraped", lambda: query(url, "sum(att_decisions_total) >= 2"), 60)
        decisions = first + start_episodes(chain["gateway"].port, chain["info"], 3, seed=2)
        rates = poll(
            "att:decisions:rate5m > 0",
            lambda: [r for r in query(url, "att:decisions:rate5m") if float(r["value"][1]) > 0],
            60,
        )
        seen = {r["metric"]["decision"] for r in rates}
        names = {tensor_pb2.DECISION_ACT: "act", tensor_pb2.DECISION_ABSTAIN: "abstain"}
        assert seen <= {names[d] for d in decisions}
        ratio = poll("att:abstain:ratio_rate5m", lambda: query(url, "att:abstain:ratio_rate5m"), 60)
        value = float(ratio[0]["value"][1])
        assert 0.0 <= value <= 1.0
        if all(d == tensor_pb2.DECISION_ABSTAIN for d in decisions):
            assert value == pytest.approx(1.0)
        elif all(d == tensor_pb2.DECISION_ACT for d in decisions):
            assert value == pytest.approx(0.0)
        # gRPC server metrics of the gateway, through the grpc recording rule.
        handled = poll(
            "att:grpc_server_handled:rate5m for StartEpisode",
            lambda: [
                r
                for r in query(
                    url, 'att:grpc_server_handled:rate5m{job="att-gateway", grpc_method="StartEpisode"}'
                )
                if float(r["value"][1]) > 0
            ],
            60,
        )
        assert handled[0]["metric"]["grpc_code"] == "OK"
        # Stage latencies recorded by the gateway come through the percentile rules.
        stages = poll(
            "att:stage_duration_seconds:p50_5m",
            lambda: {r["metric"]["stage"] for r in query(url, "att:stage_duration_seconds:p50_5m")},
            60,
        )
        assert {"embed", "route", "total"} <= stages
        # The scoring service's own metrics are scraped too.
        assert query(url, 'att_detector_score_count{job="att-scoring"} > 0')
