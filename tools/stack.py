"""The local stack: the five services as local processes (`att stack up|down|status`, `att serve NAME`).

``att stack up`` starts ``python -m services.<name>`` for gateway, embedding, scoring, router and policy, each
with its gRPC and metrics ports, waits until every one answers SERVING on grpc.health.v1 and prints where they
are. Pid files, logs and a ``stack.json`` describing the running stack live in the run dir
(``$ATT_CACHE_DIR/stack``, default ``./.cache/stack``); ``att stack down`` stops what that file names
(SIGTERM, then SIGKILL after a grace).

With no checkpoint configured, embedding and policy run the offline tiny SmolVLA (built once and cached by
``testing.checkpoints``); with no bundle configured, scoring and router use the outcome-labelled bundle
of ``make demo`` when it exists and otherwise the bootstrap bundle of :mod:`tools.bootstrap`
(labelled by source, and saying so in its manifest).

Ports: flag > environment variable (deploy wiring, e.g. ``ATT_GATEWAY_PORT``, ``ATT_SCORING_METRICS_PORT``) >
default (gateway 50051, embedding 50052, scoring 50053, router 50054, policy 50055; metrics 9101..9105).
Port 0 means "a free port", chosen here before the processes start so the gateway knows where its peers are.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common.config import TRUE_WORDS, cache_dir

logger = logging.getLogger(__name__)

# Start order matters only for readability of logs: all start at once and come up in parallel.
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
STATE_FILE = "stack.json"
ENV_PREFIX = "ATT_"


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


@dataclass
class StackConfig:
    """Where the local stack runs and what it serves. Unset ports come from ATT_<NAME>_PORT or the defaults."""

    run_dir: str = field(
        default="", metadata={"help": "pid files, logs and stack.json (default: $ATT_CACHE_DIR/stack)"}
    )
    host: str = field(default="127.0.0.1", metadata={"help": "address every service binds and is reached at"})
    ports: dict[str, int] = field(
        default_factory=dict,
        metadata={"help": "gRPC port per service; 0 = a free port; missing = env/default"},
    )
    metrics_ports: dict[str, int] = field(
        default_factory=dict,
        metadata={"help": "Prometheus port per service; 0 = a free port; missing = env/default"},
    )
    checkpoint: str = field(
        default="",
        metadata={"help": "backbone checkpoint for embedding and policy (default: the offline tiny SmolVLA)"},
    )
    bundle: str = field(
        default="",
        metadata={"help": "calibration bundle for scoring and router (default: demo's, else bootstrap)"},
    )
    device: str = field(default="cpu", metadata={"help": "torch device for embedding and policy"})
    cpu_threads: int = field(default=1, metadata={"help": "torch threads of embedding and policy on the CPU"})
    startup_timeout_s: float = field(
        default=600.0, metadata={"help": "seconds to wait for every service to report SERVING"}
    )
    stop_grace_s: float = field(
        default=20.0, metadata={"help": "seconds between SIGTERM and SIGKILL on stop"}
    )
    extra_args: dict[str, list[str]] = field(
        default_factory=dict,
        metadata={"help": "more command-line flags per service, passed through unchanged"},
    )
    python: str = field(default=sys.executable, metadata={"help": "interpreter that runs the services"})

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
        if self.startup_timeout_s <= 0:
            raise ValueError(f"startup_timeout_s: must be > 0, got {self.startup_timeout_s}")
        if self.cpu_threads < 1:
            raise ValueError(f"cpu_threads: must be >= 1, got {self.cpu_threads}")
        if self.stop_grace_s < 0:
            raise ValueError(f"stop_grace_s: must be >= 0, got {self.stop_grace_s}")
        if self.checkpoint and not Path(self.checkpoint).exists():
            raise ValueError(f"checkpoint: {self.checkpoint} does not exist")
        if self.bundle and not Path(self.bundle).exists():
            raise ValueError(f"bundle: {self.bundle} does not exist")

    @property
    def run_path(self) -> Path:
        return Path(self.run_dir) if self.run_dir else default_run_dir()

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


@dataclass
class ServiceProcess:
    """One started service, as recorded in stack.json."""

    name: str
    pid: int
    port: int
    metrics_port: int
    log: str
    argv: list[str]

    @property
    def module(self) -> str:
        return f"services.{self.name}"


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


def _port_in_use(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex((host, port)) == 0


# ---------------------------------------------------------------------------------------------------------------
# What each service is started with


@dataclass(frozen=True)
class Artifacts:
    """Model and bundle paths the services load."""

    checkpoint: str
    bundle: str
    bundle_kind: str  # "configured" | "demo" | "bootstrap"


def demo_bundle_path() -> Path:
    """Where ``make demo`` leaves its outcome-labelled bundle (preferred over the bootstrap when present)."""
    return cache_dir() / "demo" / "bundle"


def resolve_checkpoint(config: StackConfig) -> str:
    """The configured checkpoint, or the offline tiny SmolVLA (built once into $ATT_CACHE_DIR/checkpoints)."""
    if config.checkpoint:
        return config.checkpoint
    from testing.checkpoints import tiny_smolvla_checkpoint

    return str(tiny_smolvla_checkpoint(cache_dir() / "checkpoints"))


def resolve_bundle(config: StackConfig, checkpoint: str, *, progress: bool = True) -> tuple[str, str]:
    """(bundle path, kind): the configured one, else demo's outcome-labelled one, else the cached bootstrap."""
    if config.bundle:
        return config.bundle, "configured"
    demo = demo_bundle_path()
    if not config.checkpoint and (demo / "manifest.json").exists():
        return str(demo), "demo"
    if config.checkpoint:
        raise StackError(
            "bundle: a checkpoint was given without a bundle; the bootstrap bundle is built for the offline tiny "
            "backbone only. Pass --bundle (a bundle calibrated on this checkpoint's embeddings)."
        )
    from tools.bootstrap import bootstrap_bundle

    return str(
        bootstrap_bundle(Path(checkpoint), cache_dir(), device=config.device, progress=progress)
    ), "bootstrap"


