"""Calibration (paper Sec. III-D): fit the detectors on the detector split, synthesise Think by mixup, train the
router MLP on the MLP split, evaluate on the validation split, and pack everything into a CalibrationBundle."""

from __future__ import annotations

import logging
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from sklearn.exceptions import ConvergenceWarning
from tqdm.auto import tqdm

from detector.baselines import BASELINE_INPUTS, BINARY_RULE, BaselineSettings, binary_rule, make_baseline
from detector.bundle import (
    CalibrationBundle,
    DetectorBank,
    RouterSpec,
    input_names,
    needs_think_router,
)
from detector.constants import BASELINE_FEATURES, DETECTOR_BASELINES, canonical_config, config_scores
from detector.dataset import Dataset, DatasetError, Splits, fuse, split_dataset
from detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture
from detector.router import TrainSettings, labelled_samples, network_arrays, train_network

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class DetectorSettings:
    """Hyper-parameters of the density estimators (paper Sec. III-B / III-D)."""

    pca_dim: int = field(
        default=64, metadata={"help": "PCA output dimension D' (capped by the reference-set size)"}
    )
    n_components: int = field(default=3, metadata={"help": "GMM components K"})
    n_init: int = field(default=5, metadata={"help": "EM random starts per GMM"})
    shrinkage: float = field(default=0.01, metadata={"help": "covariance shrinkage rho toward (tr/d) I"})
    with_std: bool = field(default=True, metadata={"help": "standardise each feature before PCA"})

    def __post_init__(self) -> None:
        if self.pca_dim < 1:
            raise ValueError(f"pca_dim must be >= 1, got {self.pca_dim}")
        if self.n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {self.n_components}")
        if self.n_init < 1:
            raise ValueError(f"n_init must be >= 1, got {self.n_init}")
        if not 0.0 <= self.shrinkage <= 1.0:
            raise ValueError(f"shrinkage must be in [0, 1], got {self.shrinkage}")


def fit_detectors(
    dataset: Dataset, rows: npt.ArrayLike, seed: int, settings: DetectorSettings = DetectorSettings()
) -> DetectorBank:
    """Fit the four detectors on the successful rollouts among ``rows`` (the detector split).

    The fused reference set also holds the Think-augmented fused embeddings of those rollouts, where
    ``z_text_think`` exists.
    """
    idx = np.asarray(rows, dtype=np.int64)
    success = idx[dataset.outcome[idx] == 1]
    if success.size < 2:
        raise DatasetError(
            "outcome", f"the detector split holds {success.size} successful rollouts; at least 2 are needed"
        )
    vis, text = dataset.z_vis[success], dataset.z_text[success]
    fused = fuse(vis, text)
    think = dataset.has_think[success]
    if think.any() and dataset.z_text_think is not None:
        fused = np.concatenate([fused, fuse(vis[think], dataset.z_text_think[success][think])], axis=0)
    references = {"gmm_vision": vis, "gmm_text": text, "gmm_fused": fused}
    projectors: dict[str, FeatureProjector] = {}
    mixtures: dict[str, ShrunkGaussianMixture] = {}
    projected_vision: F32 | None = None
    with warnings.catch_warnings():
        # Repetitive instructions give duplicate text rows; k-means init then warns about fewer distinct clusters.
        warnings.simplefilter("ignore", ConvergenceWarning)
        for name, reference in references.items():
            projector = FeatureProjector(settings.pca_dim, with_std=settings.with_std, random_state=seed).fit(
                reference
            )
            projected = projector.project(reference.astype(np.float32))
            mixture = ShrunkGaussianMixture(
                n_components=settings.n_components,
                n_init=settings.n_init,
                shrinkage=settings.shrinkage,
                random_state=seed,
            ).fit(projected)
            projectors[name], mixtures[name] = projector, mixture
            if name == "gmm_vision":
                projected_vision = projected
    assert projected_vision is not None  # noqa: S101  gmm_vision is always fitted (narrows the type)
    knn = NearestNeighborDetector().fit(projected_vision)
    logger.info(
        "fitted detectors on %d successful rollouts (+%d Think-augmented fused rows), D'=%s",
        success.size,
        int(think.sum()),
        {name: p.n_components_ for name, p in projectors.items()},
    )
    return DetectorBank(projectors, mixtures, knn, dataset.vision_dim, dataset.text_dim)


