"""Scripted-expert success on LIBERO official initial states, per suite and per task (camera-less envs).

    .venv/bin/python -m bench.bench_expert --suites libero_spatial,libero_object --init-states 0-4 --workers 2

Success is the environment's own predicate within the suite's step limit. Tasks whose goal is not a single
pick-and-place predicate are listed as unsupported with the reason (they are not counted).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

from tools.expert.record import int_ranges  # noqa: E402  (after MUJOCO_GL above)


def run_task(job: tuple[str, str, int, list[int], bool]) -> dict[str, Any]:
    suite, variant, task_id, inits, hard_reset = job
    from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks
    from tools.expert.expert import UnsupportedTask, parse_goals, run_expert

    task = list_tasks(suite, variant)[task_id]
    env = LiberoEpisodeEnv(task, render=False, hard_reset=hard_reset)
    out: dict[str, Any] = {"suite": suite, "variant": variant, "task_id": task_id, "language": task.language}
    try:
        try:
            parse_goals(env.raw_env)
        except UnsupportedTask as exc:
            out["unsupported"] = str(exc)
            return out
        episodes = []
        for i in inits:
            t0 = time.perf_counter()
            r = run_expert(env, i)
            episodes.append(
                {
                    "init": i,
                    "success": r.success,
                    "steps": r.steps,
                    "retries": r.retries,
                    "failure": r.failure,
                    "seconds": time.perf_counter() - t0,
                }
            )
        out["episodes"] = episodes
        return out
    finally:
        env.close()


def _print_row(r: dict[str, Any], per_suite: dict[str, list[int]]) -> None:
    from tqdm import tqdm  # rows go between progress-bar refreshes

    if "unsupported" in r:
        tqdm.write(
            f"| {r['suite']:<16} | {r['task_id']:>4} | {'-':>7} | {'-':>10} | unsupported: {r['unsupported']}"
        )
        return
    eps = r["episodes"]
    ok = sum(e["success"] for e in eps)
    tally = per_suite.setdefault(r["suite"], [0, 0])
    tally[0] += ok
    tally[1] += len(eps)
    fails = "; ".join(f"init {e['init']}: {e['failure']}" for e in eps if not e["success"])
    steps = sum(e["steps"] for e in eps) / max(len(eps), 1)
    tqdm.write(f"| {r['suite']:<16} | {r['task_id']:>4} | {ok:>3}/{len(eps):<3} | {steps:>10.0f} | {fails}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suites", default="libero_spatial,libero_object")
    p.add_argument("--variant", default="base", help="LIBERO-PRO variant (base, swap, ...)")
    p.add_argument("--tasks", default="0-9", help="task ids")
    p.add_argument("--init-states", default="0-4", help="official init-state indices")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (this machine: at most 2)")
    p.add_argument(
        "--soft-reset", action="store_true", help="reuse the MuJoCo model between episodes (faster)"
    )
    p.add_argument("--json", default="", help="also write the per-episode results here")
    args = p.parse_args(argv)
    from tqdm import tqdm

    inits = list(int_ranges(args.init_states))
    jobs = [
        (s, args.variant, t, inits, not args.soft_reset)
        for s in args.suites.split(",")
        if s
        for t in list(int_ranges(args.tasks))
    ]
    jobs.sort(key=lambda j: (j[2], j[0]))  # alternate suites so that a partial run covers each
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    per_suite: dict[str, list[int]] = {}
    print(f"Scripted expert, variant={args.variant}, init states {args.init_states}, workers {args.workers}")
    print(f"| {'suite':<16} | task | {'success':>7} | {'mean steps':>10} | failures / note", flush=True)
    print(f"|{'-' * 18}|------|{'-' * 9}|{'-' * 12}|----------------", flush=True)
    ctx = mp.get_context("spawn")
    # Rows print as tasks finish (an interrupted run still reports what it measured).
    with ctx.Pool(max(1, min(args.workers, len(jobs)))) as pool:
        for r in tqdm(pool.imap_unordered(run_task, jobs), total=len(jobs), desc="tasks"):
            results.append(r)
            _print_row(r, per_suite)
            if args.json:
                Path(args.json).write_text(json.dumps({"args": vars(args), "results": results}, indent=1))
    wall = time.perf_counter() - t0
    print(f"\nwall {wall:.0f} s")
    print("\n| suite | variant | episodes | success rate |\n|---|---|---|---|")
    for s, (ok, n) in per_suite.items():
        print(f"| {s} | {args.variant} | {n} | {ok}/{n} = {100.0 * ok / max(n, 1):.1f}% |")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"args": vars(args), "wall_s": wall, "results": results}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
