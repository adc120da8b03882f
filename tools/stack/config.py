"""What the local stack runs: its ports (flag > ``ATT_<NAME>_PORT`` > default) and each service's configuration.

Each service's configuration object (e.g. ``GatewayServiceConfig``) is built from the stack's wiring (its peers'
targets, its ports, the checkpoint and bundle, as keyword values) and the user's options for that service
(``--service-arg NAME=FLAG``), parsed by the service's own config parser; the child process gets the options that
rebuild that object (``att_wire.options.to_argv``). The stack's own options are :class:`StackConfig`'s fields.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import re
import socket
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from att_wire.options import ConfigError, config_parser, dataclass_from_args, field_default
from services.common.config import cache_dir
from services.common.paths import bundle_root

SERVICE_NAMES: tuple[str, ...] = ("gateway", "embedding", "scoring", "router", "policy")
DEFAULT_PORTS: dict[str, int] = {
    "gateway": 50051,
    "embedding": 50052,
    "scoring": 50053,
    "router": 50054,
    "policy": 50055,
}
DEFAULT_METRICS_PORTS: dict[str, int] = {
    "gateway": 9101,
    "embedding": 9102,
    "scoring": 9103,
    "router": 9104,
    "policy": 9105,
}
ENV_PREFIX = "ATT_"
# A Hugging Face hub id ("lerobot/smolvla_base"), which the backbone loader downloads (HF_HUB_OFFLINE=0).
HUB_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*")
# shared: one process on one backbone serves Embedding and Policy (one vision pass per observation, one model per
# GPU); the gateway's policy target is the embedding service. separate: Policy runs as a process of its own.
TOPOLOGIES = ("shared", "separate")
# Where each service's configuration class lives; imported only when a stack is built (the models pull in torch).
CONFIG_CLASSES: dict[str, tuple[str, str]] = {
    "gateway": ("services.gateway.config", "GatewayServiceConfig"),
    "embedding": ("services.embedding.server", "EmbeddingServiceConfig"),
    "scoring": ("services.scoring.server", "ScoringServiceConfig"),
    "router": ("services.router.server", "RouterServiceConfig"),
    "policy": ("services.policy.server", "PolicyServiceConfig"),
}


# Services the stack can run several of (`--replicas embedding=2,policy=2`): the gateway holds their replicas as
# target lists (services.common.replicas); the router's Think hop balances over the embedding replicas.
REPLICABLE: tuple[str, ...] = ("embedding", "policy")


def replica_name(service: str, index: int) -> str:
    """The first replica keeps the service's name (and ports); the others are ``policy-2``, ``policy-3``, ..."""
    return service if index == 0 else f"{service}-{index + 1}"


def service_of(name: str) -> str:
    """``policy-2`` -> ``policy``."""
    return name.partition("-")[0]


def parse_replicas(text: str) -> dict[str, int]:
    """``embedding=2,policy=2`` as {service: count}."""
    counts: dict[str, int] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, count = item.partition("=")
        if not sep or name not in REPLICABLE or not count.isdigit():
            raise ValueError(
                f"replicas: expected NAME=COUNT[,NAME=COUNT] with NAME in {', '.join(REPLICABLE)}, got {item!r}"
            )
        counts[name] = int(count)
    return counts


# In the run dir: the user's tokens plus the stack's service token (hashes only, 0600), while a stack runs.
STACK_TOKENS_FILE = "auth_tokens.json"


class StackError(RuntimeError):
    """The stack could not start, stop or be inspected; the message names the service and its log."""


def default_run_dir() -> Path:
    return cache_dir() / "stack"


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text is None or not text.strip():
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{name}: expected an integer port, got {text!r}") from None


def env_port(service: str, metrics: bool = False) -> int | None:
    """The port set for ``service`` in the environment (``ATT_<NAME>_PORT`` / ``ATT_<NAME>_METRICS_PORT``)."""
    return _env_int(f"{ENV_PREFIX}{service.upper()}_{'METRICS_' if metrics else ''}PORT")


def _check_port(name: str, port: int) -> None:
    if not 0 <= port <= 65535:
        raise ValueError(f"{name}: must be in [0, 65535], got {port}")


