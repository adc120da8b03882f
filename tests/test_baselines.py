"""Table II's detector baselines (detector/baselines.py): logpZO on a Gaussian with a known answer, SAFE-MLP on
a separable toy, the conformal rule, bundles, the scoring service and router serving one, and the `att` commands."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.metrics import roc_auc_score

from att_wire.pb import scoring_pb2, scoring_pb2_grpc
from att_wire.tensors import from_proto, to_proto
from detector import BundleError, CalibrationBundle, Dataset, Decision, calibrate, save_dataset, split_dataset
from detector.ablate import run_ablation
from detector.baselines import (
    BaselineDetector,
    BaselineSettings,
    FlowMatchingDetector,
    SafeMLPDetector,
    binary_probabilities,
    conformal_threshold,
)
from detector.constants import canonical_config
from services.common.peers import Deadline, PeerError
from services.common.server import ServerConfig
from services.router.core import InProcessScoring, Router, RouterSettings
from services.scoring.core import BundleExpectation, BundleHolder
from services.scoring.server import ScoringServiceConfig, build_scoring_server

sys.path.insert(0, str(Path(__file__).parent))
from detector_synthetic import make_three_regime_dataset  # noqa: E402

torch.set_num_threads(1)

# Short training, so the module stays fast; the defaults are what `att calibrate` uses.
FAST = BaselineSettings(flow_train_steps=150, mlp_epochs=150)
MU, SIGMA, DIM = 3.0, 2.0, 4


# ----------------------------------------------------------------------------- logpZO


@pytest.fixture(scope="module")
def gaussian_flow() -> FlowMatchingDetector:
    """A flow fitted to N(MU, SIGMA^2 I) without standardisation: the flow itself must learn the affine map."""
    rows = MU + SIGMA * np.random.default_rng(0).standard_normal((2000, DIM))
    return FlowMatchingDetector(
        hidden_dim=64, train_steps=400, learning_rate=1e-2, standardize=False, random_state=0
    ).fit(rows)


def test_logpzo_maps_a_gaussian_to_its_standardised_noise(gaussian_flow: FlowMatchingDetector) -> None:
    # For straight-path flow matching between N(mu, s^2 I) and N(0, I) every marginal is an isotropic Gaussian,
    # so the probability-flow ODE's map from t = 0 to 1 is exactly x -> (x - mu) / s and logpZO's noise norm is
    # ||x - mu|| / s. The learned map is an approximation: 400 Adam steps of a 64-wide MLP give a median error
    # of ~0.1-0.2 per point (seed-dependent); the bounds below leave about twice that.
    u = np.random.default_rng(1).standard_normal((400, DIM))
    x = MU + SIGMA * u
    z = gaussian_flow.transport(x)
    error = np.linalg.norm(z - u, axis=1)
    assert np.median(error) < 0.3 and np.quantile(error, 0.95) < 0.6
    score = gaussian_flow.logpzo_score(x)
    assert np.median(np.abs(score - np.linalg.norm(u, axis=1))) < 0.3
    # Further out the map is extrapolated: a point 6 sigma away still scores far above every typical one.
    far = gaussian_flow.logpzo_score(MU + SIGMA * np.array([[6.0, 0.0, 0.0, 0.0], [0.0, -6.0, 0.0, 0.0]]))
    assert (far > 4.0).all() and (far < 8.0).all()
    assert far.min() > np.quantile(score, 0.99)
    np.testing.assert_allclose(gaussian_flow.score_samples(x), -score)


def test_logpzo_is_seeded_and_follows_the_estimator_contract() -> None:
    rows = np.random.default_rng(2).standard_normal((50, 3))
    flow = FlowMatchingDetector(hidden_dim=16, train_steps=20)
    with pytest.raises(NotFittedError):
        flow.logpzo_score(rows)
    a, b = clone(flow).fit(rows), clone(flow).fit(rows)
    assert a is not flow and flow.get_params()["train_steps"] == 20
    for key in a.weights_:
        np.testing.assert_array_equal(a.weights_[key], b.weights_[key])
    other = FlowMatchingDetector(hidden_dim=16, train_steps=20, random_state=1).fit(rows)
    assert not np.array_equal(other.weights_["0_weight"], a.weights_["0_weight"])
    with pytest.raises(ValueError, match="3 features"):
        a.logpzo_score(rows[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        a.logpzo_score(np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match="train_steps must be >= 1"):
        FlowMatchingDetector(train_steps=0).fit(rows)
    with pytest.raises(ValueError, match="at least 2 samples"):
        flow.fit(rows[:1])


# scikit-learn's own estimator checks on both baselines: tests/test_estimator_checks.py.


# ----------------------------------------------------------------------------- SAFE-MLP


def test_safe_mlp_learns_a_separable_toy() -> None:
    rng = np.random.default_rng(3)
    direction = rng.standard_normal(20)
    direction /= np.linalg.norm(direction)

    def draw(n: int) -> tuple[np.ndarray, np.ndarray]:
        failed = (rng.random(n) < 0.4).astype(np.int64)
        rows = rng.standard_normal((n, 20)) * 0.5 + np.where(failed[:, None] == 1, 3.0, -3.0) * direction
        return rows, failed

    x_train, y_train = draw(200)
    x_test, y_test = draw(200)
    mlp = SafeMLPDetector(hidden_dim=32, epochs=150, random_state=0).fit(x_train, y_train)
    score = mlp.failure_score(x_test)
    assert ((0.0 < score) & (score < 1.0)).all()
    assert roc_auc_score(y_test, score) == 1.0
    assert score[y_test == 1].min() > score[y_test == 0].max()
    threshold = conformal_threshold(mlp.failure_score(x_train[y_train == 0]), 0.2)
    # Separable: every failure lies above the conformal threshold; about alpha of the successes do too.
    flagged = score >= threshold
    assert flagged[y_test == 1].all() and 0.6 <= (~flagged[y_test == 0]).mean() < 1.0
    with pytest.raises(ValueError, match="needs exactly 2 classes"):
        SafeMLPDetector(epochs=1).fit(x_train, np.zeros(200))
    with pytest.raises(ValueError, match="needs exactly 2 classes"):
        SafeMLPDetector(epochs=1).fit(x_train, np.arange(200) % 3)


# ----------------------------------------------------------------------------- the binary rule


def test_conformal_threshold_and_the_binary_rule() -> None:
    scores = np.arange(1.0, 11.0)  # ten successful calibration rollouts
    assert conformal_threshold(scores, 0.2) == 9.0  # ceil(11 * 0.8) = 9th smallest
    assert conformal_threshold(scores, 0.05) == 10.0  # ceil(11 * 0.95) = 11 > 10: the largest
    assert conformal_threshold(scores[:1], 0.2) == 1.0
    with pytest.raises(ValueError, match="at least one"):
        conformal_threshold([], 0.2)
    arrays = {"threshold": np.array([9.0], np.float32), "scale": np.array([1.0], np.float32)}
    u = np.array([[1.0], [8.99], [9.0], [30.0], [np.nan]], np.float32)
    p = binary_probabilities(arrays, u)
    assert (p[:4, int(Decision.THINK)] == 0).all()
    decisions = np.argmax(p[:4], axis=1)
    # Below the threshold Act; at it and above Abstain (never Act without evidence); NaN gives no evidence.
    assert decisions.tolist() == [Decision.ACT, Decision.ACT, Decision.ABSTAIN, Decision.ABSTAIN]
    assert np.isnan(p[4]).all()
    np.testing.assert_allclose(p[:4].sum(axis=1), 1.0, atol=1e-6)
    assert np.all(np.diff(p[:4, int(Decision.ABSTAIN)]) >= 0)  # monotone: ROC-AUC is the score's own


# ----------------------------------------------------------------------------- bundles


@pytest.fixture(scope="module")
def dataset() -> Dataset:
    return make_three_regime_dataset(n=240, seed=0)


@pytest.fixture(scope="module")
def fitted(dataset: Dataset) -> dict[str, CalibrationBundle]:
    return {
        config: calibrate(dataset, config, 0, baseline_settings=FAST) for config in ("logpzo", "safe_mlp")
    }


@pytest.fixture(scope="module")
def bundle_dirs(
    fitted: dict[str, CalibrationBundle], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("baseline_bundles")
    return {config: bundle.save(root / config) for config, bundle in fitted.items()}


@pytest.mark.parametrize("config", ["logpzo", "safe_mlp"])
def test_baseline_bundle_round_trip_gives_identical_scores(
    dataset: Dataset, fitted: dict[str, CalibrationBundle], bundle_dirs: dict[str, Path], config: str
) -> None:
    bundle = CalibrationBundle.load(bundle_dirs[config], backbone_id=dataset.backbone_id)
    manifest = bundle.manifest
    assert bundle.config == config and bundle.score_vector_names == (config,)
    assert manifest["router"]["architecture"] == "binary" and manifest["baseline"]["name"] == config
    assert manifest["baseline"]["settings"]["alpha"] == 0.2
    assert manifest["baseline"]["input"] == {"logpzo": "pca_fused", "safe_mlp": "z_fused"}[config]
    assert manifest["metrics"]["binary"]["roc_auc"] > 0.6  # it detects something on the three regimes
    fresh = fitted[config]  # before saving
    u = bundle.score_vector(dataset.z_vis, dataset.z_text)
    np.testing.assert_array_equal(u, fresh.score_vector(dataset.z_vis, dataset.z_text))
    probabilities = bundle.classify(u)
    np.testing.assert_array_equal(probabilities, fresh.classify(u))
    decisions = np.argmax(probabilities, axis=1)
    assert set(decisions.tolist()) == {int(Decision.ACT), int(Decision.ABSTAIN)}  # binary: never Think
    threshold = manifest["baseline"]["threshold"]
    np.testing.assert_array_equal(decisions == int(Decision.ABSTAIN), u[:, 0] >= np.float32(threshold))
    # The conformal threshold: at most alpha of the calibration successes (the MLP split's) score at or above.
    mlp_rows = split_dataset(dataset.outcome, 0).mlp
    calibration = mlp_rows[dataset.outcome[mlp_rows] == 1]
    calibration_u = bundle.score_vector(dataset.z_vis[calibration], dataset.z_text[calibration])[:, 0]
    assert (calibration_u >= np.float32(threshold)).mean() <= 0.2 + 1.0 / calibration.size
    one = bundle.score_vector(dataset.z_vis[:1], dataset.z_text[:1])
    np.testing.assert_allclose(one, u[:1], rtol=1e-5)


def test_a_broken_baseline_bundle_is_refused(bundle_dirs: dict[str, Path], tmp_path: Path) -> None:
    broken = shutil.copytree(bundle_dirs["logpzo"], tmp_path / "b")
    manifest_path = broken / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["baseline"]["params"]["hidden_dim"] = 7
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="baseline 'logpzo'.*weights.0_weight"):
        CalibrationBundle.load(broken)
    manifest["baseline"] = None
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="manifest baseline must name 'logpzo'"):
        CalibrationBundle.load(broken)


@pytest.mark.parametrize(
    "estimator",
    [FlowMatchingDetector(hidden_dim=8, train_steps=5, ode_steps=2), SafeMLPDetector(hidden_dim=8, epochs=3)],
    ids=["logpzo", "safe_mlp"],
)
def test_both_baselines_store_their_tensors_the_same_way(estimator: BaselineDetector) -> None:
    rows = np.random.default_rng(1).standard_normal((40, 5))
    fitted = estimator.fit(rows, np.arange(40) % 2)
    arrays = fitted.arrays()
    assert {"mean", "scale"} <= set(arrays) and all(
        key in ("mean", "scale") or key.startswith("weights.") for key in arrays
    )
    assert {key: value.shape for key, value in arrays.items()} == type(fitted).expected_shapes(
        fitted.get_params(), 5
    )
    again = type(fitted).from_arrays(fitted.get_params(), arrays, 5)
    np.testing.assert_array_equal(again.scores(rows), fitted.scores(rows))
    with pytest.raises(ValueError, match=f"{fitted.config}: tensor 'scale' must be positive"):
        type(fitted).from_arrays(fitted.get_params(), {**arrays, "scale": -arrays["scale"]}, 5)
    with pytest.raises(ValueError, match=f"{fitted.config}: lacks the tensor 'mean'"):
        type(fitted).from_arrays(fitted.get_params(), {k: v for k, v in arrays.items() if k != "mean"}, 5)


# ----------------------------------------------------------------------------- serving


class _NoThink:
    def think(self, observation: object, timeout_s: float) -> object:
        raise PeerError("embedding", "failed", "a binary baseline must never ask for Think")


def test_scoring_service_and_router_serve_a_baseline_bundle(
    dataset: Dataset, bundle_dirs: dict[str, Path]
) -> None:
    path = bundle_dirs["logpzo"]
    bundle = CalibrationBundle.load(path)
    built = build_scoring_server(ScoringServiceConfig(bundle=str(path), server=ServerConfig(metrics_port=0)))
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    try:
        stub = scoring_pb2_grpc.ScoringStub(channel)
        z_vis, z_text = dataset.z_vis[:6], dataset.z_text[:6]
        response = stub.Score(
            scoring_pb2.ScoreRequest(z_vis=to_proto(z_vis), z_text=to_proto(z_text)), timeout=10
        )
        assert tuple(response.score_vector_names) == ("logpzo",)
        u = from_proto(response.score_vector, "u", dtype="float32", shape=(6, 1))
        np.testing.assert_array_equal(u, bundle.score_vector(z_vis, z_text))
        detector_scores = from_proto(response.detector_scores, "d", dtype="float32", shape=(6, 4))
        np.testing.assert_array_equal(detector_scores, bundle.detector_scores(z_vis, z_text))
        info = stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5)
        assert info.config == "logpzo" and json.loads(info.manifest_json)["baseline"]["name"] == "logpzo"
    finally:
        channel.close()
        built.stop()
    holder = BundleHolder(path, BundleExpectation(), root=path.parent)
    router = Router(holder, InProcessScoring(holder), _NoThink(), RouterSettings())  # type: ignore[arg-type]
    expected = np.argmax(bundle.classify(bundle.score_vector(dataset.z_vis, dataset.z_text)), axis=1)
    seen = set()
    for row in range(40):
        result = router.route(
            f"ep{row}", None, dataset.z_vis[row : row + 1], dataset.z_text[row : row + 1], Deadline(5.0)
        )
        assert result.decision in (Decision.ACT, Decision.ABSTAIN) and not result.observation_needed
        assert int(result.decision) == int(expected[row])
        seen.add(result.decision)
    assert seen == {Decision.ACT, Decision.ABSTAIN}


# ----------------------------------------------------------------------------- att commands


def _att(*argv: str) -> int:
    from tools.cli import main

    return main(list(argv))


def test_cli_calibrate_and_evaluate_select_a_baseline(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dataset = make_three_regime_dataset(n=96, seed=2)
    data = save_dataset(
        tmp_path / "d.npz",
        z_vis=dataset.z_vis,
        z_text=dataset.z_text,
        outcome=dataset.outcome,
        episode_id=dataset.episode_id,
        suite=dataset.suite,
        variant=dataset.variant,
        meta=dataset.meta,
        z_text_think=dataset.z_text_think,
    )
    out = tmp_path / "bundle"
    assert (
        _att(
            "calibrate",
            "--dataset",
            str(data),
            "--out",
            str(out),
            "--config",
            "safe_mlp",
            "--baseline-alpha",
            "0.1",
        )
        == 0
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"] == "safe_mlp" and manifest["baseline"]["settings"]["alpha"] == 0.1
    assert (
        _att("evaluate", "--bundle", str(out), "--dataset", str(data), "--report", str(tmp_path / "r")) == 0
    )
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["config"] == "safe_mlp"
    assert report["binary"] == pytest.approx(manifest["metrics"]["binary"])
    assert report["counts"]["initial"]["think"] == 0
    with pytest.raises(SystemExit):
        _att("calibrate", "--dataset", str(data), "--out", str(out), "--baseline-alpha", "1.5")
    with pytest.raises(SystemExit):
        _att("ablate", "--dataset", str(data), "--report", str(tmp_path / "a"), "--baselines", "logpzo,knn")
    assert canonical_config("logpzo") == "logpzo"
    capsys.readouterr()


def test_ablate_lays_the_baselines_beside_ours(tmp_path: Path) -> None:
    dataset = make_three_regime_dataset(n=120, seed=4)
    paths = run_ablation(
        dataset, tmp_path, seeds=1, fractions=(0.5,), configs=("gmm_fused",), baseline_settings=FAST
    )
    table = json.loads(paths["baseline_comparison.json"].read_text())
    assert list(table["methods"]) == ["logpzo", "safe_mlp", "gmm_fused"]
    for stats in table["methods"].values():
        for metric in ("balanced_accuracy", "tpr", "tnr", "roc_auc", "abstain_rate"):
            assert 0.0 <= stats[metric]["mean"] <= 1.0 and stats[metric]["n"] == 1
        assert stats["cost_us"]["mean"] > 0
    # Ours is the component analysis' own fit: the same binary metrics as Table I's row.
    component = json.loads(paths["component_analysis.json"].read_text())["configs"]["gmm_fused"]
    for metric in ("balanced_accuracy", "roc_auc"):
        assert table["methods"]["gmm_fused"][metric]["mean"] == pytest.approx(component[metric]["mean"])
    text = paths["baseline_comparison.md"].read_text()
    assert "logpZO (FAIL-Detect)" in text and "SAFE-MLP" in text and "Ours (MLP + GMM (fused))" in text
