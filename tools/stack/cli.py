"""The local stack: the five services as local processes (`att stack up|down|status`, `att serve NAME`).

``att stack restart NAME`` stops one service and starts it again with the same flags and ports.
``att stack up`` starts ``python -m services.<name>`` for gateway, embedding, scoring and router, each with its
gRPC and metrics ports; the embedding process also serves Policy on the same model (``--topology shared``, the
default: one backbone per GPU, one vision pass per observation), and ``--topology separate`` starts policy as a
fifth process instead (as a fleet runs it), waits until every one answers SERVING on grpc.health.v1 and prints where they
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

Security (docs/deployment.md): ``--tls-dir DIR`` (from ``att certs``) puts all five services and every internal hop
on TLS, mutual when DIR holds ca.pem; ``--auth-tokens FILE`` (from ``att tokens``) makes every service require a
token of a role allowed the call, and the stack makes a service token of its own for the internal hops (in the
children's environment only). stack.json records the TLS folder and whether tokens are on, never a token.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from att_wire.options import to_argv
from tools.stack.artifacts import resolve_bundle, resolve_checkpoint
from tools.stack.config import (
    DEFAULT_METRICS_PORTS,
    DEFAULT_PORTS,
    ENV_PREFIX,
    SERVICE_NAMES,
    TOPOLOGIES,
    Artifacts,
    StackConfig,
    StackError,
    default_run_dir,
    parse_replicas,
    parse_service_options,
    service_config,
)
from tools.stack.supervisor import describe, restart_service, stack_down, stack_status, stack_up

logger = logging.getLogger(__name__)

_BACKBONE_SERVICES = ("embedding", "policy")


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
        bootstrap=args.bootstrap,
        bundle_root=args.bundle_root or os.environ.get(f"{ENV_PREFIX}BUNDLE_ROOT", ""),
        device=args.device,
        cpu_threads=args.cpu_threads,
        startup_timeout_s=args.timeout,
        stop_grace_s=args.grace,
        extra_args=extra,
        topology=args.topology,
        tls_dir=args.tls_dir or "",
        auth_tokens=args.auth_tokens or "",
        replicas=parse_replicas(args.replicas or ""),
    )


def _cmd_stack(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir) if args.run_dir else default_run_dir()
    try:
        if args.action == "up":
            stack = stack_up(config_from_args(args))
            print(describe(stack))
        elif args.action == "restart":
            if not args.name:
                raise StackError("restart: name the service (one of " + ", ".join(SERVICE_NAMES) + ")")
            proc = restart_service(args.name, run_dir, grace_s=args.grace, timeout_s=args.timeout)
            print(f"restarted {proc.name} (pid {proc.pid}) on port {proc.port}")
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
            print(f"mode       {_mode(run_dir)}")
            return 0 if all(r["health"] == "SERVING" for r in rows) else 1
    except (StackError, ValueError) as exc:
        print(f"att stack {args.action}: {exc}", file=sys.stderr)
        return 1
    return 0


def _mode(run_dir: Path) -> str:
    """Collection or routing (on which bundle), from what the stack's bundle holders say they serve."""
    from tools.bundles import RegistryError, read_stack, served_bundles, stack_mode

    try:
        stack = read_stack(run_dir, os.environ.get("ATT_TOKEN") or None)
    except RegistryError as exc:
        return f"unknown: {exc}"
    return stack_mode(served_bundles(stack.holders, stack.security, timeout_s=2.0))