def _service_arg(text: str) -> tuple[str, str]:
    """``NAME=FLAG`` of ``--service-arg``: an option of one service's own command line."""
    name, sep, flag = text.partition("=")
    if not sep or name not in SERVICE_NAMES:
        raise ValueError(f"expected NAME=FLAG with NAME in {', '.join(SERVICE_NAMES)}, got {text!r}")
    return name, flag


def _replicas_text(counts: Mapping[str, int]) -> str:
    return ",".join(f"{name}={count}" for name, count in counts.items())


def _port_help(kind: str, defaults: Mapping[str, int], env_infix: str) -> Any:
    return lambda name: (
        f"{name} {kind} port (env {ENV_PREFIX}{name.upper()}_{env_infix}PORT, default {defaults[name]}; 0 = free)"
    )


@dataclass
class StackConfig:
    """Where the local stack runs and what it serves. Unset ports come from ATT_<NAME>_PORT or the defaults."""

    run_dir: str = field(
        default="",
        metadata={"help": "pid files, logs and stack.json", "default_text": "$ATT_CACHE_DIR/stack"},
    )
    host: str = field(
        default="127.0.0.1",
        metadata={
            "help": f"address every service binds and is reached at (env {ENV_PREFIX}STACK_HOST)",
            "env": f"{ENV_PREFIX}STACK_HOST",
        },
    )
    ports: dict[str, int] = field(
        default_factory=dict,
        metadata={
            "help": "gRPC port per service; 0 = a free port; missing = env/default",
            "keys": SERVICE_NAMES,
            "flag": "{key}-port",
            "key_help": _port_help("gRPC", DEFAULT_PORTS, ""),
        },
    )
    metrics_ports: dict[str, int] = field(
        default_factory=dict,
        metadata={
            "help": "Prometheus port per service; 0 = a free port; missing = env/default",
            "keys": SERVICE_NAMES,
            "flag": "{key}-metrics-port",
            "key_help": _port_help("metrics", DEFAULT_METRICS_PORTS, "METRICS_"),
        },
    )
    checkpoint: str = field(
        default="",
        metadata={
            "help": f"backbone checkpoint for embedding and policy, a folder or a hub id (env {ENV_PREFIX}CHECKPOINT)",
            "env": f"{ENV_PREFIX}CHECKPOINT",
            "default_text": "the offline tiny SmolVLA",
        },
    )
    bundle: str = field(
        default="",
        metadata={
            "help": f"calibration bundle for scoring and router (env {ENV_PREFIX}BUNDLE); with --checkpoint: none, "
            "collection mode, unless --bootstrap",
            "env": f"{ENV_PREFIX}BUNDLE",
            "default_text": "demo's, else the bootstrap",
        },
    )
    bootstrap: bool = field(
        default=False,
        metadata={
            "help": "with a checkpoint and no bundle: build that checkpoint's bootstrap bundle (LIBERO cameras; "
            "labelled by source, its manifest says so) instead of starting in collection mode"
        },
    )
    bundle_root: str = field(
        default="",
        metadata={
            "help": "the bundle registry: the folder scoring, router and gateway reload bundles from by name "
            f"(`att bundles`; env {ENV_PREFIX}BUNDLE_ROOT)",
            "env": f"{ENV_PREFIX}BUNDLE_ROOT",
            "default_text": "$ATT_CACHE_DIR/bundles",
        },
    )
    device: str = field(default="cpu", metadata={"help": "torch device for embedding and policy"})
    cpu_threads: int = field(default=1, metadata={"help": "torch threads of embedding and policy on the CPU"})
    startup_timeout_s: float = field(
        default=600.0,
        metadata={"help": "seconds to wait for every service to report SERVING", "aliases": ("timeout",)},
    )
    # Services take their own shutdown grace (5 s) plus interpreter teardown (torch): seconds on a busy CPU.
    stop_grace_s: float = field(
        default=20.0, metadata={"help": "seconds between SIGTERM and SIGKILL on stop", "aliases": ("grace",)}
    )
    extra_args: dict[str, list[str]] = field(
        default_factory=dict,
        metadata={
            "help": "an option of one service's own command line, over the stack's wiring (the last one wins); "
            "repeatable, e.g. gateway=--episode-ttl-s=60",
            "flag": "service-arg",
            "append": True,
            "parse": _service_arg,
            "format": lambda pair: f"{pair[0]}={pair[1]}",
            "metavar": "NAME=FLAG",
            "default_text": None,
        },
    )
    topology: str = field(
        default="shared",
        metadata={
            "help": "shared: the embedding process also serves Policy on its model (one backbone, one vision "
            "pass; four processes); separate: a policy process of its own (five; for fleets) "
            f"(env {ENV_PREFIX}STACK_TOPOLOGY)",
            "choices": TOPOLOGIES,
            "env": f"{ENV_PREFIX}STACK_TOPOLOGY",
        },
    )
    python: str = field(
        default=sys.executable, metadata={"help": "interpreter that runs the services", "option": False}
    )
    tls_dir: str = field(
        default="",
        metadata={
            "help": "certificates folder (`att certs --out DIR`), as every service's own --server-tls-dir: all "
            "five serve TLS (mutual as ca.pem is there), and their hops, health probes and `att stack status` "
            "speak it; unset: plaintext",
            "flag": "server-tls-dir",
            "aliases": ("tls-dir",),
            "metavar": "DIR",
            "default_text": None,
        },
    )
    auth_tokens: str = field(
        default="",
        metadata={
            "help": "token file (`att tokens add`), as every service's own --server-auth-tokens: all five require a "
            "token of a role allowed the call; the stack makes its own service token for the internal hops; "
            "unset: no tokens",
            "flag": "server-auth-tokens",
            "aliases": ("auth-tokens",),
            "metavar": "FILE",
            "default_text": None,
        },
    )
    replicas: dict[str, int] = field(
        default_factory=dict,
        metadata={
            "help": "processes per replicable service (embedding, policy; e.g. embedding=2; policy=N needs "
            "--topology separate, in the shared topology each embedding replica serves Policy); missing = 1. "
            "Replicas after the first take the ports after the stack's highest (gRPC and metrics alike), in "
            "order; the gateway gets the target lists",
            "parse": lambda text: parse_replicas(text),
            "format": _replicas_text,
            "metavar": "NAME=N[,NAME=N]",
            "default_text": None,
        },
    )

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("host: must not be empty")
        for label, table in (("ports", self.ports), ("metrics_ports", self.metrics_ports)):
            for name, port in table.items():
                if name not in SERVICE_NAMES:
                    raise ValueError(
                        f"{label}: unknown service {name!r}; expected one of {', '.join(SERVICE_NAMES)}"
                    )
                _check_port(f"{label}[{name!r}]", int(port))
        for name in self.extra_args:
            if name not in SERVICE_NAMES:
                raise ValueError(
                    f"extra_args: unknown service {name!r}; expected one of {', '.join(SERVICE_NAMES)}"
                )
        if self.topology not in TOPOLOGIES:
            raise ValueError(f"topology: must be one of {', '.join(TOPOLOGIES)}, got {self.topology!r}")
        for name, count in self.replicas.items():
            if name not in REPLICABLE:
                raise ValueError(f"replicas: {name!r} cannot be replicated; only {', '.join(REPLICABLE)}")
            if not 1 <= int(count) <= 16:
                raise ValueError(f"replicas[{name!r}]: must be in [1, 16], got {count}")
        if self.topology == "shared" and self.replicas.get("policy", 1) > 1:
            raise ValueError(
                "replicas: policy has no process of its own in the shared topology (each embedding replica serves "
                "Policy on its backbone); use embedding=N, or topology separate for policy replicas"
            )
        if self.startup_timeout_s <= 0:
            raise ValueError(f"startup_timeout_s: must be > 0, got {self.startup_timeout_s}")
        if self.cpu_threads < 1:
            raise ValueError(f"cpu_threads: must be >= 1, got {self.cpu_threads}")
        if self.stop_grace_s < 0:
            raise ValueError(f"stop_grace_s: must be >= 0, got {self.stop_grace_s}")
        if self.checkpoint and not Path(self.checkpoint).exists() and not HUB_ID.fullmatch(self.checkpoint):
            raise ValueError(f"checkpoint: {self.checkpoint} does not exist (and is not a hub id OWNER/NAME)")
        if self.bundle and not Path(self.bundle).exists():
            raise ValueError(f"bundle: {self.bundle} does not exist")
        if self.tls_dir and not Path(self.tls_dir).is_dir():
            raise ValueError(f"tls_dir: {self.tls_dir} is not a directory (make one with `att certs --out`)")
        if self.auth_tokens and not Path(self.auth_tokens).is_file():
            raise ValueError(
                f"auth_tokens: {self.auth_tokens} is not a file (make one with `att tokens add`)"
            )

    @property
    def processes(self) -> tuple[str, ...]:
        """The services started as processes of their own (shared: Policy lives in the embedding process)."""
        return tuple(n for n in SERVICE_NAMES if n != "policy" or self.topology == "separate")

    def serves(self, service: str) -> str:
        """The process that serves ``service`` (shared: embedding serves policy)."""
        return "embedding" if service == "policy" and self.topology == "shared" else service

    @property
    def run_path(self) -> Path:
        return Path(self.run_dir) if self.run_dir else default_run_dir()

    @property
    def bundle_root_path(self) -> Path:
        """The registry every bundle-holding service reloads from (absolute: the services may run elsewhere)."""
        return bundle_root(self.bundle_root).resolve()

    @property
    def stack_tokens_path(self) -> Path | None:
        """The token file the services read: the user's tokens and the stack's own service token (auth only)."""
        return self.run_path / STACK_TOKENS_FILE if self.auth_tokens else None

    def port(self, service: str) -> int:
        """Flag, then ATT_<NAME>_PORT, then the default."""
        if service in self.ports:
            return int(self.ports[service])
        from_env = env_port(service)
        if from_env is not None:
            _check_port(f"{ENV_PREFIX}{service.upper()}_PORT", from_env)
            return from_env
        return DEFAULT_PORTS[service]

    def metrics_port(self, service: str) -> int:
        if service in self.metrics_ports:
            return int(self.metrics_ports[service])
        from_env = env_port(service, metrics=True)
        if from_env is not None:
            _check_port(f"{ENV_PREFIX}{service.upper()}_METRICS_PORT", from_env)
            return from_env
        return DEFAULT_METRICS_PORTS[service]


