"""scikit-learn's own estimator checks on every estimator of the project that subclasses BaseEstimator.

The five that fit on a feature matrix X pass all of them (fit returns self, fitted attributes end in _,
n_features_in_, NaN / Inf and sparse input rejected, dtypes, pickling, idempotent fits, subset and order
invariance of score_samples / transform, ...). check_array_api_input skips itself: these estimators are numpy
only and scikit-learn runs that check only under SCIPY_ARRAY_API=1.

The run-time monitor's two estimators fit on trajectories, not on X: the checks that fit on a 2-D X cannot
apply to them and are declared below, strictly (one that starts to pass fails the test, so the list stays
true); the others (parameters, cloning, repr, tags, nothing set in __init__) run as for the rest. The smallest
settings the checks allow keep the module to seconds.
"""

from __future__ import annotations

import importlib
import pkgutil

import torch
from sklearn.base import BaseEstimator
from sklearn.utils.estimator_checks import parametrize_with_checks

import detector
from detector.baselines import BaselineDetector, FlowMatchingDetector, SafeMLPDetector
from detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture
from detector.monitor import FunctionalConformalBand, StepMonitor

torch.set_num_threads(1)

ESTIMATORS = [
    FeatureProjector(n_components=2, random_state=0),
    ShrunkGaussianMixture(n_components=2, n_init=1, random_state=0),
    NearestNeighborDetector(),
    FlowMatchingDetector(hidden_dim=8, train_steps=3, batch_size=16, ode_steps=1),
    SafeMLPDetector(hidden_dim=8, epochs=2),
    FunctionalConformalBand(),
    StepMonitor(),
]

# The checks that call fit(X) or fit(X, y) with a 2-D X.
_FIT_ON_X = (
    "check_complex_data",
    "check_dict_unchanged",
    "check_dont_overwrite_parameters",
    "check_dtype_object",
    "check_estimator_sparse_array",
    "check_estimator_sparse_matrix",
    "check_estimator_sparse_tag",
    "check_estimators_dtypes",
    "check_estimators_empty_data_messages",
    "check_estimators_fit_returns_self",
    "check_estimators_nan_inf",
    "check_estimators_overwrite_params",
    "check_estimators_pickle",
    "check_f_contiguous_array_estimator",
    "check_fit1d",
    "check_fit2d_1feature",
    "check_fit2d_1sample",
    "check_fit2d_predict1d",
    "check_fit_check_is_fitted",
    "check_fit_idempotent",
    "check_fit_score_takes_y",
    "check_methods_sample_order_invariance",
    "check_methods_subset_invariance",
    "check_n_features_in",
    "check_n_features_in_after_fitting",
    "check_pipeline_consistency",
    "check_positive_only_tag_during_fit",
    "check_readonly_memmap_input",
)


def expected_failed_checks(estimator: BaseEstimator) -> dict[str, str]:
    """The checks that cannot apply to ``estimator`` by design, each with its reason."""
    if isinstance(estimator, FunctionalConformalBand):
        why = "fit takes score trajectories (scores (N, T, K), progress (N, T), valid (N, T)), not a 2-D X"
        return dict.fromkeys(_FIT_ON_X, why)
    if isinstance(estimator, StepMonitor):
        why = "fit takes two Rollouts (reference, calibration: per-step embeddings of episodes), not a 2-D X"
        return dict.fromkeys(_FIT_ON_X, why)
    return {}


@parametrize_with_checks(ESTIMATORS, expected_failed_checks=expected_failed_checks, xfail_strict=True)
def test_sklearn_estimator_checks(estimator, check) -> None:  # type: ignore[no-untyped-def]
    check(estimator)


def test_every_estimator_of_the_detector_is_checked() -> None:
    """A new BaseEstimator subclass must join ESTIMATORS (the project's estimators all live in detector/)."""
    defined = {
        cls
        for info in pkgutil.iter_modules(detector.__path__)
        for cls in vars(importlib.import_module(f"detector.{info.name}")).values()
        if isinstance(cls, type)
        and issubclass(cls, BaseEstimator)
        and cls.__module__.startswith("detector.")
        and not cls.__name__.startswith("_")
    }
    checked = {type(estimator) for estimator in ESTIMATORS}
    assert checked <= defined
    # BaselineDetector is the baselines' base, checked through FlowMatchingDetector and SafeMLPDetector.
    assert defined - checked == {BaselineDetector}
