"""Starting and stopping the stack's processes: start, wait for SERVING, stop; pid files, logs and stack.json.

``stack_up`` starts ``python -m services.<name>`` for the services at once (four in the default shared topology,
where the embedding process also serves Policy; five with ``topology="separate"``), each with its gRPC and metrics
ports, and waits until every one answers SERVING on grpc.health.v1. Pid files, logs and a ``stack.json``
describing the running stack live in the run dir; ``stack_down`` stops what that file names (SIGTERM, then
SIGKILL after a grace); ``restart_service`` stops and starts one service with its argv and ports as before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from att_wire.channel import ChannelSecurity, create_channel
from att_wire.options import to_argv
from services.common.bundles import NEXT_STEPS
from tools.stack.artifacts import bundle_is_bootstrap, resolve_artifacts
from tools.stack.config import (
    ENV_PREFIX,
    REPLICABLE,
    SERVICE_NAMES,
    STACK_TOKENS_FILE,
    Artifacts,
    StackConfig,
    StackError,
    default_run_dir,
    parse_service_options,
    port_in_use,
    replica_ports,
    replica_targets,
    resolve_ports,
    service_config,
    service_of,
)
from tools.stack.security import check_tls_dir, inherited_service_env, probe_security, write_stack_tokens

logger = logging.getLogger(__name__)

STATE_FILE = "stack.json"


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
        return f"services.{service_of(self.name)}"


@dataclass
class Stack:
    """A running stack: its processes and where to reach them."""

    run_dir: Path
    host: str
    services: list[ServiceProcess]
    artifacts: Artifacts
    tls_dir: str | None = None  # the certificates folder every service serves TLS with
    auth: bool = False  # whether every service requires tokens
    topology: str = "shared"  # shared: the embedding process serves Policy too (tools/stack/config.py)

    def target(self, name: str) -> str:
        """Where ``name``'s API is reached (shared topology: Policy at the embedding process)."""
        if name == "policy" and self.topology == "shared":
            name = "embedding"
        return f"{self.host}:{self.by_name(name).port}"

    def by_name(self, name: str) -> ServiceProcess:
        for proc in self.services:
            if proc.name == name:
                return proc
        raise KeyError(name)


def service_argv(python: str, name: str, config: Any) -> list[str]:
    """``python -m services.<name>`` with the options that rebuild its configuration object."""
    return [python, "-m", f"services.{name}", *to_argv(config)]


# ---------------------------------------------------------------------------------------------------------------
# Health