def fused_reference_rows(dataset: Dataset, rows: npt.ArrayLike) -> dict[str, int]:
    """What fit_detectors puts in the fused GMM's reference set: the detector split's successful rollouts and,
    beside them, the Think-augmented (CoT) fused embeddings of those that have z_text_think."""
    idx = np.asarray(rows, dtype=np.int64)
    success = idx[dataset.outcome[idx] == 1]
    return {"successes": int(success.size), "think_augmented": int(dataset.has_think[success].sum())}


def router_inputs(config: str, bank: DetectorBank, z_vis: F32, z_text: F32) -> F32:
    scores = config_scores(config)
    if scores is not None:
        return bank.scores(z_vis, z_text, scores)
    return bank.features(BASELINE_FEATURES[config], z_vis, z_text)


def calibrate(
    dataset: Dataset,
    config: str = "gmm_fused",
    seed: int = 0,
    *,
    detector_settings: DetectorSettings | None = None,
    train_settings: TrainSettings | None = None,
    think_ratio: float = 0.5,
    splits: Splits | None = None,
    detectors: DetectorBank | None = None,
    evaluate: bool = True,
    dataset_path: str | None = None,
    progress: bool = False,
    baseline_settings: BaselineSettings | None = None,
) -> CalibrationBundle:
    """Fit a bundle for ``config``; ``splits`` / ``detectors`` let the ablation reuse one split and detector fit."""
    config = canonical_config(config)
    if config in DETECTOR_BASELINES:
        return calibrate_baseline(
            dataset,
            config,
            seed,
            settings=baseline_settings,
            detector_settings=detector_settings,
            splits=splits,
            detectors=detectors,
            evaluate=evaluate,
            dataset_path=dataset_path,
        )
    detector_settings = detector_settings or DetectorSettings()
    train_settings = train_settings or TrainSettings()
    splits = splits or split_dataset(dataset.outcome, seed)
    steps = tqdm(total=3 if evaluate else 2, desc=f"calibrate {config}", disable=not progress, leave=False)
    if detectors is None:
        detectors = fit_detectors(dataset, splits.detector, seed, detector_settings)
    steps.update()
    samples = labelled_samples(dataset, splits.mlp, np.random.default_rng(seed + 1), think_ratio)
    if len(np.unique(samples.labels)) < 2:
        raise DatasetError("outcome", "the MLP split needs both successful and failed rollouts")
    architecture = "baseline" if config in BASELINE_FEATURES else "router"
    features = router_inputs(config, detectors, samples.z_vis, samples.z_text)
    network = train_network(architecture, features, samples.labels, seed, train_settings)
    pca_dim = detectors.projectors["gmm_fused"].n_components_
    router = RouterSpec(
        architecture,
        input_names(config, dataset.vision_dim, dataset.text_dim, pca_dim),
        network_arrays(network),
    )
    think_router = None
    if needs_think_router(config):
        fused_scores = detectors.scores(samples.z_vis, samples.z_text, ("gmm_fused",))
        think_network = train_network("router", fused_scores, samples.labels, seed, train_settings)
        think_router = RouterSpec("router", ("gmm_fused",), network_arrays(think_network))
    steps.update()
    manifest: dict[str, Any] = {
        "seed": seed,
        "think_ratio": think_ratio,
        "detector_settings": asdict(detector_settings),
        "train_settings": asdict(train_settings),
        "dataset": {
            "sha256": dataset.content_hash(),
            "path": dataset_path,
            "rows": len(dataset),
            "meta": dataset.meta,
        },
        "splits": {
            "detector": int(splits.detector.size),
            "mlp": int(splits.mlp.size),
            "validation": int(splits.validation.size),
        },
        "validation_episode_ids": [str(e) for e in dataset.episode_id[splits.validation]],
        "pca_dims": {name: p.n_components_ for name, p in detectors.projectors.items()},
        "knn_reference_rows": int(detectors.knn.n_samples_fit_),
        "fused_reference_rows": fused_reference_rows(dataset, splits.detector),
    }
    bundle = CalibrationBundle(
        config=config,
        detectors=detectors,
        router=router,
        think_router=think_router,
        backbone_id=dataset.backbone_id,
        manifest=manifest,
    )
    if evaluate:
        from detector.evaluation import evaluate_rows

        bundle.manifest["metrics"] = evaluate_rows(bundle, dataset, splits.validation, seed)
        steps.update()
    steps.close()
    return bundle


