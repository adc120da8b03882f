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
    p.add_argument("--gateway", default="127.0.0.1:50051", help="gateway HOST:PORT (routed)")
    p.add_argument("--policy", default="127.0.0.1:50055", help="policy service HOST:PORT (baseline)")
    p.add_argument("--embedding", default="127.0.0.1:50052", help="embedding service HOST:PORT (--collect)")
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
        tasks = None if args.tasks is None else tuple(int(t) for t in args.tasks.split(",") if t.strip())
        config = RunConfig(
            suites=args.suite,
            variants=args.variants,
            episodes=args.episodes,
            seeds=args.seeds,
            tasks=tasks,
            modes=args.mode,
            gateway=args.gateway,
            policy=args.policy,
            embedding=args.embedding,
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