# ---------------------------------------------------------------------------------------------------------------
# Ports


def free_port(host: str = "127.0.0.1") -> int:
    """A port nothing listens on right now (the OS's choice for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def resolve_ports(config: StackConfig) -> tuple[dict[str, int], dict[str, int]]:
    """Concrete (gRPC, metrics) ports per service; 0 becomes a free port, duplicates are refused."""
    ports = {name: config.port(name) for name in SERVICE_NAMES}
    metrics = {name: config.metrics_port(name) for name in SERVICE_NAMES}
    taken: dict[int, str] = {}
    for label, table in (("port", ports), ("metrics port", metrics)):
        for name in SERVICE_NAMES:
            if table[name] == 0:
                continue
            other = taken.get(table[name])
            if other is not None:
                raise StackError(f"{name} {label} {table[name]} is also used by {other}")
            taken[table[name]] = f"{name} {label}"
    for table in (ports, metrics):
        for name in SERVICE_NAMES:
            while table[name] == 0:
                candidate = free_port(config.host)
                if candidate not in taken:
                    table[name] = candidate
                    taken[candidate] = name
    return ports, metrics


def replica_ports(
    config: StackConfig, ports: Mapping[str, int], metrics: Mapping[str, int]
) -> dict[str, tuple[int, int]]:
    """(gRPC, metrics) ports of each extra replica (``policy-2``: ...), consecutive after the stack's highest
    ports; free ports when the services' own are chosen freely (0)."""
    names = [replica_name(s, i) for s in REPLICABLE for i in range(1, config.replicas.get(s, 1))]
    grpc_next, metrics_next = max(ports.values()) + 1, max(metrics.values()) + 1
    taken = set(ports.values()) | set(metrics.values())
    out: dict[str, tuple[int, int]] = {}
    for name in names:
        if any(config.port(s) == 0 for s in SERVICE_NAMES):
            pair = []
            while len(pair) < 2:
                candidate = free_port(config.host)
                if candidate not in taken:
                    taken.add(candidate)
                    pair.append(candidate)
            out[name] = (pair[0], pair[1])
        else:
            out[name] = (grpc_next, metrics_next)
            grpc_next, metrics_next = grpc_next + 1, metrics_next + 1
    clash = {p for pair in out.values() for p in pair} & (set(ports.values()) | set(metrics.values()))
    if clash:
        raise StackError(f"replica ports {sorted(clash)} are the services' own; move the services' ports")
    return out