def resolve_artifacts(config: StackConfig, *, progress: bool = True) -> Artifacts:
    """The configured checkpoint and bundle, or the offline defaults (built once and cached)."""
    checkpoint = resolve_checkpoint(config)
    bundle, kind = resolve_bundle(config, checkpoint, progress=progress)
    return Artifacts(checkpoint, bundle, kind)


def service_argv(
    name: str, config: StackConfig, ports: Mapping[str, int], metrics: Mapping[str, int], artifacts: Artifacts
) -> list[str]:
    """``python -m services.<name>`` and its flags (the service's own ``--server-*`` and config options)."""
    host = config.host
    target = {peer: f"{host}:{ports[peer]}" for peer in SERVICE_NAMES}
    argv = [
        config.python,
        "-m",
        f"services.{name}",
        "--server-host",
        host,
        "--server-port",
        str(ports[name]),
        "--server-metrics-port",
        str(metrics[name]),
    ]
    argv += _SERVICE_FLAGS[name](config, target, artifacts)
    argv += list(config.extra_args.get(name, ()))
    return argv


def _backbone_flags(config: StackConfig, artifacts: Artifacts) -> list[str]:
    flags = ["--backbone-checkpoint", artifacts.checkpoint, "--backbone-device", config.device]
    if config.device == "cpu":
        # Embedding and policy share the machine's cores with each other and the robot client.
        flags += ["--backbone-num-threads", str(config.cpu_threads)]
    return flags


def _embedding_flags(config: StackConfig, target: Mapping[str, str], artifacts: Artifacts) -> list[str]:
    return _backbone_flags(config, artifacts)


def _policy_flags(config: StackConfig, target: Mapping[str, str], artifacts: Artifacts) -> list[str]:
    return ["--backend", "lerobot", *_backbone_flags(config, artifacts)]


def _scoring_flags(config: StackConfig, target: Mapping[str, str], artifacts: Artifacts) -> list[str]:
    return ["--bundle", artifacts.bundle]


def _router_flags(config: StackConfig, target: Mapping[str, str], artifacts: Artifacts) -> list[str]:
    return [
        "--bundle",
        artifacts.bundle,
        "--embedding-target",
        target["embedding"],
        "--scoring-target",
        target["scoring"],
    ]


