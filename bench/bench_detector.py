"""Benchmark of the complexity detector's scoring path, in process, on one core.

Scores a batch of 10,000 samples (Dv=768, Dt=960, the paper's SmolVLA dims) through the three GMMs (vision,
text, fused; D'=64, K=3) and the 1-NN detector against a 16k-row reference set, then one sample at a time.
Targets: batch < 100 ms, one sample < 200 us. Prints median figures and a final JSON line.

The embeddings are low-rank Gaussian features plus noise. With ``--structure scenes`` (default) they are drawn
the way first frames of rollouts look: a finite set of scenes (40: four LIBERO suites x ten tasks), each a
cluster of initial states; the reference set and the fitting rows are seen-scene rows. The scored batch mixes
new initial states of seen scenes, shifted states of seen scenes (LIBERO-PRO's position shifts: ``--shift`` x
the spread of initial states; share ``--shifted-share``) and rows of scenes never seen (``--unseen-share``).
The 1-NN search is exact for all of them, but only rows near a seen scene let it skip most of the reference
set: a row of an unseen scene is about as far from many scenes, and ``--structure none`` (every row drawn
independently, no clusters) makes every query a full scan, the worst case for any exact index.

Then every configuration's decision (``--configs``: ours with GMM, kNN, fused and all four scores, and Table
II's baselines logpzo and safe_mlp, fitted here on the same rows) on the same batch, interleaved (each repeat
times every configuration once, in turn): the score vector the configuration needs plus its rule (router MLP or
conformal threshold), per sample in the batch and for one sample at a time.

    .venv/bin/python -m bench.bench_detector [--structure scenes|none] [--unseen-share 0.5] [--batch 10000]
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from detector.baselines import BINARY_RULE, BaselineSettings, binary_rule, make_baseline  # noqa: E402
from detector.bundle import CalibrationBundle, DetectorBank, RouterSpec  # noqa: E402
from detector.constants import BASELINE_FEATURES, DETECTOR_BASELINES, canonical_config, config_scores  # noqa: E402
from detector.dataset import fuse  # noqa: E402
from detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture  # noqa: E402
from detector.router import expected_shapes  # noqa: E402

LATENT_DIM = 96
LATENT_SCALE = np.ones(LATENT_DIM, dtype=np.float32)


@dataclass(frozen=True)
class Structure:
    """How rows are drawn: independently (``scenes == 0``) or around scene centres."""

    scenes: int
    jitter: float  # spread of one scene's initial states, relative to the spread between scenes
    shift: float  # spread of shifted states, in units of the jitter
    shifted_share: float  # of the scored batch: shifted states of seen scenes
    unseen_share: float  # of the scored batch: states of unseen scenes


class Generator:
    """Vision and text embeddings of seen, shifted and unseen scenes, per :class:`Structure`."""

    def __init__(self, structure: Structure, vision_dim: int, text_dim: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.structure = structure
        self.bases = {
            "vision": self.rng.standard_normal((LATENT_DIM, vision_dim)).astype(np.float32),
            "text": self.rng.standard_normal((LATENT_DIM, text_dim)).astype(np.float32),
        }
        self.centres = {
            kind: {modality: self._latent(max(structure.scenes, 1)) for modality in self.bases}
            for kind in ("seen", "unseen")
        }

    def _latent(self, n: int) -> np.ndarray:
        return self.rng.standard_normal((n, LATENT_DIM)).astype(np.float32) * LATENT_SCALE

    def _rows(self, n: int, modality: str, kind: str, spread: float) -> np.ndarray:
        latent = self._latent(n)
        if self.structure.scenes:
            centres = self.centres[kind][modality]
            latent = centres[self.rng.integers(0, len(centres), n)] + spread * latent
        # Low-rank structure plus noise, like pooled transformer features; LATENT_SCALE sets the spectrum.
        basis = self.bases[modality]
        noise = 0.1 * self.rng.standard_normal((n, basis.shape[1])).astype(np.float32)
        return (latent @ basis + noise + 1.0).astype(np.float32)

    def draw(self, n: int, scored: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``n`` rows of seen scenes, or with ``scored`` the batch mix of seen, shifted and unseen rows."""
        s = self.structure
        n_shifted = int(round(n * s.shifted_share)) if scored and s.scenes else 0
        n_unseen = int(round(n * s.unseen_share)) if scored and s.scenes else 0
        parts = (
            ("seen", n - n_shifted - n_unseen, s.jitter),
            ("seen", n_shifted, s.jitter * s.shift),
            ("unseen", n_unseen, s.jitter),
        )
        vision, text = (
            np.concatenate([self._rows(count, modality, kind, spread) for kind, count, spread in parts])
            for modality in ("vision", "text")
        )
        return vision, text