def replica_targets(
    config: StackConfig, service: str, ports: Mapping[str, int], extra: Mapping[str, tuple[int, int]]
) -> str:
    """``service``'s target for its callers: one host:port, or the comma list of all its replicas."""
    names = [replica_name(service, i) for i in range(config.replicas.get(service, 1))]
    return ",".join(f"{config.host}:{ports[service] if n == service else extra[n][0]}" for n in names)


def port_in_use(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, port)) == 0


# ---------------------------------------------------------------------------------------------------------------
# What each service is started with


@dataclass(frozen=True)
class Artifacts:
    """Model and bundle paths the services load (resolved by :mod:`tools.stack.artifacts`)."""

    checkpoint: str
    bundle: str
    bundle_kind: str  # "configured" | "demo" | "bootstrap" | "collection" (no bundle)


def config_class(name: str) -> type:
    module, cls = CONFIG_CLASSES[name]
    return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return]


def parse_service_options(name: str, argv: Sequence[str]) -> argparse.Namespace:
    """The options of ``name``'s own command line in ``argv``, parsed by its config parser (only those given).

    A bad one is refused with the parser's message, naming the option.
    """
    try:
        return config_parser(config_class(name), exit_on_error=False).parse_args(list(argv))
    except ConfigError as exc:
        raise StackError(f"{name}: {exc}") from None