def _gateway_flags(config: StackConfig, target: Mapping[str, str], artifacts: Artifacts) -> list[str]:
    # The bundle is loaded only with --route-in-process true (the router's, so both route alike).
    return [
        "--embedding-target",
        target["embedding"],
        "--scoring-target",
        target["scoring"],
        "--router-target",
        target["router"],
        "--policy-target",
        target["policy"],
        "--episode-store",
        str(config.run_path / "episodes"),
        "--bundle",
        artifacts.bundle,
    ]


def gateway_routes_in_process(argv: Sequence[str]) -> bool:
    """Whether the gateway's flags turn on ``route_in_process`` (``--route-in-process[=]true``; the last wins)."""
    value = ""
    for i, arg in enumerate(argv):
        if arg == "--route-in-process" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith("--route-in-process="):
            value = arg.split("=", 1)[1]
    return value.strip().lower() in TRUE_WORDS


_SERVICE_FLAGS: dict[str, Callable[[StackConfig, Mapping[str, str], Artifacts], list[str]]] = {
    "gateway": _gateway_flags,
    "embedding": _embedding_flags,
    "scoring": _scoring_flags,
    "router": _router_flags,
    "policy": _policy_flags,
}


# ---------------------------------------------------------------------------------------------------------------
# Health


def health_status(target: str, timeout_s: float = 1.0) -> str:
    """grpc.health.v1 status of the server as a whole ("SERVING", "NOT_SERVING", ...) or "UNREACHABLE"."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(target) as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=""), timeout=timeout_s
            )
        except grpc.RpcError as exc:
            return (
                "UNREACHABLE"
                if exc.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
                else exc.code().name
            )
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def _log_tail(path: str | Path, lines: int = 15) -> str:
    try:
        text = Path(path).read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + line for line in text[-lines:])


# ---------------------------------------------------------------------------------------------------------------
# Processes


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (exited, not yet reaped by its parent) counts as gone.
    with contextlib.suppress(OSError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.rpartition(")")[2].split()[0] == "Z":
            return False
    return True


def _is_our_process(proc: ServiceProcess) -> bool:
    """The pid still runs ``-m services.<name>`` (a recycled pid belonging to something else is left alone)."""
    if not _pid_alive(proc.pid):
        return False
    try:
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return True  # no /proc: trust the pid file
    return proc.module.encode() in cmdline


def read_state(run_dir: Path) -> list[ServiceProcess]:
    path = run_dir / STATE_FILE
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text())
        return [ServiceProcess(**entry) for entry in data["services"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise StackError(
            f"{path}: unreadable stack state ({exc}); remove it after checking no service runs"
        ) from exc


def _write_state(run_dir: Path, procs: Sequence[ServiceProcess], extra: Mapping[str, Any]) -> None:
    payload = {"services": [dataclasses.asdict(p) for p in procs], **extra}
    tmp = run_dir / f".{STATE_FILE}.tmp"
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(run_dir / STATE_FILE)


def _start_process(name: str, argv: list[str], run_dir: Path, port: int, metrics_port: int) -> ServiceProcess:
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{name}.log"
    env = dict(os.environ)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    with open(log_path, "ab") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n".encode())
        log.flush()
        # A session of its own: the service outlives `att stack up` and ignores the terminal's Ctrl-C.
        popen = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=os.getcwd(),
            start_new_session=True,
        )
    (run_dir / f"{name}.pid").write_text(f"{popen.pid}\n")
    _CHILDREN[popen.pid] = popen
    return ServiceProcess(name, popen.pid, port, metrics_port, str(log_path), argv)


# Popen objects of processes this interpreter started, so that they are reaped (no zombies while we wait).
_CHILDREN: dict[int, subprocess.Popen[bytes]] = {}


def _exited(proc: ServiceProcess) -> int | None:
    """Exit code if the process has ended, else None."""
    popen = _CHILDREN.get(proc.pid)
    if popen is not None:
        return popen.poll()
    return None if _pid_alive(proc.pid) else -1


def _signal(proc: ServiceProcess, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(proc.pid, sig)


def stop_processes(procs: Sequence[ServiceProcess], grace_s: float) -> list[str]:
    """SIGTERM every live one, wait up to ``grace_s``, SIGKILL what remains. Returns what was killed."""
    live = [p for p in procs if _is_our_process(p)]
    for proc in live:
        _signal(proc, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while live and time.monotonic() < deadline:
        live = [p for p in live if _exited(p) is None and _pid_alive(p.pid)]
        if live:
            time.sleep(0.1)
    killed = []
    for proc in live:
        logger.warning("%s (pid %d) did not stop within %.1f s: SIGKILL", proc.name, proc.pid, grace_s)
        _signal(proc, signal.SIGKILL)
        killed.append(proc.name)
    # SIGKILL is not instant either: return only once they are gone (or clearly unkillable).
    deadline = time.monotonic() + 5.0
    while live and time.monotonic() < deadline:
        live = [p for p in live if _exited(p) is None and _pid_alive(p.pid)]
        if live:
            time.sleep(0.05)
    for proc in procs:
        popen = _CHILDREN.pop(proc.pid, None)
        if popen is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                popen.wait(timeout=5.0)
    return killed


# ---------------------------------------------------------------------------------------------------------------
# up / down / status


@dataclass
class Stack:
    """A running stack: its processes and where to reach them."""

    run_dir: Path
    host: str
    services: list[ServiceProcess]
    artifacts: Artifacts

    def target(self, name: str) -> str:
        return f"{self.host}:{self.by_name(name).port}"

    def by_name(self, name: str) -> ServiceProcess:
        for proc in self.services:
            if proc.name == name:
                return proc
        raise KeyError(name)


def wait_serving(
    procs: Sequence[ServiceProcess], host: str, timeout_s: float, *, poll_s: float = 0.25
) -> None:
    """Blocks until every service answers SERVING; raises StackError naming the first that died or stayed down."""
    deadline = time.monotonic() + timeout_s
    pending = {p.name: p for p in procs}
    status: dict[str, str] = {}
    while pending:
        for name, proc in list(pending.items()):
            code = _exited(proc)
            if code is not None:
                raise StackError(
                    f"{name} exited with code {code} before reporting SERVING; log: {proc.log}\n{_log_tail(proc.log)}"
                )
            status[name] = health_status(f"{host}:{proc.port}", timeout_s=min(1.0, max(0.05, poll_s)))
            if status[name] == "SERVING":
                logger.info("%s is SERVING on %s:%d", name, host, proc.port)
                del pending[name]
        if not pending:
            return
        if time.monotonic() >= deadline:
            name, proc = next(iter(pending.items()))
            others = ", ".join(f"{n} ({status.get(n, '?')})" for n in pending if n != name)
            raise StackError(
                f"{name} did not report SERVING within {timeout_s:g} s (last status {status.get(name, '?')}); "
                f"log: {proc.log}"
                + (f"; also not up: {others}" if others else "")
                + f"\n{_log_tail(proc.log)}"
            )
        time.sleep(poll_s)


def write_prometheus_config(run_dir: Path, host: str, metrics: Mapping[str, int]) -> Path:
    """A scrape config for this stack's metrics ports, with deploy/prometheus/rules.yml when it is found."""
    rules = Path(__file__).resolve().parents[1] / "deploy" / "prometheus" / "rules.yml"
    lines = [
        "# Written by `att stack up`: scrapes this local stack.",
        "global:",
        "  scrape_interval: 5s",
        "  evaluation_interval: 5s",
    ]
    if rules.exists():
        lines += ["rule_files:", f"  - {json.dumps(str(rules))}"]
    lines.append("scrape_configs:")
    for name in SERVICE_NAMES:
        lines += [
            f"  - job_name: att-{name}",
            "    static_configs:",
            f"      - targets: [{json.dumps(f'{host}:{metrics[name]}')}]",
            f"        labels: {{service: {name}}}",
        ]
    path = run_dir / "prometheus.yml"
    path.write_text("\n".join(lines) + "\n")
    return path