def describe(structure: Structure) -> str:
    if structure.scenes == 0:
        return "independent rows (no scenes)"
    seen = 1.0 - structure.shifted_share - structure.unseen_share
    return (
        f"{structure.scenes} scenes (jitter {structure.jitter}); batch {seen:.0%} seen, "
        f"{structure.shifted_share:.0%} shifted (x{structure.shift}), {structure.unseen_share:.0%} unseen scenes"
    )


def build_bank(generator: Generator, reference_rows: int, fit_rows: int, seed: int) -> DetectorBank:
    """Fitted detectors: PCA and GMMs on ``fit_rows`` samples, the kNN index on ``reference_rows`` of them."""
    vis, text = generator.draw(reference_rows)
    references = {"gmm_vision": vis, "gmm_text": text, "gmm_fused": fuse(vis, text)}
    projectors, mixtures = {}, {}
    for name, reference in references.items():
        projectors[name] = FeatureProjector(64, random_state=seed).fit(reference[:fit_rows])
        projected = projectors[name].project(reference[:fit_rows])
        mixtures[name] = ShrunkGaussianMixture(3, n_init=5, random_state=seed).fit(projected)
    knn = NearestNeighborDetector().fit(projectors["gmm_vision"].project(vis))
    return DetectorBank(projectors, mixtures, knn, vis.shape[1], text.shape[1])


DEFAULT_CONFIGS = "gmm_vision,knn_vision,gmm_fused,gmm_all_knn,logpzo,safe_mlp"


def random_router(config: str, bank: DetectorBank, rng: np.random.Generator) -> RouterSpec:
    """A router MLP of the configuration's shape with random weights: its cost does not depend on them."""
    from detector.bundle import input_names

    architecture = "baseline" if config in BASELINE_FEATURES else "router"
    names = input_names(config, bank.vision_dim, bank.text_dim, bank.projectors["gmm_fused"].n_components_)
    shapes = expected_shapes(architecture, len(names))
    arrays = {k: rng.standard_normal(shape).astype(np.float32) for k, shape in shapes.items()}
    for key in [k for k in arrays if k.endswith("running_var")]:
        arrays[key] = np.abs(arrays[key]) + 1.0
    return RouterSpec(architecture, names, arrays)


def configuration_bundles(
    configs: tuple[str, ...], bank: DetectorBank, generator: Generator, fit_rows: int
) -> dict[str, CalibrationBundle]:
    """One bundle per configuration on the same detector bank; the baselines fitted with their default sizes on
    ``fit_rows`` seen-scene rows (logpzo) and as many seen (success) and unseen-scene (failure) rows (safe_mlp)."""
    rng = np.random.default_rng(2)
    bundles = {}
    # The defaults' architectures (what scoring costs) with short training (which it does not depend on).
    settings = BaselineSettings(flow_train_steps=100, mlp_epochs=20)
    for config in configs:
        if config not in DETECTOR_BASELINES:
            bundles[config] = CalibrationBundle(
                config=config,
                detectors=bank,
                router=random_router(config, bank, rng),
                think_router=None,
                backbone_id="bench",
            )
            continue
        vis, text = generator.draw(fit_rows)
        if config == "logpzo":
            features, labels = bank.features("pca_fused", vis, text), None
        else:
            unseen = [
                generator._rows(fit_rows, m, "unseen", generator.structure.jitter) for m in ("vision", "text")
            ]
            features = fuse(np.concatenate([vis, unseen[0]]), np.concatenate([text, unseen[1]]))
            labels = np.repeat([0, 1], fit_rows)
        estimator = make_baseline(config, settings, seed=0).fit(features, labels)
        rule = binary_rule(estimator.scores(features[:fit_rows]), settings.alpha)
        bundles[config] = CalibrationBundle(
            config=config,
            detectors=bank,
            router=RouterSpec(BINARY_RULE, (config,), rule),
            think_router=None,
            backbone_id="bench",
            baseline=estimator,
        )
    return bundles


