"""Cost of the run-time monitor's per-step scoring (detector/monitor.py) at the paper's dims, library level.

Fits a StepMonitor on synthetic rollouts (Dv = 768, Dt = 960, D' = 64, K = 3, 4 progress bins, ``--episodes``
successful episodes of ``--steps`` chunk boundaries each as the reference, as many again to calibrate), then
times ``MonitorEpisode.step`` (two projections, one GMM, one 1-NN search, the probe, the band) against the
first-frame scoring of a bundle's four detectors on one row (``DetectorBank.scores``, what StartEpisode's
scoring does), interleaved, ``--repeats`` of each. This is the monitor's own compute, in process; what it adds to
the gateway's Step once served (services/gateway/monitoring.py), through real gateways on loopback, is
bench/bench_monitor_step.py's figure.

    .venv/bin/python -m bench.bench_monitor [--episodes 200] [--steps 25] [--repeats 2000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def _rollouts(rng: np.random.Generator, n: int, steps: int, dv: int, dt: int, failures: int = 0):
    from detector.monitor import Rollouts

    tasks = rng.standard_normal((5, dv)) * 2.0
    task = rng.integers(0, 5, size=n)
    drift = rng.standard_normal(dv)
    progress = np.arange(steps)[None, :, None] / steps
    z_vis = tasks[task][:, None, :] + progress * drift + rng.standard_normal((n, steps, dv))
    outcome = np.ones(n, dtype=np.int8)
    outcome[:failures] = 0
    return Rollouts(
        z_vis=z_vis.astype(np.float32),
        z_text=(rng.standard_normal((5, dt))[task] + 0.1 * rng.standard_normal((n, dt))).astype(np.float32),
        t=(np.arange(steps, dtype=np.int32)[None, :] * 10).repeat(n, axis=0),
        valid=np.ones((n, steps), dtype=bool),
        outcome=outcome,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=25)
    parser.add_argument("--repeats", type=int, default=2000)
    args = parser.parse_args()
    from detector.calibrate import DetectorSettings, fit_detectors
    from detector.dataset import Dataset
    from detector.monitor import StepMonitor

    dv, dt = 768, 960
    rng = np.random.default_rng(0)
    reference = _rollouts(rng, args.episodes, args.steps, dv, dt, failures=args.episodes // 4)
    calibration = _rollouts(rng, args.episodes, args.steps, dv, dt)
    started = time.perf_counter()
    monitor = StepMonitor(alpha=0.05, probe_epochs=20).fit(reference, calibration)
    fit_s = time.perf_counter() - started
    first = Dataset(
        z_vis=reference.z_vis[:, 0],
        z_text=reference.z_text,
        outcome=reference.outcome,
        episode_id=np.array([f"e{i}" for i in range(len(reference))]),
        suite=np.array(["s"] * len(reference)),
        variant=np.array(["base"] * len(reference)),
    )
    bank = fit_detectors(first, np.arange(len(first)), 0, DetectorSettings())
    episode = monitor.start_episode(calibration.z_text[0])
    rows = calibration.z_vis[0]
    text = calibration.z_text[:1]
    step_s, first_frame_s = [], []
    for i in range(args.repeats):  # interleaved, so both see the same machine state
        j = i % args.steps
        t0 = time.perf_counter()
        episode.step(rows[j], int(calibration.t[0, j]))
        t1 = time.perf_counter()
        bank.scores(rows[j : j + 1], text)
        t2 = time.perf_counter()
        step_s.append(t1 - t0)
        first_frame_s.append(t2 - t1)

    def ms(values: list[float], q: float) -> float:
        return round(1e3 * float(np.quantile(values, q)), 4)

    print(
        json.dumps(
            {
                "reference_steps": int(reference.valid[reference.outcome == 1].sum()),
                "fit_s": round(fit_s, 2),
                "monitor_step_ms": {"p50": ms(step_s, 0.5), "p99": ms(step_s, 0.99)},
                "first_frame_scoring_ms": {"p50": ms(first_frame_s, 0.5), "p99": ms(first_frame_s, 0.99)},
                "ratio_p50": round(statistics.median(step_s) / statistics.median(first_frame_s), 2),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