def running_services(run_dir: Path) -> list[ServiceProcess]:
    return [p for p in read_state(run_dir) if _is_our_process(p)]


def stack_up(config: StackConfig, *, progress: bool = True) -> Stack:
    """Starts the five services, waits until all are SERVING; on any failure stops what it started."""
    run_dir = config.run_path
    run_dir.mkdir(parents=True, exist_ok=True)
    already = running_services(run_dir)
    if already:
        names = ", ".join(f"{p.name} (pid {p.pid})" for p in already)
        raise StackError(f"a stack already runs from {run_dir}: {names}; run `att stack down` first")
    ports, metrics = resolve_ports(config)
    for name in SERVICE_NAMES:
        for label, port in (("port", ports[name]), ("metrics port", metrics[name])):
            if _port_in_use(config.host, port):
                raise StackError(
                    f"{name} {label} {config.host}:{port} is already in use; free it or choose another "
                    f"(--{name}-{'metrics-' if label != 'port' else ''}port or "
                    f"{ENV_PREFIX}{name.upper()}_{'METRICS_' if label != 'port' else ''}PORT)"
                )
    artifacts = resolve_artifacts(config, progress=progress)
    procs: list[ServiceProcess] = []
    try:
        for name in SERVICE_NAMES:
            argv = service_argv(name, config, ports, metrics, artifacts)
            procs.append(_start_process(name, argv, run_dir, ports[name], metrics[name]))
            logger.info("started %s (pid %d), log %s", name, procs[-1].pid, procs[-1].log)
        _write_state(run_dir, procs, {"host": config.host, "artifacts": dataclasses.asdict(artifacts)})
        wait_serving(procs, config.host, config.startup_timeout_s)
    except BaseException:
        stop_processes(procs, config.stop_grace_s)
        _clear_state(run_dir, procs)
        raise
    write_prometheus_config(run_dir, config.host, metrics)
    return Stack(run_dir, config.host, procs, artifacts)


