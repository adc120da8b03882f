"""Complexity detector (paper Sec. III): embeddings -> OOD scores u -> router MLP -> Act / Think / Abstain.

A plain library (no gRPC); the scoring and router services wrap it. See INTERFACES.md section A.
"""

from detector.bundle import BundleError, CalibrationBundle, DetectorBank
from detector.calibrate import DetectorSettings, calibrate, fit_detectors
from detector.constants import CONFIG_SCORES, CONFIGS, DETECTOR_NAMES, Decision, config_scores
from detector.dataset import (
    Dataset,
    DatasetError,
    Splits,
    fuse,
    load_dataset,
    save_dataset,
    split_dataset,
)
from detector.estimators import (
    FeatureProjector,
    NearestNeighborDetector,
    ShrunkGaussianMixture,
    mahalanobis,
    shrink_covariance,
)
from detector.evaluation import evaluate_rows
from detector.router import TrainSettings, labelled_samples
from detector.think import ThinkResolution, resolve_think

__all__ = [
    "CONFIGS",
    "CONFIG_SCORES",
    "DETECTOR_NAMES",
    "BundleError",
    "CalibrationBundle",
    "Dataset",
    "DatasetError",
    "Decision",
    "DetectorBank",
    "DetectorSettings",
    "FeatureProjector",
    "NearestNeighborDetector",
    "ShrunkGaussianMixture",
    "Splits",
    "ThinkResolution",
    "TrainSettings",
    "calibrate",
    "config_scores",
    "evaluate_rows",
    "fit_detectors",
    "fuse",
    "labelled_samples",
    "load_dataset",
    "mahalanobis",
    "resolve_think",
    "save_dataset",
    "shrink_covariance",
    "split_dataset",
]