def health_status(target: str, timeout_s: float = 1.0, security: ChannelSecurity | None = None) -> str:
    """grpc.health.v1 status of the server as a whole ("SERVING", "NOT_SERVING", ...) or "UNREACHABLE";
    over TLS with ``security`` (:func:`probe_security`)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with create_channel(target, **(security or {})) as channel:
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


def clear_state(run_dir: Path, procs: Sequence[ServiceProcess]) -> None:
    """Removes the pid files of ``procs`` and stack.json."""
    for proc in procs:
        with contextlib.suppress(FileNotFoundError):
            (run_dir / f"{proc.name}.pid").unlink()
    with contextlib.suppress(FileNotFoundError):
        (run_dir / STATE_FILE).unlink()
    with contextlib.suppress(FileNotFoundError):  # the service token's hash dies with the stack
        (run_dir / STACK_TOKENS_FILE).unlink()


def _start_process(
    name: str,
    argv: list[str],
    run_dir: Path,
    port: int,
    metrics_port: int,
    environ: Mapping[str, str] | None = None,
) -> ServiceProcess:
    """Starts one service; ``environ`` is added to this process's environment (deploy wiring: the service token)."""
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{name}.log"
    env = dict(os.environ) | dict(environ or {})
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    with open(log_path, "ab") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n".encode())
        log.flush()
        # A session of its own: the service outlives `att stack up` and ignores the terminal's Ctrl-C.
        popen = subprocess.Popen(  # noqa: S603  argv is a list built from the stack config, no shell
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


def wait_serving(
    procs: Sequence[ServiceProcess],
    host: str,
    timeout_s: float,
    *,
    poll_s: float = 0.25,
    security: ChannelSecurity | None = None,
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
            status[name] = health_status(
                f"{host}:{proc.port}", timeout_s=min(1.0, max(0.05, poll_s)), security=security
            )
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


# ---------------------------------------------------------------------------------------------------------------
# up / down / status


def write_prometheus_config(
    run_dir: Path, host: str, metrics: Mapping[str, int], replicas: Mapping[str, int] | None = None
) -> Path:
    """A scrape config for this stack's metrics ports (``metrics``: the processes started; ``replicas``: the
    extra replicas'), with deploy/prometheus/rules.yml when it is found."""
    rules = Path(__file__).resolve().parents[2] / "deploy" / "prometheus" / "rules.yml"
    lines = [
        "# Written by `att stack up`: scrapes this local stack.",
        "global:",
        "  scrape_interval: 5s",
        "  evaluation_interval: 5s",
    ]
    if rules.exists():
        lines += ["rule_files:", f"  - {json.dumps(str(rules))}"]
    lines.append("scrape_configs:")
    for name in metrics:
        lines += [
            f"  - job_name: att-{name}",
            "    static_configs:",
            f"      - targets: [{json.dumps(f'{host}:{metrics[name]}')}]",
            f"        labels: {{service: {name}, replica: {name}}}",
        ]
        for replica, port in (replicas or {}).items():  # one job per service: its replicas are its targets
            if service_of(replica) == name:
                lines += [
                    f"      - targets: [{json.dumps(f'{host}:{port}')}]",
                    f"        labels: {{service: {name}, replica: {replica}}}",
                ]
    path = run_dir / "prometheus.yml"
    path.write_text("\n".join(lines) + "\n")
    return path


def running_services(run_dir: Path) -> list[ServiceProcess]:
    return [p for p in read_state(run_dir) if _is_our_process(p)]


def stack_up(config: StackConfig, *, progress: bool = True) -> Stack:
    """Starts the services (``config.processes``), waits until all are SERVING; on failure stops what it started."""
    run_dir = config.run_path
    run_dir.mkdir(parents=True, exist_ok=True)
    already = running_services(run_dir)
    if already:
        names = ", ".join(f"{p.name} (pid {p.pid})" for p in already)
        raise StackError(f"a stack already runs from {run_dir}: {names}; run `att stack down` first")
    ports, metrics = resolve_ports(config)
    extra = replica_ports(config, ports, metrics)
    for name, (port, metrics_port) in extra.items():
        for label, taken in (("port", port), ("metrics port", metrics_port)):
            if port_in_use(config.host, taken):
                raise StackError(f"{name} {label} {config.host}:{taken} is already in use; free it")
    for name in config.processes:
        for label, port in (("port", ports[name]), ("metrics port", metrics[name])):
            if port_in_use(config.host, port):
                raise StackError(
                    f"{name} {label} {config.host}:{port} is already in use; free it or choose another "
                    f"(--{name}-{'metrics-' if label != 'port' else ''}port or "
                    f"{ENV_PREFIX}{name.upper()}_{'METRICS_' if label != 'port' else ''}PORT)"
                )
    # The user's options and the security files are checked before the artifacts, which may take minutes to build.
    options = {name: parse_service_options(name, config.extra_args.get(name, ())) for name in SERVICE_NAMES}
    if config.topology == "shared" and config.extra_args.get("policy"):
        raise StackError(
            "policy: --service-arg policy=... has no process to go to in the shared topology (the embedding "
            "process serves Policy); pass embedding=... or use --topology separate"
        )
    security = check_tls_dir(config.tls_dir)
    artifacts = resolve_artifacts(config, progress=progress)
    # Replicated services are reached by the list of their replicas' targets (the gateway keeps a channel each)
    targets = {s: replica_targets(config, s, ports, extra) for s in REPLICABLE}
    configs = {
        name: service_config(name, config, ports, metrics, artifacts, options[name], targets=targets)
        for name in config.processes
    }
    argvs = {name: service_argv(config.python, name, configs[name]) for name in config.processes}
    # Every process that holds a bundle, which a promotion must reach (`att bundles promote`).
    holders = ["scoring", "router"] + (["gateway"] if configs["gateway"].route_in_process else [])
    for name, (port, metrics_port) in extra.items():
        service = service_of(name)
        argvs[name] = service_argv(
            config.python,
            service,
            service_config(
                service,
                config,
                dict(ports) | {service: port},
                dict(metrics) | {service: metrics_port},
                artifacts,
                options[service],
                targets=targets,
            ),
        )
    all_ports = {n: (ports[n], metrics[n]) for n in config.processes} | extra
    procs: list[ServiceProcess] = []
    try:
        service_env = write_stack_tokens(config)
        for name, (port, metrics_port) in all_ports.items():
            procs.append(_start_process(name, argvs[name], run_dir, port, metrics_port, service_env))
            logger.info("started %s (pid %d), log %s", name, procs[-1].pid, procs[-1].log)
        tls_dir = str(Path(config.tls_dir).resolve()) if config.tls_dir else None
        # Where clients find the TLS folder and whether they need a token (never the token itself).
        _write_state(
            run_dir,
            procs,
            {
                "host": config.host,
                "artifacts": dataclasses.asdict(artifacts),
                "tls_dir": tls_dir,
                "auth": bool(config.auth_tokens),
                "bundle_root": str(config.bundle_root_path),
                "bundle_holders": holders,
                "topology": config.topology,
            },
        )
        wait_serving(procs, config.host, config.startup_timeout_s, security=security)
    except BaseException:
        stop_processes(procs, config.stop_grace_s)
        clear_state(run_dir, procs)
        raise
    write_prometheus_config(
        run_dir,
        config.host,
        {name: metrics[name] for name in config.processes},
        {n: m for n, (_p, m) in extra.items()},
    )
    return Stack(run_dir, config.host, procs, artifacts, tls_dir, bool(config.auth_tokens), config.topology)


def stack_down(run_dir: Path | None = None, grace_s: float = 20.0) -> list[ServiceProcess]:
    """Stops the stack recorded in ``run_dir``; returns the processes that were still running."""
    run_dir = run_dir or default_run_dir()
    procs = read_state(run_dir)
    live = [p for p in procs if _is_our_process(p)]
    stop_processes(live, grace_s)
    clear_state(run_dir, procs)
    return live


def restart_service(
    name: str, run_dir: Path | None = None, *, grace_s: float = 20.0, timeout_s: float = 600.0
) -> ServiceProcess:
    """Stops one service of the running stack (if it still runs) and starts it again with the same argv, hence
    the same ports, the others untouched; waits until it is SERVING and records its new pid in stack.json."""
    run_dir = run_dir or default_run_dir()
    state_path = run_dir / STATE_FILE
    procs = read_state(run_dir)
    if not procs:
        raise StackError(f"no stack recorded in {run_dir}; start one with `att stack up`")
    try:
        old = next(p for p in procs if p.name == name)
    except StopIteration:
        if name == "policy" and any(p.name == "embedding" for p in procs):
            raise StackError(
                "name: policy is served by the embedding process in this stack (shared topology); "
                "restart embedding"
            ) from None
        raise StackError(
            f"name: {name!r} is not a service of the stack in {run_dir} ({', '.join(p.name for p in procs)})"
        ) from None
    extra = {k: v for k, v in json.loads(state_path.read_text()).items() if k != "services"}
    host = str(extra.get("host", "127.0.0.1"))
    security = probe_security(extra.get("tls_dir"))
    # with tokens on, the service token lives only in the running services' environment: take it from a sibling
    environ = inherited_service_env([p.pid for p in procs if p.name != name]) if extra.get("auth") else {}
    stop_processes([old], grace_s)  # only if it is still ours: a recycled pid is left alone
    for label, port in (("port", old.port), ("metrics port", old.metrics_port)):
        deadline = time.monotonic() + grace_s
        while port_in_use(host, port) and time.monotonic() < deadline:
            time.sleep(0.1)  # the old process's sockets may take a moment to close
        if port_in_use(host, port):
            raise StackError(f"{name} {label} {host}:{port} is still in use; cannot restart {name} on it")
    new = _start_process(name, list(old.argv), run_dir, old.port, old.metrics_port, environ)
    logger.info("restarted %s (pid %d, was %d), log %s", name, new.pid, old.pid, new.log)
    _write_state(run_dir, [new if p.name == name else p for p in procs], extra)
    wait_serving([new], host, timeout_s, security=security)
    _restore_promoted_bundle(name, f"{host}:{new.port}", extra, security)
    return new


def _restore_promoted_bundle(
    name: str, target: str, state: Mapping[str, Any], security: ChannelSecurity
) -> None:
    """A restarted bundle holder comes back with its startup argv: give it the bundle promoted since, if any."""
    from tools.bundles import Holder, RegistryError, in_service, read_registry, reload_everywhere

    if name not in (state.get("bundle_holders") or ()) or not state.get("bundle_root"):
        return
    promoted = in_service(read_registry(Path(state["bundle_root"])))
    if promoted is None:
        return
    if state.get("auth"):  # the stack's own token may not swap bundles (admin only)
        logger.warning("%s restarted on its startup bundle: run `att bundles promote %s`", name, promoted)
        return
    try:
        reload_everywhere([Holder(name, target)], promoted, security)
        logger.info("%s restarted, back on the promoted bundle %s", name, promoted)
    except RegistryError as exc:
        logger.warning("%s restarted but the promoted bundle %s was refused: %s", name, promoted, exc)


def stack_status(run_dir: Path | None = None) -> list[dict[str, Any]]:
    """One row per recorded service: name, pid, alive, health, target, metrics, log."""
    run_dir = run_dir or default_run_dir()
    rows = []
    state_path = run_dir / STATE_FILE
    state = json.loads(state_path.read_text()) if state_path.exists() else {}
    host = state.get("host", "127.0.0.1")
    security = probe_security(state.get("tls_dir"))
    for proc in read_state(run_dir):
        alive = _is_our_process(proc)
        target = f"{host}:{proc.port}"
        rows.append(
            {
                "name": proc.name,
                "pid": proc.pid,
                "alive": alive,
                "target": target,
                "health": health_status(target, security=security) if alive else "STOPPED",
                "metrics": f"http://{host}:{proc.metrics_port}/metrics",
                "log": proc.log,
            }
        )
    return rows


def describe(stack: Stack) -> str:
    lines = [f"att stack is up (run dir {stack.run_dir}):"]
    for proc in stack.services:
        lines.append(
            f"  {proc.name:<10} {stack.host}:{proc.port:<6} metrics http://{stack.host}:{proc.metrics_port}/metrics"
            f"  pid {proc.pid}  log {proc.log}"
        )
    if stack.topology == "shared":
        lines.append(
            f"  policy     served by embedding at {stack.target('policy')} (one backbone, one vision pass)"
        )
    lines.append(f"  checkpoint {stack.artifacts.checkpoint}")
    if stack.artifacts.bundle_kind == "collection":
        lines.append(
            "  bundle     none: COLLECTION MODE (StartEpisode is refused until a bundle is promoted)"
        )
        lines.append(f"        next: {NEXT_STEPS}")
    else:
        lines.append(f"  bundle     {stack.artifacts.bundle} ({stack.artifacts.bundle_kind})")
    if stack.artifacts.bundle and (
        stack.artifacts.bundle_kind == "bootstrap" or bundle_is_bootstrap(stack.artifacts.bundle)
    ):
        lines.append(
            "  NOTE: bootstrap bundle, labelled by source (LIBERO base = Act, PRO swap/task = Abstain),"
        )
        lines.append("        not by rollout outcome; run `make demo` for an outcome-calibrated bundle.")
    if stack.tls_dir:
        lines.append(f"  TLS        {stack.tls_dir} (clients: --tls-ca ca.pem, and client.pem/key if mutual)")
    if stack.auth:
        lines.append(
            "  tokens     required (clients: --token or ATT_TOKEN; the internal hops use the stack's own)"
        )
    lines.append(
        f"  robot controllers connect to the gateway at {stack.target('gateway')}; stop with `make down`"
    )
    return "\n".join(lines)