def _clear_state(run_dir: Path, procs: Sequence[ServiceProcess]) -> None:
    for proc in procs:
        with contextlib.suppress(FileNotFoundError):
            (run_dir / f"{proc.name}.pid").unlink()
    with contextlib.suppress(FileNotFoundError):
        (run_dir / STATE_FILE).unlink()


def stack_down(run_dir: Path | None = None, grace_s: float = 20.0) -> list[ServiceProcess]:
    """Stops the stack recorded in ``run_dir``; returns the processes that were still running."""
    run_dir = run_dir or default_run_dir()
    procs = read_state(run_dir)
    live = [p for p in procs if _is_our_process(p)]
    stop_processes(live, grace_s)
    _clear_state(run_dir, procs)
    return live


def stack_status(run_dir: Path | None = None) -> list[dict[str, Any]]:
    """One row per recorded service: name, pid, alive, health, target, metrics, log."""
    run_dir = run_dir or default_run_dir()
    rows = []
    state_path = run_dir / STATE_FILE
    host = json.loads(state_path.read_text()).get("host", "127.0.0.1") if state_path.exists() else "127.0.0.1"
    for proc in read_state(run_dir):
        alive = _is_our_process(proc)
        target = f"{host}:{proc.port}"
        rows.append(
            {
                "name": proc.name,
                "pid": proc.pid,
                "alive": alive,
                "target": target,
                "health": health_status(target) if alive else "STOPPED",
                "metrics": f"http://{host}:{proc.metrics_port}/metrics",
                "log": proc.log,
            }
        )
    return rows


