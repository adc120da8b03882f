"""`att sim`: LIBERO / LIBERO-PRO episodes (baseline or routed), rollout collection and the Table III report.

    att sim --suites libero_object,libero_goal --variants base,swap --episodes 1 --seeds 3 \\
            --mode routed --report out/sim [--collect out/D.npz [--think-offline]] [--gateway HOST:PORT]

Episodes land in REPORT/episodes.jsonl (one JSON line each); rerunning the same command skips what is there,
so an interrupted run continues. The report is always rebuilt from every cached episode of the plan, so running
``--mode baseline`` and then ``--mode routed`` into the same REPORT gives both columns side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from att_wire.options import add_dataclass_arguments, dataclass_from_args, field_default
from clients.connection import SECURITY_GROUP, Connection, connection_from_args
from clients.sim.planning import RunConfig

logger = logging.getLogger(__name__)

TARGETS = ("gateway", "policy", "embedding")


@dataclass(frozen=True)
class SimCommand:
    """`att sim`: where the report goes, what is collected, the stack it runs against, the run itself."""

    report: Path = field(metadata={"help": "output directory (report.md/json/csv, cache)"})
    collect: Path | None = field(
        default=None, metadata={"help": "write the rollout dataset D (.npz) here", "default_text": None}
    )
    collect_abstained: bool = field(
        default=False,
        metadata={
            "help": "put abstained routed episodes into D as failures (--no-: left out, they never ran)"
        },
    )
    stack: Path | None = field(
        default=None,
        metadata={
            "help": "the run dir of a stack from `att stack up`: the services' addresses (and TLS folder) not "
            "given below come from its stack.json, in collection mode as in routed mode",
            "metavar": "RUN_DIR",
            "default_text": "$ATT_CACHE_DIR/stack",
        },
    )
    run: RunConfig = field(default_factory=RunConfig, metadata={"flatten": True})
    connection: Connection = field(
        default_factory=Connection, metadata={"flatten": True, "group": SECURITY_GROUP}
    )


def resolve_targets(args: argparse.Namespace) -> dict[str, str]:
    """Each service's address: the option, else the running stack's (its stack.json), else the default port; the
    stack's TLS folder's CA (and client pair, when mutual) unless --tls-* are given."""
    from clients.connection import stack_targets

    given = vars(args)
    stack = given.get("stack")
    recorded, tls_dir = stack_targets(stack)
    if stack is not None and not recorded:
        raise ValueError(f"stack: no stack recorded in {stack} (start one with `att stack up`)")
    from_stack = {n: recorded[n] for n in TARGETS if n not in given and n in recorded}
    if from_stack:
        logger.info("the stack recorded in %s: %s", stack or "$ATT_CACHE_DIR/stack", from_stack)
    # its TLS folder only for the services taken from it (options name services of their own, TLS and all)
    if from_stack and tls_dir and "tls_ca" not in given:
        folder = Path(tls_dir)
        args.tls_ca = str(folder / "ca.pem")
        if (
            "tls_cert" not in given
            and (folder / "client.pem").is_file()
            and (folder / "client.key").is_file()
        ):
            args.tls_cert, args.tls_key = str(folder / "client.pem"), str(folder / "client.key")
    return {n: given.get(n) or from_stack.get(n) or field_default(RunConfig, n) for n in TARGETS}


def sim_command(args: argparse.Namespace) -> SimCommand:
    """The options of `att sim`, with what the run derives from them: the services' addresses
    (:func:`resolve_targets`), the episode cache in --report, collection with --collect, the connection."""
    targets = resolve_targets(args)
    given = vars(args)
    run: dict[str, object] = {**targets, **dataclasses.asdict(connection_from_args(args))}
    if given.get("report") is not None:
        run["cache_path"] = str(Path(given["report"]) / "episodes.jsonl")
    run["collect"] = given.get("collect") is not None
    return dataclass_from_args(SimCommand, args, values={"run": run})


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "sim",
        help="run LIBERO / LIBERO-PRO episodes (baseline or routed), collect, report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_arguments(p, SimCommand)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from clients.sim.collection import write_collection
    from clients.sim.planning import plan_episodes, preflight
    from clients.sim.records import MODES, RunnerError, read_cache
    from clients.sim.report import write_report
    from clients.sim.runner import run_episodes

    try:
        command = sim_command(args)
        config, report_dir = command.run, command.report
        sized = "image_size" in vars(args)
        infos = preflight(config, check_image_size=sized)
        if not sized:
            sizes = {
                (int(i["image_height"]), int(i["image_width"]))
                for i in infos.values()
                if i.get("image_height")
            }
            if len(sizes) == 1 and (size := sizes.pop())[0] == size[1]:
                logger.info("rendering %dx%d frames, as the services expect", *size)
                config.image_size = size[0]
            preflight(config)
        specs = plan_episodes(config)
    except (RunnerError, ValueError) as exc:
        logger.error("%s", exc)
        return 2
    summary = run_episodes(config, specs)
    logger.info(
        "ran %d episodes (%d errored), %d from the cache, in %.1f s",
        summary.ran,
        summary.errored,
        summary.cached,
        summary.wall_s,
    )
    # The report (and D) cover every cached episode of this plan under either mode: a baseline run and a
    # routed run into the same REPORT end up side by side.
    cache = read_cache(config.cache_path)
    both = plan_episodes(dataclasses.replace(config, modes=MODES))
    records = [cache[s.key] for s in both if s.key in cache]
    run_info = {
        "config": config.to_dict(),
        "ran": summary.ran,
        "cached": summary.cached,
        "wall_s": summary.wall_s,
    }
    if command.collect is not None:
        collected = write_collection(
            records, config.cache_path, command.collect, include_abstained=command.collect_abstained
        )
        run_info["collection"] = {
            "path": str(collected.path) if collected.path else None,
            "rows": collected.rows,
            "skipped_errored": collected.skipped_errored,
            "skipped_abstained": collected.skipped_abstained,
            "skipped_missing_embeddings": collected.skipped_missing,
            "think_rows": collected.think_rows,
            "think_unparsed": collected.think_unparsed,
        }
        logger.info("collection: %s", json.dumps(run_info["collection"]))
    paths = write_report(records, report_dir, extra={"run": run_info})
    print(paths["markdown"].read_text(encoding="utf-8"))
    logger.info("report: %s", ", ".join(str(p) for p in paths.values()))
    return 0
