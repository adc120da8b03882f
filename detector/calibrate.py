"""Calibration (paper Sec. III-D): fit the detectors on the detector split, synthesise Think by mixup, train the
router MLP on the MLP split, evaluate on the validation split, and pack everything into a CalibrationBundle."""

from __future__ import annotations

import dataclasses
import logging
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from sklearn.exceptions import ConvergenceWarning
from sklearn.metrics import f1_score
from tqdm.auto import tqdm

from detector.baselines import BASELINE_INPUTS, BINARY_RULE, BaselineSettings, binary_rule, make_baseline
from detector.bundle import (
    CalibrationBundle,
    DetectorBank,
    RouterSpec,
    frames_record,
    input_names,
    needs_think_router,
)
from detector.conformal import CONFORMAL_SCORE, DEFAULT_ALPHA, fit_conformal
from detector.constants import (
    AUTO_RULE,
    BASELINE_FEATURES,
    DECISION_CHOICES,
    DEFAULT_NORMALISATION,
    DEFAULT_RULE,
    DETECTOR_BASELINES,
    NORMALISATIONS,
    Decision,
    canonical_config,
    config_scores,
)
from detector.dataset import Dataset, DatasetError, Splits, fuse, split_dataset, unit_rows
from detector.decision import choose_decision_rule, with_decision_rule
from detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture
from detector.evaluation import evaluate_rows
from detector.monitor import Rollouts, StepMonitor
from detector.router import TrainSettings, labelled_samples, network_arrays, train_network

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]


# `--gmm-components auto` (paper Sec. III-D): K from these, the smallest whose validation macro-F1 is within
# GMM_COMPONENT_TOLERANCE of the best (a larger K that merely ties fits local noise).
GMM_COMPONENT_CANDIDATES = (1, 2, 3, 4, 5)
GMM_COMPONENT_TOLERANCE = 0.01
# The PCA should keep this share of each modality's variance (paper Sec. III-B); calibrate warns below it.
MIN_EXPLAINED_VARIANCE = 0.95


