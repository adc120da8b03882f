"""`att sim`: LIBERO / LIBERO-PRO episodes (baseline or routed), rollout collection and the Table III report.

    att sim --suite libero_object,libero_goal --variants base,swap --episodes 1 --seeds 3 \\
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
from pathlib import Path

from clients.connection import add_connection_arguments, connection_from_args

logger = logging.getLogger(__name__)


def _perturbation(text: str) -> str:
    """--perturb, checked when parsed (the object names are checked against each task's scene)."""
    from clients.sim.libero_env import LiberoEnvError, parse_perturbations

    try:
        return ";".join(p.spec for p in parse_perturbations(text))
    except LiberoEnvError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


DEFAULTS = {"gateway": "127.0.0.1:50051", "policy": "127.0.0.1:50055", "embedding": "127.0.0.1:50052"}


def resolve_targets(args: argparse.Namespace) -> dict[str, str]:
    """Each service's address: the flag, else the running stack's (its stack.json), else the default port; the
    stack's TLS folder's CA (and client pair, when mutual) unless --tls-* are given."""
    from clients.connection import stack_targets

    recorded, tls_dir = stack_targets(args.stack)
    if args.stack is not None and not recorded:
        raise ValueError(f"stack: no stack recorded in {args.stack} (start one with `att stack up`)")
    from_stack = {n: recorded[n] for n in DEFAULTS if getattr(args, n) is None and n in recorded}
    if from_stack:
        logger.info("the stack recorded in %s: %s", args.stack or "$ATT_CACHE_DIR/stack", from_stack)
    # its TLS folder only for the services taken from it (flags name services of their own, TLS flags and all)
    if from_stack and tls_dir and args.tls_ca is None:
        folder = Path(tls_dir)
        args.tls_ca = str(folder / "ca.pem")
        if args.tls_cert is None and (folder / "client.pem").is_file() and (folder / "client.key").is_file():
            args.tls_cert, args.tls_key = str(folder / "client.pem"), str(folder / "client.key")
    return {n: getattr(args, n) or from_stack.get(n) or DEFAULTS[n] for n in DEFAULTS}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run LIBERO / LIBERO-PRO episodes (baseline or routed), collect, report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--suite", required=True, help="suite(s), comma-separated, e.g. libero_object,libero_goal")
    p.add_argument(
        "--variants", default="base", help="LIBERO-PRO variants, comma-separated: base,lan,object,swap,task"
    )
    p.add_argument(
        "--episodes", type=_positive_int, default=1, help="episodes (init states) per task and seed"
    )
    p.add_argument("--seeds", type=_positive_int, default=1, help="number of seeds S (seeds 0..S-1)")
    p.add_argument(
        "--tasks", default=None, help="task ids, comma-separated (default: every task of the suite)"
    )
    p.add_argument("--mode", default="routed", help="baseline | routed | baseline,routed")
    p.add_argument("--report", required=True, type=Path, help="output directory (report.md/json/csv, cache)")
    p.add_argument("--collect", type=Path, default=None, help="write the rollout dataset D (.npz) here")
    p.add_argument(
        "--perturb",
        type=_perturbation,
        default=None,
        help="change the scene mid-episode through the simulator's state: move:NAME:DX,DY@STEP or "
        "remove:NAME@STEP, several separated by ';' (e.g. move:akita_black_bowl_1:0.1,0.0@60); use a fresh "
        "--report directory (its cache does not tell perturbed episodes apart)",
    )
    p.add_argument(
        "--think-offline",
        action="store_true",
        help="with --collect: Think on each episode's first frame before it runs; its enriched instruction's "
        "embedding is D's z_text_think where the answer parses (the CoT-augmented fused reference set)",
    )
    p.add_argument(
        "--collect-abstained",
        action="store_true",
        help="put abstained routed episodes into D as failures (default: left out, they never ran)",
    )
    p.add_argument(
        "--stack",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="the run dir of a stack from `att stack up` (default $ATT_CACHE_DIR/stack): the services' addresses "
        "(and TLS folder) not given below come from its stack.json, in collection mode as in routed mode",
    )
    p.add_argument(
        "--gateway",
        default=None,
        help=f"gateway HOST:PORT (routed; default: the stack's, else {DEFAULTS['gateway']})",
    )
    p.add_argument(
        "--policy",
        default=None,
        help=f"policy service HOST:PORT (baseline; default: the stack's, else {DEFAULTS['policy']})",
    )
    p.add_argument(
        "--embedding",
        default=None,
        help=f"embedding service HOST:PORT (--collect; default: the stack's, else {DEFAULTS['embedding']})",
    )
    p.add_argument("--workers", type=int, default=1, help="parallel env processes (0: in this process)")
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="camera height = width in pixels (default: what the services expect, else 256)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="cap on env steps (below the suite limit)")
    p.add_argument("--settle-steps", type=int, default=10, help="no-op steps after the init state")
    p.add_argument(
        "--actions-per-chunk", type=int, default=None, help="actions executed per chunk (default all)"
    )
    p.add_argument("--timeout", type=float, default=60.0, help="deadline of each policy / gateway call (s)")
    p.add_argument("--retry-errored", action="store_true", help="rerun episodes cached as errored")
    p.add_argument(
        "--video-dir",
        type=Path,
        default=None,
        help="mp4 clips of the first episode (seed 0, first init state) of each task and mode",
    )
    p.add_argument(
        "--render-every-step",
        action="store_true",
        help="render the cameras on every step (default: only the frames sent to a service)",
    )
    pipelining = p.add_mutually_exclusive_group()
    pipelining.add_argument(
        "--sync",
        dest="sync",
        action="store_true",
        default=True,
        help="routed: ask for the next chunk when the current one is used up, and wait (default)",
    )
    pipelining.add_argument(
        "--pipelined",
        dest="sync",
        action="store_false",
        help="routed: ask for the next chunk in the background at --chunk-threshold and go on executing",
    )
    p.add_argument(
        "--chunk-threshold",
        type=float,
        default=0.5,
        help="--pipelined: ask when the queue falls to this fraction of a chunk (lerobot's chunk_size_threshold)",
    )
    p.add_argument(
        "--aggregate",
        default="latest",
        choices=("latest", "average", "weighted"),
        help="--pipelined: how the overlap of a new chunk with the queue is merged (lerobot's aggregate functions)",
    )
    p.add_argument(
        "--rtc",
        action="store_true",
        help="--pipelined: real-time chunking, each chunk conditioned on the actions committed before it "
        "(lerobot's RTC; refused by a policy whose backbone has none)",
    )
    p.add_argument(
        "--control-fps",
        type=float,
        default=0.0,
        help="routed: pace the control loop at this rate, holding on ticks with no action ready (0: unpaced)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_connection_arguments(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from clients.sim.collection import write_collection
    from clients.sim.planning import RunConfig, plan_episodes, preflight
    from clients.sim.records import MODES, RunnerError, read_cache
    from clients.sim.report import write_report
    from clients.sim.runner import run_episodes

    report_dir: Path = args.report
    try:
        targets = resolve_targets(args)
        tasks = None if args.tasks is None else tuple(int(t) for t in args.tasks.split(",") if t.strip())
        config = RunConfig(
            suites=args.suite,
            variants=args.variants,
            episodes=args.episodes,
            seeds=args.seeds,
            tasks=tasks,
            modes=args.mode,
            gateway=targets["gateway"],
            policy=targets["policy"],
            embedding=targets["embedding"],
            workers=args.workers,
            image_size=args.image_size or 256,
            max_steps=args.max_steps,
            settle_steps=args.settle_steps,
            actions_per_chunk=args.actions_per_chunk,
            timeout_s=args.timeout,
            cache_path=str(report_dir / "episodes.jsonl"),
            collect=args.collect is not None,
            think_offline=args.think_offline,
            retry_errored=args.retry_errored,
            progress=not args.no_progress,
            video_dir=None if args.video_dir is None else str(args.video_dir),
            render_every_step=args.render_every_step,
            sync=args.sync,
            chunk_threshold=args.chunk_threshold,
            aggregate=args.aggregate,
            rtc=args.rtc,
            control_fps=args.control_fps,
            perturb=args.perturb or "",
            **dataclasses.asdict(connection_from_args(args)),
        )
        infos = preflight(config, check_image_size=args.image_size is not None)
        if args.image_size is None:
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
    if args.collect is not None:
        collected = write_collection(
            records, config.cache_path, args.collect, include_abstained=args.collect_abstained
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
