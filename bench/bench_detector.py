"""Benchmark of the complexity detector's scoring path, in process, on one core.

Scores a batch of 10,000 samples (Dv=768, Dt=960, the paper's SmolVLA dims) through the three GMMs (vision,
text, fused; D'=64, K=3) and the 1-NN detector against a 16k-row reference set, then one sample at a time.
Targets (issue 3): batch < 100 ms, one sample < 200 us. Prints median figures and a final JSON line.

    .venv/bin/python bench/bench_detector.py [--batch 10000] [--reference-rows 16000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from services.detector.bundle import CalibrationBundle, DetectorBank, RouterSpec  # noqa: E402
from services.detector.constants import DETECTOR_NAMES  # noqa: E402
from services.detector.dataset import fuse  # noqa: E402
from services.detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture  # noqa: E402
from services.detector.router import expected_shapes  # noqa: E402

LATENT_SCALE = np.ones(96, dtype=np.float32)


def _embeddings(rng: np.random.Generator, n: int, dim: int, basis: np.ndarray) -> np.ndarray:
    # Low-rank structure plus noise, like pooled transformer features; LATENT_SCALE sets the spectrum.
    latent = rng.standard_normal((n, basis.shape[0])).astype(np.float32) * LATENT_SCALE
    return (latent @ basis + 0.1 * rng.standard_normal((n, dim)).astype(np.float32) + 1.0).astype(np.float32)


def build_bank(reference_rows: int, vision_dim: int, text_dim: int, fit_rows: int, seed: int) -> DetectorBank:
    """Fitted detectors: PCA and GMMs on ``fit_rows`` samples, the kNN index on ``reference_rows`` of them."""
    rng = np.random.default_rng(seed)
    basis_v = rng.standard_normal((96, vision_dim)).astype(np.float32)
    basis_t = rng.standard_normal((96, text_dim)).astype(np.float32)
    vis = _embeddings(rng, reference_rows, vision_dim, basis_v)
    text = _embeddings(rng, reference_rows, text_dim, basis_t)
    references = {"gmm_vision": vis, "gmm_text": text, "gmm_fused": fuse(vis, text)}
    projectors, mixtures = {}, {}
    for name, reference in references.items():
        projectors[name] = FeatureProjector(64, random_state=seed).fit(reference[:fit_rows])
        projected = projectors[name].project(reference[:fit_rows])
        mixtures[name] = ShrunkGaussianMixture(3, n_init=5, random_state=seed).fit(projected)
    knn = NearestNeighborDetector().fit(projectors["gmm_vision"].project(vis))
    return DetectorBank(projectors, mixtures, knn, vision_dim, text_dim)


# Process CPU time, besides wall time: on a shared machine the wall clock also counts time spent waiting for
# the core, while one thread's CPU time is what the scoring itself costs. Medians land in MEDIAN_CPU, in call order.


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Median wall seconds of ``fn``; its median process CPU seconds is appended to MEDIAN_CPU."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - start_cpu)
        wall.append(time.perf_counter() - start)
    MEDIAN_CPU.append(statistics.median(cpu))
    return statistics.median(wall)


MEDIAN_CPU: list[float] = []


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10_000, help="batch size of the batch figure")
    parser.add_argument("--reference-rows", type=int, default=16_000, help="kNN reference-set rows")
    parser.add_argument("--fit-rows", type=int, default=4_000, help="rows the PCA / GMMs are fitted on")
    parser.add_argument("--vision-dim", type=int, default=768)
    parser.add_argument("--text-dim", type=int, default=960)
    parser.add_argument(
        "--spectrum",
        choices=("flat", "power"),
        default="flat",
        help="latent variances: flat (pessimistic for the one-sample kNN pruning) or power law 1/k^2",
    )
    parser.add_argument("--repeats", type=int, default=7, help="repeats of the batch figures (median)")
    parser.add_argument(
        "--single-repeats", type=int, default=2000, help="repeats of the one-sample figures (median)"
    )
    args = parser.parse_args()
    if args.spectrum == "power":
        LATENT_SCALE[:] = 1.0 / np.arange(1, LATENT_SCALE.size + 1, dtype=np.float32)

    with threadpool_limits(limits=1):
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:
            pass
        bank = build_bank(args.reference_rows, args.vision_dim, args.text_dim, args.fit_rows, seed=0)
        shapes = expected_shapes("router", 1)
        rng = np.random.default_rng(1)
        router = RouterSpec(
            "router",
            ("gmm_fused",),
            {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()},
        )
        router.arrays["0.running_var"] = np.abs(router.arrays["0.running_var"]) + 1.0
        bundle = CalibrationBundle(
            config="gmm_fused", detectors=bank, router=router, think_router=None, backbone_id="bench"
        )

        basis_v = rng.standard_normal((96, args.vision_dim)).astype(np.float32)
        basis_t = rng.standard_normal((96, args.text_dim)).astype(np.float32)
        z_vis = _embeddings(rng, args.batch, args.vision_dim, basis_v)
        z_text = _embeddings(rng, args.batch, args.text_dim, basis_t)
        projected = bank.projections(z_vis, z_text, DETECTOR_NAMES)
        p_vis, p_text, p_fused = projected["gmm_vision"], projected["gmm_text"], projected["gmm_fused"]

        def stage_scores() -> None:
            bank.mixtures["gmm_vision"].distances(p_vis)
            bank.mixtures["gmm_text"].distances(p_text)
            bank.mixtures["gmm_fused"].distances(p_fused)
            bank.knn.distances(p_vis)

        batch = {
            "detector_scores_ms": median_seconds(lambda: bundle.detector_scores(z_vis, z_text), args.repeats),
            "detector_scores_unchecked_ms": median_seconds(
                lambda: bundle.detector_scores(z_vis, z_text, check_finite=False), args.repeats
            ),
            "3_projections_ms": median_seconds(
                lambda: bank.projections(z_vis, z_text, DETECTOR_NAMES), args.repeats
            ),
            "3_gmms_on_projected_ms": median_seconds(
                lambda: [
                    bank.mixtures[n].distances(p)
                    for n, p in (("gmm_vision", p_vis), ("gmm_text", p_text), ("gmm_fused", p_fused))
                ],
                args.repeats,
            ),
            "knn_on_projected_ms": median_seconds(lambda: bank.knn.distances(p_vis), args.repeats),
            "3_gmms_and_knn_on_projected_ms": median_seconds(stage_scores, args.repeats),
        }
        batch_cpu = {
            k.replace("_ms", "_cpu_ms"): c * 1e3
            for k, c in zip(batch, MEDIAN_CPU[-len(batch) :], strict=True)
        }
        batch = {k: v * 1e3 for k, v in batch.items()}
        one_v, one_t = z_vis[:1], z_text[:1]
        u = bundle.score_vector(one_v, one_t)
        single = {
            "detector_scores_us": median_seconds(
                lambda: bundle.detector_scores(one_v, one_t), args.single_repeats, 50
            ),
            "score_vector_and_classify_us": median_seconds(
                lambda: bundle.classify(bundle.score_vector(one_v, one_t)), args.single_repeats, 50
            ),
            "classify_us": median_seconds(lambda: bundle.classify(u), args.single_repeats, 50),
            "knn_on_projected_us": median_seconds(
                lambda: bank.knn.distances(p_vis[:1]), args.single_repeats, 50
            ),
        }
        single_cpu = {
            k.replace("_us", "_cpu_us"): c * 1e6
            for k, c in zip(single, MEDIAN_CPU[-len(single) :], strict=True)
        }
        single = {k: v * 1e6 for k, v in single.items()}

    print(
        f"detector scoring, one core ({platform.processor() or platform.machine()}), Dv={args.vision_dim} "
        f"Dt={args.text_dim} D'=64 K=3, kNN reference {args.reference_rows} rows, {args.spectrum} spectrum"
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"({os.cpu_count()} CPUs, 1-min load average {load:.1f}; wall = elapsed, cpu = this process's CPU time)"
    )
    print(f"batch of {args.batch} (median of {args.repeats}):{'wall':>22}{'cpu':>12}")
    for key, value in batch.items():
        print(f"  {key:<34} {value:9.1f} ms {batch_cpu[key.replace('_ms', '_cpu_ms')]:9.1f} ms")
    print(f"one sample (median of {args.single_repeats}):{'wall':>19}{'cpu':>12}")
    for key, value in single.items():
        print(f"  {key:<34} {value:9.1f} us {single_cpu[key.replace('_us', '_cpu_us')]:9.1f} us")
    targets = {
        "batch_target_ms": 100.0,
        "single_target_us": 200.0,
        "batch_meets_target": batch["detector_scores_ms"] < 100.0,
        "single_meets_target": single["detector_scores_us"] < 200.0,
    }
    record = {
        "bench": "detector",
        "batch": args.batch,
        "reference_rows": args.reference_rows,
        "vision_dim": args.vision_dim,
        "text_dim": args.text_dim,
        "spectrum": args.spectrum,
        "load_average_1min": round(load, 2),
        **{k: round(v, 3) for k, v in batch.items()},
        **{k: round(v, 3) for k, v in batch_cpu.items()},
        **{k: round(v, 2) for k, v in single.items()},
        **{k: round(v, 2) for k, v in single_cpu.items()},
        **targets,
    }
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