@dataclass(frozen=True)
class DecisionSettings:
    """How the bundle decides (detector.constants.RULES): the MLP's argmax or split-conformal thresholds
    (detector/conformal.py); 'auto' lets the validation split choose (detector/decision.py)."""

    rule: str = field(
        default="mlp",
        metadata={
            "help": f"decision rule, one of {DECISION_CHOICES} ('auto': the validation split's choice)"
        },
    )
    alpha: float = field(
        default=DEFAULT_ALPHA,
        metadata={"help": "conformal: at most this share of successes is not sent to Act"},
    )
    abstain_alpha: float | None = field(
        default=None,
        metadata={
            "help": "conformal: at most this share of successes abstains without Think (default alpha/2)"
        },
    )

    def __post_init__(self) -> None:
        if self.rule not in DECISION_CHOICES:
            raise ValueError(f"rule must be one of {DECISION_CHOICES}, got {self.rule!r}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if self.abstain_alpha is not None and not 0.0 < self.abstain_alpha < self.alpha:
            raise ValueError(f"abstain_alpha must be in (0, alpha={self.alpha}), got {self.abstain_alpha}")


@dataclass(frozen=True)
class DetectorSettings:
    """Hyper-parameters of the density estimators (paper Sec. III-B / III-D)."""

    pca_dim: int = field(
        default=64, metadata={"help": "PCA output dimension D' (capped by the reference-set size)"}
    )
    n_components: int | str = field(
        default=3,
        metadata={
            "help": f"GMM components K, or 'auto': K in {GMM_COMPONENT_CANDIDATES} by validation macro-F1"
        },
    )
    n_init: int = field(default=5, metadata={"help": "EM random starts per GMM"})
    shrinkage: float = field(default=0.01, metadata={"help": "covariance shrinkage rho toward (tr/d) I"})
    normalisation: str = field(
        default=DEFAULT_NORMALISATION,
        metadata={"help": f"before PCA, one of {NORMALISATIONS} (detector.constants.NORMALISATIONS)"},
    )

    def __post_init__(self) -> None:
        if self.pca_dim < 1:
            raise ValueError(f"pca_dim must be >= 1, got {self.pca_dim}")
        if self.n_components != "auto" and (
            not isinstance(self.n_components, int)
            or isinstance(self.n_components, bool)
            or self.n_components < 1
        ):
            raise ValueError(f"n_components must be an integer >= 1 or 'auto', got {self.n_components!r}")
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"normalisation must be one of {NORMALISATIONS}, got {self.normalisation!r}")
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
    if not isinstance(settings.n_components, int):
        raise ValueError("n_components: resolve 'auto' with choose_gmm_components before fitting")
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
    if settings.normalisation == "l2":
        vis, text = unit_rows(vis), unit_rows(text)
    references = {"gmm_vision": vis, "gmm_text": text, "gmm_fused": fused}
    with_std = settings.normalisation == "standardise"
    projectors: dict[str, FeatureProjector] = {}
    mixtures: dict[str, ShrunkGaussianMixture] = {}
    projected_vision: F32 | None = None
    with warnings.catch_warnings():
        # Repetitive instructions give duplicate text rows; k-means init then warns about fewer distinct clusters.
        warnings.simplefilter("ignore", ConvergenceWarning)
        for name, reference in references.items():
            projector = FeatureProjector(settings.pca_dim, with_std=with_std, random_state=seed).fit(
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
    return DetectorBank(
        projectors, mixtures, knn, dataset.vision_dim, dataset.text_dim, settings.normalisation
    )


def explained_variance(bank: DetectorBank) -> dict[str, float]:
    """Share of each modality's (normalised) variance its PCA keeps, for a freshly fitted bank."""
    return {
        name: float(np.sum(projector.explained_variance_ratio_))
        for name, projector in bank.projectors.items()
    }


def variance_warnings(variances: dict[str, float], floor: float = MIN_EXPLAINED_VARIANCE) -> list[str]:
    """One sentence per modality whose PCA keeps less than ``floor`` of the variance (paper Sec. III-B: 95%)."""
    return [
        f"PCA of {name} keeps {100 * share:.1f}% of the variance, below {100 * floor:.0f}% "
        "(raise --pca-dim, or expect that modality's GMM to miss what the dropped directions carry)"
        for name, share in variances.items()
        if share < floor
    ]


def choose_gmm_components(
    dataset: Dataset,
    config: str,
    seed: int,
    splits: Splits,
    detector_settings: DetectorSettings,
    train_settings: TrainSettings,
    think_ratio: float = 0.5,
    candidates: tuple[int, ...] = GMM_COMPONENT_CANDIDATES,
) -> tuple[int, dict[int, float]]:
    """K for ``--gmm-components auto`` (paper Sec. III-D): detectors on the detector split and the MLP on the MLP
    split for each candidate, as in calibrate, scored by the macro-F1 of its first decisions on the validation
    split's real rollouts (success = Act, failure = Abstain, a Think counts as wrong), weighted so that both
    outcomes count alike: the paper's "validation set balanced between successful and failed rollouts". Mixup
    Think samples are left out of this criterion: their labels are synthetic, and on a small split their noise
    would swamp the difference K makes. Returns the smallest K within GMM_COMPONENT_TOLERANCE of the best, and
    every candidate's F1. Selection uses the validation split, so the bundle's validation metrics are then
    optimistic (as the paper's are); the manifest says so."""
    scores = config_scores(config)
    if scores is None or not any(name.startswith("gmm_") for name in scores):
        raise ValueError(
            f"gmm_components: 'auto' chooses K by the router's F1, and config {config!r} feeds it no GMM score"
        )
    rows = splits.validation
    labels = np.where(dataset.outcome[rows] == 1, int(Decision.ACT), int(Decision.ABSTAIN))
    weights = 1.0 / np.bincount(labels, minlength=3)[labels]
    f1: dict[int, float] = {}
    for k in candidates:
        settings = dataclasses.replace(detector_settings, n_components=k)
        bundle = calibrate(
            dataset,
            config,
            seed,
            detector_settings=settings,
            train_settings=train_settings,
            think_ratio=think_ratio,
            splits=splits,
            evaluate=False,
        )
        score_vectors = bundle.score_vector(dataset.z_vis[rows], dataset.z_text[rows])
        predicted = bundle.decide(score_vectors, bundle.classify(score_vectors))
        f1[k] = float(
            f1_score(
                labels,
                predicted,
                labels=[int(Decision.ACT), int(Decision.ABSTAIN)],
                average="macro",
                sample_weight=weights,
                zero_division=0,
            )
        )
        logger.info("gmm components K=%d: validation macro-F1 %.4f", k, f1[k])
    best = max(f1.values())
    return min(k for k, value in f1.items() if value >= best - GMM_COMPONENT_TOLERANCE), f1


def conformal_entry(
    config: str,
    detectors: DetectorBank,
    dataset: Dataset,
    rows: npt.NDArray[np.int64],
    decision: DecisionSettings,
) -> dict[str, Any]:
    """The manifest's ``decision``: the rule, and the conformal thresholds from the successes of ``rows`` (the MLP
    split, held out from the detector fit) where the config scores the fused GMM and there are enough of them.
    Asked for and impossible, it raises DatasetError / ValueError saying why."""
    success = rows[dataset.outcome[rows] == 1]
    reason = ""
    conformal = None
    if CONFORMAL_SCORE not in (config_scores(config) or ()):
        reason = f"config {config!r} does not score {CONFORMAL_SCORE}"
        if decision.rule == "conformal":
            raise ValueError(f"decision: the conformal rule thresholds {CONFORMAL_SCORE}; {reason}")
    else:
        scores = detectors.scores(dataset.z_vis[success], dataset.z_text[success], (CONFORMAL_SCORE,))[:, 0]
        try:
            conformal = fit_conformal(scores, decision.alpha, decision.abstain_alpha).to_manifest()
        except ValueError as exc:
            if decision.rule == "conformal":
                raise DatasetError("outcome", str(exc)) from exc
            reason = str(exc)
    return {"rule": decision.rule, "conformal": conformal, "conformal_unavailable": reason or None}


def fit_record(
    dataset: Dataset, splits: Splits, detectors: DetectorBank, dataset_path: str | None
) -> dict[str, Any]:
    """The manifest's record of what a bundle was fitted on: the frames its embeddings came from, the dataset, its
    splits, the validation episodes (``att evaluate`` scores those) and the detector bank's sizes; the same for
    ours and the baselines."""
    return {
        **frames_record(dataset.meta),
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
    decision_settings: DecisionSettings | None = None,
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
        if detector_settings is not None and detector_settings.n_components == "auto":
            raise ValueError(
                f"gmm_components: 'auto' chooses K by the router's F1, and baseline {config!r} has no router"
            )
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
    decision_settings = decision_settings or DecisionSettings()
    components: dict[str, Any] = {"requested": detector_settings.n_components}
    if detector_settings.n_components == "auto" and detectors is None:
        chosen, f1 = choose_gmm_components(
            dataset, config, seed, splits, detector_settings, train_settings, think_ratio
        )
        detector_settings = dataclasses.replace(detector_settings, n_components=chosen)
        components.update(
            {
                "validation_macro_f1": {str(k): v for k, v in f1.items()},
                "criterion": f"smallest K within {GMM_COMPONENT_TOLERANCE} of the best validation macro-F1; "
                "the validation metrics below are therefore optimistic",
            }
        )
    steps = tqdm(total=3 if evaluate else 2, desc=f"calibrate {config}", disable=not progress, leave=False)
    variances: dict[str, float] = {}
    if detectors is None:
        detectors = fit_detectors(dataset, splits.detector, seed, detector_settings)
        variances = explained_variance(detectors)
    components["chosen"] = detector_settings.n_components
    # What each GMM got: fewer components than K when its reference set has fewer rows.
    components["fitted"] = {name: int(m.n_components_) for name, m in detectors.mixtures.items()}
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
        **fit_record(dataset, splits, detectors, dataset_path),
        "fused_reference_rows": fused_reference_rows(dataset, splits.detector),
        "gmm_components": components,
        "pca_explained_variance": variances,
        "warnings": variance_warnings(variances),
        "decision": conformal_entry(
            config,
            detectors,
            dataset,
            splits.mlp,
            # auto starts from the paper's rule, with the conformal thresholds where they can be fitted
            dataclasses.replace(decision_settings, rule=DEFAULT_RULE)
            if decision_settings.rule == AUTO_RULE
            else decision_settings,
        ),
    }
    for warning in manifest["warnings"]:
        logger.warning("calibrate %s: %s", config, warning)
    bundle = CalibrationBundle(
        config=config,
        detectors=detectors,
        router=router,
        think_router=think_router,
        backbone_id=dataset.backbone_id,
        manifest=manifest,
    )
    if decision_settings.rule == AUTO_RULE:
        bundle = choose_rule(bundle, dataset, splits.validation)
    if evaluate:
        bundle.manifest["metrics"] = evaluate_rows(bundle, dataset, splits.validation, seed)
        steps.update()
    steps.close()
    return bundle


def choose_rule(
    bundle: CalibrationBundle, dataset: Dataset, rows: npt.NDArray[np.int64]
) -> CalibrationBundle:
    """``--decision auto``: the bundle deciding by the rule its validation ``rows`` prefer
    (detector.decision.choose_decision_rule), with the choice and its reason in the manifest's ``decision``."""
    choice = choose_decision_rule(bundle, dataset, rows)
    if choice.rule != bundle.decision_rule:
        bundle = with_decision_rule(bundle, choice.rule)
    bundle.manifest["decision"]["chosen"] = {
        "by": "validation split (balanced accuracy, then TNR, then the paper's rule); its metrics are "
        "therefore optimistic",
        "reason": choice.reason,
    }
    logger.info("decision rule %s: %s", choice.rule, choice.reason)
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
        **fit_record(dataset, splits, detectors, dataset_path),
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
        bundle.manifest["metrics"] = evaluate_rows(bundle, dataset, splits.validation, seed)
    return bundle


@dataclass(frozen=True)
class MonitorSettings:
    """The run-time monitor's hyper-parameters (``att calibrate --monitor``; detector/monitor.py)."""

    alpha: float = field(
        default=0.05,
        metadata={"help": "at most this share of successful episodes raises an alarm, in expectation"},
    )
    progress_bins: int = field(
        default=4, metadata={"help": "reference GMM / kNN per equal-width bin of normalised progress"}
    )
    band_cells: int = field(default=10, metadata={"help": "progress cells of the conformal band's shape"})
    probe: bool = field(default=True, metadata={"help": "also fit SAFE's per-step MLP probe (a baseline)"})
    probe_epochs: int = field(default=100, metadata={"help": "the probe's training epochs"})

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"monitor alpha must be in (0, 1), got {self.alpha}")
        for name in ("progress_bins", "band_cells", "probe_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"monitor {name} must be >= 1, got {getattr(self, name)}")


def attach_monitor(
    bundle: CalibrationBundle, dataset: Dataset, splits: Splits, seed: int, settings: MonitorSettings
) -> CalibrationBundle:
    """Fit the run-time monitor into ``bundle``: references and probe on the detector split, the band on the MLP
    split's successes (held out from both the references and the validation rows ``att evaluate`` scores)."""
    if not dataset.has_steps:
        raise DatasetError(
            "steps_z_vis", "the monitor needs the per-step arrays (record them with att sim --collect)"
        )
    monitor = StepMonitor(
        alpha=settings.alpha,
        n_progress_bins=settings.progress_bins,
        n_band_cells=settings.band_cells,
        n_components=int(bundle.detectors.mixtures["gmm_fused"].n_components_),
        pca_components=int(bundle.detectors.projectors["gmm_fused"].n_components_),
        probe=settings.probe,
        probe_epochs=settings.probe_epochs,
        random_state=seed,
    ).fit(Rollouts.from_dataset(dataset, splits.detector), Rollouts.from_dataset(dataset, splits.mlp))
    manifest = dict(bundle.manifest)
    manifest["monitor"] = {
        "settings": asdict(settings),
        "reference_rows": "detector split (successes; the probe also its failures)",
        "calibration_rows": "MLP split successes",
    }
    return CalibrationBundle(
        config=bundle.config,
        detectors=bundle.detectors,
        router=bundle.router,
        think_router=bundle.think_router,
        backbone_id=bundle.backbone_id,
        manifest=manifest,
        baseline=bundle.baseline,
        monitor=monitor,
    )