def calibrate_baseline(
    dataset: Dataset,
    config: str,
    seed: int = 0,
    *,
    settings: BaselineSettings | None = None,
    detector_settings: DetectorSettings | None = None,
    splits: Splits | None = None,
    detectors: DetectorBank | None = None,
    evaluate: bool = True,
    dataset_path: str | None = None,
) -> CalibrationBundle:
    """A Table II baseline (``logpzo`` or ``safe_mlp``) on the same splits as ours.

    The baseline is fitted on the detector split (logpzo: its successful rollouts, like the GMMs; safe_mlp: all
    of it, with the outcomes), its conformal threshold is set on the successful rollouts of the MLP split (the
    rows our router MLP trains on), and it is evaluated on the validation split. The bundle keeps the detector
    bank too, so u (Eq. 4) is still scored and reported for every episode.
    """
    settings = settings or BaselineSettings()
    detector_settings = detector_settings or DetectorSettings()
    splits = splits or split_dataset(dataset.outcome, seed)
    if detectors is None:
        detectors = fit_detectors(dataset, splits.detector, seed, detector_settings)
    fit_rows = splits.detector
    if config == "logpzo":
        fit_rows = fit_rows[dataset.outcome[fit_rows] == 1]
    elif np.unique(dataset.outcome[fit_rows]).size < 2:
        raise DatasetError(
            "outcome", f"{config} needs both successful and failed rollouts in the detector split"
        )
    calibration = splits.mlp[dataset.outcome[splits.mlp] == 1]
    if calibration.size < 1:
        raise DatasetError(
            "outcome", "the MLP split holds no successful rollouts for the conformal threshold"
        )
    kind = BASELINE_INPUTS[config]
    features = detectors.features(kind, dataset.z_vis[fit_rows], dataset.z_text[fit_rows])
    # y = failed; logpzo's rows are all successes and its fit ignores y.
    estimator = make_baseline(config, settings, seed).fit(
        features, (dataset.outcome[fit_rows] == 0).astype(np.int64)
    )
    calibration_scores = estimator.scores(
        detectors.features(kind, dataset.z_vis[calibration], dataset.z_text[calibration])
    )
    rule = binary_rule(calibration_scores, settings.alpha)
    router = RouterSpec(BINARY_RULE, (config,), rule)
    manifest: dict[str, Any] = {
        "seed": seed,
        "detector_settings": asdict(detector_settings),
        "baseline": {
            "settings": asdict(settings),
            "fit_rows": int(fit_rows.size),
            "calibration_rows": int(calibration.size),
            "threshold": float(rule["threshold"][0]),
        },
        "dataset": {
            "sha256": dataset.content_hash(),
            "path": dataset_path,
            "rows": len(dataset),
            "meta": dataset.meta,
        },
        "splits": {
            "detector": int(splits.detector.size),
            "mlp": int(splits.mlp.size),
            "validation": int(splits.validation.size),
        },
        "validation_episode_ids": [str(e) for e in dataset.episode_id[splits.validation]],
        "pca_dims": {name: p.n_components_ for name, p in detectors.projectors.items()},
        "knn_reference_rows": int(detectors.knn.n_samples_fit_),
    }
    logger.info(
        "fitted baseline %s on %d rows; conformal threshold %.4g (alpha %.2f, %d successful calibration rows)",
        config,
        fit_rows.size,
        float(rule["threshold"][0]),
        settings.alpha,
        calibration.size,
    )
    bundle = CalibrationBundle(
        config=config,
        detectors=detectors,
        router=router,
        think_router=None,
        backbone_id=dataset.backbone_id,
        manifest=manifest,
        baseline=estimator,
    )
    if evaluate:
        from detector.evaluation import evaluate_rows

        bundle.manifest["metrics"] = evaluate_rows(bundle, dataset, splits.validation, seed)
    return bundle