def serve_config(name: str, argv: Sequence[str]) -> Any:
    """The service's configuration from its own flags, with the stack's defaults for those not given (ports,
    checkpoint, bundle, peers).

    ATT_CHECKPOINT / ATT_BUNDLE / ATT_<NAME>_PORT are honoured; only what ``name`` loads is resolved (the
    embedding service never waits for a bootstrap bundle it does not use).
    """
    options = parse_service_options(name, argv)
    given = vars(options)  # the service's parser keeps only the options given
    config = StackConfig(
        checkpoint=os.environ.get(f"{ENV_PREFIX}CHECKPOINT", ""),
        bundle=os.environ.get(f"{ENV_PREFIX}BUNDLE", ""),
    )
    ports = {n: config.port(n) for n in SERVICE_NAMES}
    metrics = {n: config.metrics_port(n) for n in SERVICE_NAMES}
    checkpoint = bundle = ""
    if name in _BACKBONE_SERVICES and "backbone_checkpoint" not in given:
        checkpoint = resolve_checkpoint(config)
    loads_bundle = name in ("scoring", "router") or (
        name == "gateway" and given.get("route_in_process", False)
    )
    if loads_bundle and "bundle" not in given:
        bundle, kind = resolve_bundle(config, resolve_checkpoint(config) if not config.bundle else "")
        logger.info("%s bundle: %s (%s)", name, bundle, kind)
    return service_config(
        name,
        config,
        ports,
        metrics,
        Artifacts(checkpoint, bundle, ""),
        options,
        # The thread default is for the CPU stack only.
        stack_threads="backbone_device" not in given,
    )


def _cmd_serve(args: argparse.Namespace) -> int:
    argv = list(args.args)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    if not args.no_defaults and not {"-h", "--help"} & set(argv):
        try:
            argv = to_argv(serve_config(args.name, argv))
        except (StackError, ValueError) as exc:
            print(f"att serve: {exc}", file=sys.stderr)
            return 2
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
            help="start / stop the local stack (the five services; four processes in the shared topology)",
            description=__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        stack.add_argument("action", choices=("up", "down", "status", "restart"))
        stack.add_argument(
            "name",
            nargs="?",
            help="restart: the one service (or replica, e.g. policy-2) to stop and start again",
        )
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
            help="calibration bundle (env ATT_BUNDLE; default: demo's, else the bootstrap; with --checkpoint: "
            "none, collection mode, unless --bootstrap)",
        )
        stack.add_argument(
            "--bootstrap",
            action="store_true",
            help="with --checkpoint and no --bundle: build the checkpoint's bootstrap bundle (LIBERO cameras; "
            "labelled by source, its manifest says so) instead of starting in collection mode",
        )
        stack.add_argument(
            "--bundle-root",
            default=None,
            help="bundle registry folder (`att bundles`; env ATT_BUNDLE_ROOT; default $ATT_CACHE_DIR/bundles)",
        )
        stack.add_argument("--device", default="cpu", help="torch device for embedding and policy")
        stack.add_argument(
            "--topology",
            choices=TOPOLOGIES,
            default=os.environ.get(f"{ENV_PREFIX}STACK_TOPOLOGY", "shared"),
            help="shared (default): the embedding process also serves Policy on its one backbone (one vision "
            "pass, four processes); separate: a policy process of its own, as fleets run it (env "
            "ATT_STACK_TOPOLOGY)",
        )
        stack.add_argument(
            "--cpu-threads", type=int, default=1, help="torch threads of embedding / policy on CPU"
        )
        stack.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for SERVING")
        # Services take their own shutdown grace (5 s) plus interpreter teardown (torch): seconds on a busy CPU.
        stack.add_argument("--grace", type=float, default=20.0, help="seconds between SIGTERM and SIGKILL")
        stack.add_argument(
            "--tls-dir",
            default=None,
            metavar="DIR",
            help="certificates folder (`att certs --out DIR`): all five serve TLS, mutual as ca.pem is there, "
            "and their hops, health probes and `att stack status` speak it",
        )
        stack.add_argument(
            "--auth-tokens",
            default=None,
            metavar="FILE",
            help="token file (`att tokens add`): all five require a token of a role allowed the call; the stack "
            "makes its own service token for the internal hops",
        )
        stack.add_argument(
            "--replicas",
            default=None,
            metavar="NAME=N[,NAME=N]",
            help="processes of embedding / policy (e.g. embedding=2; policy=N needs --topology separate, in the "
            "shared topology each embedding replica serves Policy): replicas after the first take the ports after "
            "the stack's highest, in order; the gateway gets the target lists",
        )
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
