"""`att demo` (`make demo`): the whole loop on this machine, measured, into one folder with an index page.

Stages (each one skipped when its output exists for the same configuration, so a second run is fast):

1. ``checkpoint``  the offline tiny SmolVLA (testing.checkpoints, cached under $ATT_CACHE_DIR).
2. ``demos``       scripted-expert demonstrations on the seen suites (``python -m tools.expert``), recorded
                   on exactly the initial states the simulation visits, at the backbone's image size.
3. ``collect``     the stack with the retrieval policy (``--backend retrieval``); ``att sim --mode baseline
                   --collect --think-offline``: the seen suites' first N base tasks (demonstrated) and their next
                   K base tasks (not demonstrated: the policy replays a wrong demonstration), plus any unseen
                   suites, into D.npz, Think run on each first frame (z_text_think where it parses). LIBERO-PRO
                   stays out of D, as in the paper.
4. ``collect_pro`` the LIBERO-PRO test set (pro_test.npz): the baseline runs of the evaluated shifted variants,
                   collected the same way, outcomes from the baseline policy (Table II's second column).
5. ``calibrate``   ``att calibrate --decision auto`` on D (the bundle, deciding by the rule D's validation
                   split prefers, the manifest saying why; published as $ATT_CACHE_DIR/demo/bundle for the
                   default output folder, which ``att stack up`` then serves).
6. ``sim``         the stack restarted with that bundle; ``att sim --mode baseline,routed`` on the seen suites'
                   LIBERO base and LIBERO-PRO variants (the baseline episodes are the collected ones: LIBERO and
                   the open-loop retrieval policy are deterministic from an initial state).
7. ``evaluate``    ``att evaluate --dataset LIBERO=D.npz --dataset LIBERO-PRO=pro_test.npz`` (D: the bundle's
                   validation episodes), both decision rules side by side; then the Table II baselines
                   (``--baselines logpzo,safe_mlp``) calibrated on the same split and evaluated the same way
                   into evaluate/NAME/.
8. ``ablate``      ``att ablate`` on D: Table I component analysis, data scaling, fused-score KDE.
9. ``index``       index.md / index.html: every table beside the paper's own numbers, the timings of each stage.

The stack always stops at the end (also on error and Ctrl-C). A failed stage is marked in the index, later
stages that need it are marked as not run, and the command exits non-zero. No figure is ever filled in.

    att demo [--suites libero_object] [--tasks-per-suite 3] [--unseen-tasks 4] [--unseen-suites '']
             [--init-states 2] [--seeds 3] [--variants base,swap] [--max-steps 0] [--workers 2] [--out DIR]

The default size (18 demonstrations, D of 42 rollouts, the LIBERO-PRO test set of 18, 36 routed episodes per
decision rule) takes about 29 minutes on 2 CPU cores from nothing (24.7 measured with one rule, plus 262 s
for the second; docs/performance.md); the cameras render only for the frames a service gets, so an episode costs a few
seconds and the demonstrations (rendered on every step, as a dataset must be) are the longest stage. Scale up
with e.g. ``--variants base,lan,object,swap,task`` (all LIBERO-PRO variants, ~10 more minutes) or
``--tasks-per-suite 5 --unseen-tasks 5 --suites libero_object,libero_spatial``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

from att_wire.options import OptionParser, add_dataclass_arguments, dataclass_from_args
from tools.demo.config import DemoConfig
from tools.demo.page import write_index
from tools.demo.runner import say
from tools.demo.stages import Demo


def run(demo: Demo) -> int:
    """All stages, then the index. 0 when every stage is done or cached, 130 when interrupted, else 1."""
    interrupted = demo.run_stages()
    index = write_index(demo)
    failed = demo.failed_stages()
    say(
        f"\natt demo: {'FAILED stages: ' + ', '.join(failed) if failed else 'all stages ok'}; "
        f"wall time {time.time() - demo.started:.0f} s"
    )
    say(f"att demo: index at {index} (and {index.with_suffix('.html')})", stream=sys.stdout)
    if interrupted:
        return 130
    return 1 if failed else 0


def register(subparsers: Any) -> None:
    """Adds `att demo`."""
    p = subparsers.add_parser(
        "demo",
        help="the whole loop on this machine: demonstrations, rollouts, calibration, report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_dataclass_arguments(p, DemoConfig)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        config = dataclass_from_args(DemoConfig, args)
    except ValueError as exc:
        print(f"att demo: {exc}", file=sys.stderr)
        return 2
    # SIGTERM behaves like Ctrl-C: stages stop, the stack goes down, the index says so.
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return run(Demo(config))
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def cli(argv: Sequence[str] | None = None) -> int:
    parser = OptionParser(prog="python -m tools.demo")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["demo", *(argv if argv is not None else sys.argv[1:])])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(cli())
