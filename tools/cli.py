"""The `att` command line. Each command lives in its own module, imported only when it runs.

A command module exposes ``register(subparsers)``, which adds its sub-parser(s), their options declared by
configuration dataclasses (att_wire.options), and sets ``func`` to a callable taking the parsed
``argparse.Namespace`` and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from att_wire.options import OptionParser

# command -> (module that registers it, one-line help). Kept static so `att --help` imports nothing heavy.
COMMANDS: dict[str, tuple[str, str]] = {
    "calibrate": (
        "detector.cli",
        "fit a calibration bundle (PCA + GMM/kNN + router MLP) on a dataset D",
    ),
    "evaluate": ("detector.cli", "three-class and binary metrics of a bundle on a dataset"),
    "ablate": ("detector.cli", "Tables I and II, data-scaling sweep, score KDE plot"),
    "episodes": ("services.gateway.store", "export the gateway's recorded episodes as a detector dataset D"),
    "bundles": (
        "tools.bundles",
        "the bundle registry: list / show / add / promote / rollback a running stack's",
    ),
    "recalibrate": (
        "tools.recalibrate",
        "candidate bundle from D plus the recorded outcomes, promoted only if not worse (`--out DIR`)",
    ),
    "stack": ("tools.stack.cli", "start / stop the local five-service stack (`att stack up|down|status`)"),
    "serve": ("tools.stack.cli", "run one service in the foreground (`att serve gateway ...`)"),
    "fixtures": ("testing.checkpoints", "build offline random-weight SmolVLA / pi0 checkpoints"),
    "demos": ("tools.expert.record", "record scripted-expert LIBERO demonstrations (a LeRobotDataset)"),
    "sim": (
        "clients.sim.cli",
        "run LIBERO / LIBERO-PRO episodes (baseline or routed), collect rollouts, report",
    ),
    "robot": ("clients.robot.cli", "drive an SO-ARM 101 through the gateway"),
    "certs": ("tools.certs", "write a development CA and server / client certificates (--server-tls-dir)"),
    "tokens": ("tools.tokens", "add / list / remove the named tokens of a --server-auth-tokens file"),
    "demo": (
        "tools.demo.cli",
        "the whole loop on this machine: demonstrations, rollouts, calibration, report",
    ),
}


def _parser(selected: str | None) -> argparse.ArgumentParser:
    # OptionParser: every command's parser (a sub-parser is of its parent's class) reads the switches' old form.
    parser = OptionParser(prog="att", description="Act / Think / Abstain for VLA policies.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    if selected is not None:
        # The module may register sibling commands too (stack + serve); those keep their real parsers.
        importlib.import_module(COMMANDS[selected][0]).register(subparsers)
    for name, (_, help_text) in COMMANDS.items():
        if name not in subparsers.choices:
            subparsers.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    if selected is not None and selected not in COMMANDS:
        _parser(None).error(f"unknown command {selected!r}; choose from {', '.join(COMMANDS)}")
    args = _parser(selected).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if getattr(args, "func", None) is None:
        _parser(None).print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
