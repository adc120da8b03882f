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

Security (docs/deployment.md): ``--server-tls-dir DIR`` (from ``att certs``) puts all five services and every
internal hop on TLS, mutual when DIR holds ca.pem; ``--server-auth-tokens FILE`` (from ``att tokens``) makes every
service require a token of a role allowed the call, and the stack makes a service token of its own for the
internal hops (in the children's environment only). stack.json records the TLS folder and whether tokens are on, never a token.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from att_wire.options import add_dataclass_arguments, dataclass_from_args, to_argv
from tools.stack.artifacts import resolve_bundle, resolve_checkpoint
from tools.stack.config import (
    ENV_PREFIX,
    SERVICE_NAMES,
    Artifacts,
    StackConfig,
    StackError,
    parse_service_options,
    service_config,
)
from tools.stack.supervisor import describe, restart_service, stack_down, stack_status, stack_up

logger = logging.getLogger(__name__)

_BACKBONE_SERVICES = ("embedding", "policy")


@dataclass(frozen=True)
class StackCommand:
    """`att stack ACTION [NAME]`: what to do, and the stack's configuration (its options are StackConfig's)."""

    action: str = field(metadata={"positional": True, "choices": ("up", "down", "status", "restart")})
    name: str = field(
        default="",
        metadata={
            "positional": True,
            "help": "restart: the one service (or replica, e.g. policy-2) to stop and start again",
            "default_text": None,
        },
    )
    stack: StackConfig = field(default_factory=StackConfig, metadata={"flatten": True})


@dataclass(frozen=True)
class ServeCommand:
    """`att serve NAME [ARGS...]`: one service in the foreground."""

    name: str = field(metadata={"positional": True, "choices": SERVICE_NAMES})
    defaults: bool = field(
        default=True,
        metadata={
            "help": "give the flags not given the stack's defaults (--no-defaults: pass only the flags given)"
        },
    )
    args: tuple[str, ...] = field(
        default=(),
        metadata={
            "positional": True,
            "nargs": argparse.REMAINDER,
            "help": "the service's own flags (see `--help` after NAME)",
            "default_text": None,
        },
    )


def config_from_args(args: argparse.Namespace) -> StackConfig:
    """The stack `att stack up` starts: its options, then the environment (ATT_CHECKPOINT, ...), then defaults."""
    return dataclass_from_args(StackConfig, args)


def _stop_config(args: argparse.Namespace) -> StackConfig:
    """What down / status / restart need (the run dir, the deadlines): nothing the environment names is checked."""
    given = vars(args)
    return StackConfig(
        **{n: given[n] for n in ("run_dir", "startup_timeout_s", "stop_grace_s") if n in given}
    )


def _cmd_stack(args: argparse.Namespace) -> int:
    try:
        if args.action == "up":
            stack = stack_up(config_from_args(args))
            print(describe(stack))
            return 0
        config = _stop_config(args)
        run_dir = config.run_path
        if args.action == "restart":
            if not args.name:
                raise StackError("restart: name the service (one of " + ", ".join(SERVICE_NAMES) + ")")
            proc = restart_service(
                args.name, run_dir, grace_s=config.stop_grace_s, timeout_s=config.startup_timeout_s
            )
            print(f"restarted {proc.name} (pid {proc.pid}) on port {proc.port}")
        elif args.action == "down":
            stopped = stack_down(run_dir, grace_s=config.stop_grace_s)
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
    command = dataclass_from_args(ServeCommand, args)
    argv = list(command.args)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    if command.defaults and not {"-h", "--help"} & set(argv):
        try:
            argv = to_argv(serve_config(command.name, argv))
        except (StackError, ValueError) as exc:
            print(f"att serve: {exc}", file=sys.stderr)
            return 2
    logger.info("serving %s with %s", command.name, " ".join(argv))
    import runpy

    saved = sys.argv
    sys.argv = [f"services.{command.name}", *argv]
    try:
        runpy.run_module(f"services.{command.name}", run_name="__main__", alter_sys=True)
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
        add_dataclass_arguments(stack, StackCommand)
        stack.set_defaults(func=_cmd_stack)
    if "serve" not in existing:
        serve = subparsers.add_parser(
            "serve",
            help="run one service in the foreground",
            description="Runs `python -m services.NAME` in this process; flags not given "
            "get the stack's defaults (ports, tiny checkpoint, bundle, peers).",
        )
        add_dataclass_arguments(serve, ServeCommand)
        serve.set_defaults(func=_cmd_serve)