def bundle_is_bootstrap(bundle: str) -> bool:
    """Whether a bundle's manifest marks it as the source-labelled bootstrap (see tools.bootstrap)."""
    try:
        manifest = json.loads((Path(bundle) / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and str(manifest.get("calibration", "")).startswith("bootstrap")


def describe(stack: Stack) -> str:
    lines = [f"att stack is up (run dir {stack.run_dir}):"]
    for proc in stack.services:
        lines.append(
            f"  {proc.name:<10} {stack.host}:{proc.port:<6} metrics http://{stack.host}:{proc.metrics_port}/metrics"
            f"  pid {proc.pid}  log {proc.log}"
        )
    lines.append(f"  checkpoint {stack.artifacts.checkpoint}")
    lines.append(f"  bundle     {stack.artifacts.bundle} ({stack.artifacts.bundle_kind})")
    if stack.artifacts.bundle_kind == "bootstrap" or bundle_is_bootstrap(stack.artifacts.bundle):
        lines.append(
            "  NOTE: bootstrap bundle, labelled by source (LIBERO base = Act, PRO swap/task = Abstain),"
        )
        lines.append("        not by rollout outcome; run `make demo` for an outcome-calibrated bundle.")
    lines.append(
        f"  robot controllers connect to the gateway at {stack.target('gateway')}; stop with `make down`"
    )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# CLI


def _add_port_flags(parser: argparse.ArgumentParser) -> None:
    for name in SERVICE_NAMES:
        parser.add_argument(
            f"--{name}-port",
            type=int,
            default=None,
            help=f"{name} gRPC port (env {ENV_PREFIX}{name.upper()}_PORT, default {DEFAULT_PORTS[name]}; 0 = free)",
        )
        parser.add_argument(
            f"--{name}-metrics-port",
            type=int,
            default=None,
            help=f"{name} metrics port (env {ENV_PREFIX}{name.upper()}_METRICS_PORT, "
            f"default {DEFAULT_METRICS_PORTS[name]}; 0 = free)",
        )


def _extra_arg(text: str) -> tuple[str, str]:
    name, sep, rest = text.partition("=")
    if not sep or name not in SERVICE_NAMES:
        raise argparse.ArgumentTypeError(
            f"--service-arg: expected NAME=FLAG with NAME in {', '.join(SERVICE_NAMES)}"
        )
    return name, rest


def config_from_args(args: argparse.Namespace) -> StackConfig:
    ports = {n: getattr(args, f"{n}_port") for n in SERVICE_NAMES if getattr(args, f"{n}_port") is not None}
    metrics = {
        n: getattr(args, f"{n}_metrics_port")
        for n in SERVICE_NAMES
        if getattr(args, f"{n}_metrics_port") is not None
    }
    extra: dict[str, list[str]] = {}
    for name, flag in args.service_arg or ():
        extra.setdefault(name, []).append(flag)
    return StackConfig(
        run_dir=args.run_dir or "",
        host=args.host,
        ports=ports,
        metrics_ports=metrics,
        checkpoint=args.checkpoint or os.environ.get(f"{ENV_PREFIX}CHECKPOINT", ""),
        bundle=args.bundle or os.environ.get(f"{ENV_PREFIX}BUNDLE", ""),
        device=args.device,
        cpu_threads=args.cpu_threads,
        startup_timeout_s=args.timeout,
        stop_grace_s=args.grace,
        extra_args=extra,
    )


def _cmd_stack(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir()
    try:
        if args.action == "up":
            stack = stack_up(config_from_args(args))
            print(describe(stack))
        elif args.action == "down":
            stopped = stack_down(run_dir, grace_s=args.grace)
            print(
                f"stopped {', '.join(p.name for p in stopped)}"
                if stopped
                else f"no stack runs from {run_dir}"
            )
        else:
            rows = stack_status(run_dir)
            if not rows:
                print(f"no stack recorded in {run_dir}")
                return 1
            for row in rows:
                print(
                    f"{row['name']:<10} {row['health']:<12} {row['target']:<22} pid {row['pid']:<8} "
                    f"{row['metrics']}  log {row['log']}"
                )
            return 0 if all(r["health"] == "SERVING" for r in rows) else 1
    except (StackError, ValueError) as exc:
        print(f"att stack {args.action}: {exc}", file=sys.stderr)
        return 1
    return 0


def serve_argv(name: str, argv: Sequence[str]) -> list[str]:
    """The service's own flags, with the stack's defaults for those not given (ports, checkpoint, bundle, peers).

    ATT_CHECKPOINT / ATT_BUNDLE / ATT_<NAME>_PORT are honoured; only what ``name`` loads is resolved (the
    embedding service never waits for a bootstrap bundle it does not use).
    """
    given = {a.split("=", 1)[0] for a in argv if a.startswith("--")}
    config = StackConfig(
        checkpoint=os.environ.get(f"{ENV_PREFIX}CHECKPOINT", ""),
        bundle=os.environ.get(f"{ENV_PREFIX}BUNDLE", ""),
    )
    ports = {n: config.port(n) for n in SERVICE_NAMES}
    metrics = {n: config.metrics_port(n) for n in SERVICE_NAMES}
    checkpoint = bundle = ""
    if name in ("embedding", "policy") and "--backbone-checkpoint" not in given:
        checkpoint = resolve_checkpoint(config)
    loads_bundle = name in ("scoring", "router") or (name == "gateway" and gateway_routes_in_process(argv))
    if loads_bundle and "--bundle" not in given:
        bundle, kind = resolve_bundle(config, resolve_checkpoint(config) if not config.bundle else "")
        logger.info("%s bundle: %s (%s)", name, bundle, kind)
    defaults = service_argv(name, config, ports, metrics, Artifacts(checkpoint, bundle, ""))[3:]
    if "--backbone-device" in given:
        given.add("--backbone-num-threads")  # the thread default is for the CPU stack only
    filled: list[str] = []
    for flag, value in zip(defaults[::2], defaults[1::2], strict=True):
        if flag not in given and value != "":
            filled += [flag, value]
    return filled + list(argv)


def _cmd_serve(args: argparse.Namespace) -> int:
    argv = list(args.args)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    if not args.no_defaults and not {"-h", "--help"} & set(argv):
        argv = serve_argv(args.name, argv)
    logger.info("serving %s with %s", args.name, " ".join(argv))
    import runpy

    saved = sys.argv
    sys.argv = [f"services.{args.name}", *argv]
    try:
        runpy.run_module(f"services.{args.name}", run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    finally:
        sys.argv = saved
    return 0


def register(subparsers: Any) -> None:
    """Adds `att stack` and `att serve` (whichever the dispatcher has not already added)."""
    existing = getattr(subparsers, "choices", {}) or {}
    if "stack" not in existing:
        stack = subparsers.add_parser(
            "stack",
            help="start / stop the local five-service stack",
            description=__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        stack.add_argument("action", choices=("up", "down", "status"))
        stack.add_argument(
            "--run-dir", default=None, help="pid files, logs, stack.json (default $ATT_CACHE_DIR/stack)"
        )
        stack.add_argument(
            "--host",
            default=os.environ.get(f"{ENV_PREFIX}STACK_HOST", "127.0.0.1"),
            help="address the services bind (env ATT_STACK_HOST)",
        )
        _add_port_flags(stack)
        stack.add_argument(
            "--checkpoint", default=None, help="backbone checkpoint (env ATT_CHECKPOINT; default tiny)"
        )
        stack.add_argument(
            "--bundle",
            default=None,
            help="calibration bundle (env ATT_BUNDLE; default: demo's, else the bootstrap)",
        )
        stack.add_argument("--device", default="cpu", help="torch device for embedding and policy")
        stack.add_argument(
            "--cpu-threads", type=int, default=1, help="torch threads of embedding / policy on CPU"
        )
        stack.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for SERVING")
        # Services take their own shutdown grace (5 s) plus interpreter teardown (torch): seconds on a busy CPU.
        stack.add_argument("--grace", type=float, default=20.0, help="seconds between SIGTERM and SIGKILL")
        stack.add_argument(
            "--service-arg",
            action="append",
            type=_extra_arg,
            metavar="NAME=FLAG",
            help="extra flag for one service, repeatable (e.g. gateway=--episode-ttl-s=60)",
        )
        stack.set_defaults(func=_cmd_stack)
    if "serve" not in existing:
        serve = subparsers.add_parser(
            "serve",
            help="run one service in the foreground",
            description="Runs `python -m services.NAME` in this process; flags not given "
            "get the stack's defaults (ports, tiny checkpoint, bundle, peers).",
        )
        serve.add_argument("name", choices=SERVICE_NAMES)
        serve.add_argument("--no-defaults", action="store_true", help="pass only the flags given")
        serve.add_argument(
            "args", nargs=argparse.REMAINDER, help="the service's own flags (see `--help` after NAME)"
        )
        serve.set_defaults(func=_cmd_serve)


@contextlib.contextmanager
def running_stack(config: StackConfig, *, progress: bool = False) -> Iterator[Stack]:
    """``with running_stack(cfg) as stack:`` - up on enter, down on exit (tests, benchmarks)."""
    stack = stack_up(config, progress=progress)
    try:
        yield stack
    finally:
        stop_processes(stack.services, config.stop_grace_s)
        _clear_state(stack.run_dir, stack.services)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tools.stack stack up`` / ``... serve NAME``: the same commands without the `att` dispatcher."""
    parser = argparse.ArgumentParser(prog="python -m tools.stack")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
