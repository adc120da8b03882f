"""What the benchmarks share: latency percentiles in milliseconds, and a local stack started through
`att stack up`'s supervisor on ports the OS picks.

A free port for a server of a benchmark's own is :func:`tools.stack.config.free_port`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tools.stack import supervisor
from tools.stack.config import SERVICE_NAMES, StackConfig


def percentile_ms(seconds: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0-100) of durations in seconds, in milliseconds; NaN for no durations."""
    return float(np.percentile(np.asarray(seconds) * 1e3, q)) if len(seconds) else float("nan")


def latency_summary(seconds: Sequence[float]) -> dict[str, float]:
    """p50 and p99 in milliseconds and the number of samples, as the JSON results hold them."""
    return {"p50_ms": percentile_ms(seconds, 50), "p99_ms": percentile_ms(seconds, 99), "n": len(seconds)}


def latency_line(seconds: Sequence[float]) -> str:
    """p50, p90 and p99 in milliseconds and the number of samples, as one printed line."""
    p50, p90, p99 = (percentile_ms(seconds, q) for q in (50, 90, 99))
    return f"p50 {p50:6.2f} ms  p90 {p90:6.2f} ms  p99 {p99:6.2f} ms  (n={len(seconds)})"


def start_stack(
    run_dir: str | Path, checkpoint: str, bundle: str | Path, *, progress: bool = False, **settings: Any
) -> supervisor.Stack:
    """`att stack up` in ``run_dir`` on free ports (every service's and metrics port is the OS's choice), serving
    ``bundle`` on ``checkpoint``; ``settings`` are StackConfig's other fields (topology, replicas, extra_args,
    startup_timeout_s, ...). Returns once every service is SERVING; stop it with
    ``supervisor.stack_down(stack.run_dir, grace_s=...)``."""
    config = StackConfig(
        run_dir=str(run_dir),
        ports=dict.fromkeys(SERVICE_NAMES, 0),
        metrics_ports=dict.fromkeys(SERVICE_NAMES, 0),
        checkpoint=checkpoint,
        bundle=str(bundle),
        **settings,
    )
    return supervisor.stack_up(config, progress=progress)