def time_configurations(
    bundles: dict[str, CalibrationBundle],
    z_vis: np.ndarray,
    z_text: np.ndarray,
    repeats: int,
    single_repeats: int,
) -> dict[str, dict[str, float]]:
    """CPU medians per configuration of the decision (score vector + rule), interleaved: each repeat times every
    configuration once, in a rotating order, so a busy moment of the host falls on all of them alike."""
    names = list(bundles)
    picks = np.linspace(0, len(z_vis) - 1, 64).astype(int)
    samples = [(z_vis[i : i + 1], z_text[i : i + 1]) for i in picks]
    batch: dict[str, list[float]] = {n: [] for n in names}
    one: dict[str, list[float]] = {n: [] for n in names}
    for bundle in bundles.values():  # warm-up
        bundle.classify(bundle.score_vector(z_vis[:256], z_text[:256]))
    rounds = max(repeats, 1)
    per_round = max(1, single_repeats // rounds)
    for r in range(rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            bundle = bundles[name]
            start = time.process_time()
            bundle.classify(bundle.score_vector(z_vis, z_text))
            batch[name].append((time.process_time() - start) / len(z_vis))
            start = time.process_time()
            for k in range(per_round):
                v, t = samples[(r * per_round + k) % len(samples)]
                bundle.classify(bundle.score_vector(v, t))
            one[name].append((time.process_time() - start) / per_round)
    return {
        name: {
            "batch_us_per_sample": statistics.median(batch[name]) * 1e6,
            "one_sample_us": statistics.median(one[name]) * 1e6,
        }
        for name in names
    }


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


def time_against_baseline(
    baseline: Path, bank: DetectorBank, z_vis: np.ndarray, z_text: np.ndarray, repeats: int
) -> dict[str, float]:
    """CPU medians of ``bank.scores`` and a baseline checkout's DetectorBank on the same arrays, alternating.

    ``baseline`` is the root of another checkout (``git worktree add /tmp/base REV``). Its ``services``
    package replaces this one in ``sys.modules`` once this run's objects exist, so both run in one process.
    """
    arrays = bank.arrays()
    for name in [m for m in sys.modules if m == "services" or m.startswith("services.")]:
        del sys.modules[name]
    sys.path.insert(0, str(baseline.resolve()))
    try:
        start = time.process_time()  # what a bundle load does, index build included
        old_bank = importlib.import_module("detector.bundle").DetectorBank.from_arrays(
            arrays, bank.vision_dim, bank.text_dim
        )
        baseline_load_s = time.process_time() - start
    finally:
        sys.path.remove(str(baseline.resolve()))
    gap = np.abs(old_bank.scores(z_vis, z_text) - bank.scores(z_vis, z_text))
    picks = np.linspace(0, len(z_vis) - 1, 64).astype(int)
    samples = [(z_vis[i : i + 1], z_text[i : i + 1]) for i in picks]
    times: dict[str, list[float]] = {"baseline": [], "this": [], "baseline_one": [], "this_one": []}
    for _ in range(repeats):
        for key, detectors in (("baseline", old_bank), ("this", bank)):
            start = time.process_time()
            detectors.scores(z_vis, z_text)
            times[key].append(time.process_time() - start)
            start = time.process_time()
            for v, t in samples:
                detectors.scores(v, t)
            times[f"{key}_one"].append((time.process_time() - start) / len(samples))
    med = {key: statistics.median(values) for key, values in times.items()}
    return {
        "baseline_batch_cpu_ms": med["baseline"] * 1e3,
        "this_batch_cpu_ms": med["this"] * 1e3,
        "batch_speedup": med["baseline"] / med["this"],
        "baseline_one_cpu_us": med["baseline_one"] * 1e6,
        "this_one_cpu_us": med["this_one"] * 1e6,
        "one_speedup": med["baseline_one"] / med["this_one"],
        "max_score_difference": float(gap.max()),
        "baseline_bank_load_cpu_s": baseline_load_s,
    }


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
        help="latent variances: flat or power law 1/k^2",
    )
    parser.add_argument(
        "--structure",
        choices=("scenes", "none"),
        default="scenes",
        help="scenes: rows cluster by scene, like first frames of rollouts; none: every row independent",
    )
    parser.add_argument("--scenes", type=int, default=40, help="seen scenes (and as many unseen ones)")
    parser.add_argument(
        "--jitter", type=float, default=0.25, help="initial-state spread / between-scene spread"
    )
    parser.add_argument("--shift", type=float, default=3.0, help="spread of shifted states, in jitters")
    parser.add_argument("--shifted-share", type=float, default=0.5, help="batch share of shifted seen states")
    parser.add_argument("--unseen-share", type=float, default=0.0, help="batch share of unseen-scene states")
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="root of another checkout (git worktree add DIR REV): time its detectors side by side with these",
    )
    parser.add_argument(
        "--configs",
        default=DEFAULT_CONFIGS,
        help="configurations whose decision cost is timed side by side, comma-separated ('none': skip)",
    )
    parser.add_argument("--repeats", type=int, default=7, help="repeats of the batch figures (median)")
    parser.add_argument(
        "--single-repeats", type=int, default=2000, help="repeats of the one-sample figures (median)"
    )
    args = parser.parse_args()
    if args.spectrum == "power":
        LATENT_SCALE[:] = 1.0 / np.arange(1, LATENT_SCALE.size + 1, dtype=np.float32)
    if not 0.0 <= args.shifted_share + args.unseen_share <= 1.0:
        parser.error("--shifted-share + --unseen-share must lie in [0, 1]")
    try:
        configs = tuple(
            canonical_config(c.strip()) for c in args.configs.split(",") if c.strip() not in ("", "none")
        )
    except ValueError as exc:
        parser.error(f"--configs: {exc}")
    structure = Structure(
        args.scenes if args.structure == "scenes" else 0,
        args.jitter,
        args.shift,
        args.shifted_share,
        args.unseen_share,
    )

    with threadpool_limits(limits=1):
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:
            pass
        generator = Generator(structure, args.vision_dim, args.text_dim, seed=0)
        bank = build_bank(generator, args.reference_rows, args.fit_rows, seed=0)
        # What loading a bundle does with the stored reference rows: rebuild the index, choosing its cell count.
        index_build_s = median_seconds(
            lambda: NearestNeighborDetector.from_reference(bank.knn.reference_), 3, 0
        )
        index_build_cpu_s = MEDIAN_CPU.pop()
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

        z_vis, z_text = generator.draw(args.batch, scored=True)
        projected = bank.projections(z_vis, z_text)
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
            "3_projections_ms": median_seconds(lambda: bank.projections(z_vis, z_text), args.repeats),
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
        # One-sample figures cycle through 64 rows spread over the batch, so they see its mix of rows.
        picks = np.linspace(0, args.batch - 1, 64).astype(int)
        samples = itertools.cycle([(z_vis[i : i + 1], z_text[i : i + 1], p_vis[i : i + 1]) for i in picks])
        u = bundle.score_vector(z_vis[:1], z_text[:1])

        def one(fn: Callable[[np.ndarray, np.ndarray, np.ndarray], object]) -> float:
            return median_seconds(lambda: fn(*next(samples)), args.single_repeats, 50)

        single = {
            "detector_scores_us": one(lambda v, t, _: bundle.detector_scores(v, t)),
            "score_vector_and_classify_us": one(lambda v, t, _: bundle.classify(bundle.score_vector(v, t))),
            "classify_us": one(lambda *_: bundle.classify(u)),
            "knn_on_projected_us": one(lambda _v, _t, p: bank.knn.distances(p)),
        }
        single_cpu = {
            k.replace("_us", "_cpu_us"): c * 1e6
            for k, c in zip(single, MEDIAN_CPU[-len(single) :], strict=True)
        }
        single = {k: v * 1e6 for k, v in single.items()}
        versus = (
            time_against_baseline(args.baseline, bank, z_vis, z_text, args.repeats) if args.baseline else {}
        )
        fit_start = time.process_time()
        config_bundles = configuration_bundles(configs, bank, generator, min(args.fit_rows, 2000))
        baseline_fit_cpu_s = time.process_time() - fit_start
        per_config = time_configurations(config_bundles, z_vis, z_text, args.repeats, args.single_repeats)

    print(
        f"detector scoring, one core ({platform.processor() or platform.machine()}), Dv={args.vision_dim} "
        f"Dt={args.text_dim} D'=64 K=3, kNN reference {args.reference_rows} rows in "
        f"{len(bank.knn.cluster_radius_)} cells, {args.spectrum} spectrum, {describe(structure)}"
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"({os.cpu_count()} CPUs, 1-min load average {load:.1f}; wall = elapsed, cpu = this process's CPU time)"
    )
    print(
        f"kNN index build, as at bundle load (median of 3): {index_build_s:.2f} s wall, {index_build_cpu_s:.2f} s cpu"
    )
    print(f"batch of {args.batch} (median of {args.repeats}):{'wall':>22}{'cpu':>12}")
    for key, value in batch.items():
        print(f"  {key:<34} {value:9.1f} ms {batch_cpu[key.replace('_ms', '_cpu_ms')]:9.1f} ms")
    print(f"one sample (median of {args.single_repeats}):{'wall':>19}{'cpu':>12}")
    for key, value in single.items():
        print(f"  {key:<34} {value:9.1f} us {single_cpu[key.replace('_us', '_cpu_us')]:9.1f} us")
    if versus:
        print(
            f"side by side with {args.baseline} (cpu medians, alternating; scores differ by at most "
            f"{versus['max_score_difference']:.2g}):\n"
            f"  batch      baseline {versus['baseline_batch_cpu_ms']:7.1f} ms  this {versus['this_batch_cpu_ms']:7.1f} ms"
            f"  ({versus['batch_speedup']:.2f}x)\n"
            f"  one sample baseline {versus['baseline_one_cpu_us']:7.1f} us  this {versus['this_one_cpu_us']:7.1f} us"
            f"  ({versus['one_speedup']:.2f}x)\n"
            f"  bank load (index build included) baseline {versus['baseline_bank_load_cpu_s']:.2f} s cpu"
        )
    if per_config:
        print(
            f"decision cost per configuration (score vector + rule; cpu medians, interleaved, {args.repeats} rounds; "
            f"baselines fitted in {baseline_fit_cpu_s:.1f} s cpu):"
        )
        print(f"  {'config':<14} {'scores it needs':<44} {'batch, per sample':>18} {'one sample':>12}")
        for name, figures in per_config.items():
            needs = config_scores(name) or (name,)
            print(
                f"  {name:<14} {'+'.join(needs):<44} {figures['batch_us_per_sample']:15.2f} us "
                f"{figures['one_sample_us']:9.1f} us"
            )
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
        "structure": args.structure,
        **(
            {k: getattr(structure, k) for k in ("scenes", "jitter", "shift", "shifted_share", "unseen_share")}
            if structure.scenes
            else {}
        ),
        "knn_cells": len(bank.knn.cluster_radius_),
        "knn_index_build_cpu_s": round(index_build_cpu_s, 3),
        "load_average_1min": round(load, 2),
        **{k: round(v, 3) for k, v in batch.items()},
        **{k: round(v, 3) for k, v in batch_cpu.items()},
        **{k: round(v, 2) for k, v in single.items()},
        **{k: round(v, 2) for k, v in single_cpu.items()},
        **targets,
        **{k: round(v, 3) for k, v in versus.items()},
        "configs": {
            name: {k: round(v, 2) for k, v in figures.items()} for name, figures in per_config.items()
        },
    }
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