def service_config(
    name: str,
    config: StackConfig,
    ports: Mapping[str, int],
    metrics: Mapping[str, int],
    artifacts: Artifacts,
    options: argparse.Namespace,
    *,
    stack_threads: bool = True,
    targets: Mapping[str, str] | None = None,
) -> Any:
    """``name``'s configuration: the stack's wiring, then ``options`` (the user's, which win).

    ``stack_threads``: on the CPU, embedding and policy get ``config.cpu_threads`` torch threads.
    """
    cls = config_class(name)
    target = {peer: f"{config.host}:{ports[peer]}" for peer in SERVICE_NAMES} | dict(targets or {})
    tokens = config.stack_tokens_path
    server = dataclasses.replace(
        field_default(cls, "server"),
        host=config.host,
        port=ports[name],
        metrics_port=metrics[name],
        tls_dir=str(Path(config.tls_dir).resolve()) if config.tls_dir else None,
        auth_tokens=str(tokens.resolve()) if tokens is not None else None,
    )
    values: dict[str, Any] = {"server": server}
    if name == "gateway":
        # The bundle is loaded only with route_in_process (the router's, so both route alike).
        values |= {
            "embedding_target": target["embedding"],
            "scoring_target": target["scoring"],
            "router_target": target["router"],
            "policy_target": target[config.serves("policy")],
            "episode_store": str(config.run_path / "episodes"),
            "bundle": artifacts.bundle,
            "bundle_root": str(config.bundle_root_path),
        }
    elif name == "router":
        values |= {
            "bundle": artifacts.bundle,
            "bundle_root": str(config.bundle_root_path),
            "embedding_target": target["embedding"],
            "scoring_target": target["scoring"],
        }
    elif name == "scoring":
        values |= {"bundle": artifacts.bundle, "bundle_root": str(config.bundle_root_path)}
    else:
        backbone = dataclasses.replace(
            field_default(cls, "backbone"), checkpoint=artifacts.checkpoint, device=config.device
        )
        if stack_threads and config.device == "cpu":
            # Embedding and policy share the machine's cores with each other and the robot client.
            backbone = dataclasses.replace(backbone, num_threads=config.cpu_threads)
        values["backbone"] = backbone
        if name == "embedding" and config.topology == "shared":
            values["serve_policy"] = True
        if name == "policy":
            values["backend"] = "lerobot"
    try:
        return dataclass_from_args(cls, options, values=values)
    except ValueError as exc:
        raise StackError(f"{name}: {exc}") from None
