"""Tests of the complexity detector library (detector) and its `att` commands."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture
from sklearn.neighbors import NearestNeighbors
from sklearn.preprocessing import StandardScaler

from detector import (
    CONFIGS,
    DETECTOR_NAMES,
    BundleError,
    CalibrationBundle,
    Dataset,
    DatasetError,
    Decision,
    FeatureProjector,
    NearestNeighborDetector,
    ShrunkGaussianMixture,
    TrainSettings,
    calibrate,
    fuse,
    labelled_samples,
    load_dataset,
    mahalanobis,
    resolve_think,
    save_dataset,
    shrink_covariance,
    split_dataset,
)
from detector.ablate import component_analysis
from detector.estimators import _CountingIndex
from detector.evaluation import binary_metrics, three_class_metrics
from detector.router import build_network, forward_numpy, network_arrays

sys.path.insert(0, str(Path(__file__).parent))
from detector_synthetic import make_three_regime_dataset  # noqa: E402

torch.set_num_threads(1)

FAST = TrainSettings(max_epochs=120, patience=15)


def _dataset_arrays(ds: Dataset) -> dict[str, np.ndarray]:
    arrays = {
        "z_vis": ds.z_vis,
        "z_text": ds.z_text,
        "outcome": ds.outcome,
        "episode_id": ds.episode_id,
        "suite": ds.suite,
        "variant": ds.variant,
        "meta_json": np.array(json.dumps(ds.meta)),
    }
    if ds.z_text_think is not None:
        arrays["z_text_think"] = ds.z_text_think
    return arrays


def _save(ds: Dataset, path: Path) -> Path:
    return save_dataset(
        path,
        z_vis=ds.z_vis,
        z_text=ds.z_text,
        outcome=ds.outcome,
        episode_id=ds.episode_id,
        suite=ds.suite,
        variant=ds.variant,
        meta=ds.meta,
        z_text_think=ds.z_text_think,
    )


@pytest.fixture(scope="module")
def small_ds() -> Dataset:
    return make_three_regime_dataset(n=240, seed=3)


@pytest.fixture(scope="module")
def bundle_dir(small_ds: Dataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bundle") / "gmm_fused"
    calibrate(small_ds, "gmm_fused", seed=0, train_settings=FAST).save(out)
    return out


# ----------------------------------------------------------------------------- formulas


def test_fuse_concatenates_unit_norm_halves() -> None:
    rng = np.random.default_rng(0)
    vis, text = rng.standard_normal((5, 7)) * 3, rng.standard_normal((5, 4)) + 2
    fused = fuse(vis, text)
    assert fused.shape == (5, 11) and fused.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(fused[:, :7], axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(fused[:, 7:], axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(fused[:, :7], vis / np.linalg.norm(vis, axis=1, keepdims=True), rtol=1e-6)


def test_projector_equals_standardise_then_pca() -> None:
    rng = np.random.default_rng(1)
    X = rng.standard_normal((60, 12)) @ rng.standard_normal((12, 12)) + 4.0
    projector = FeatureProjector(n_components=5, random_state=0).fit(X)
    scaled = StandardScaler().fit(X)
    pca = PCA(n_components=5, svd_solver="full").fit(scaled.transform(X))
    np.testing.assert_allclose(projector.transform(X), pca.transform(scaled.transform(X)), atol=1e-10)
    assert projector.n_components_ == 5
    # D' is capped by the number of samples (PCA cannot find more directions than rows).
    assert FeatureProjector(n_components=64).fit(X[:10]).n_components_ == 10


def test_gmm_score_is_min_mahalanobis_of_shrunk_components() -> None:
    rng = np.random.default_rng(2)
    X = np.concatenate([rng.standard_normal((80, 6)) + 4, rng.standard_normal((80, 6)) * 0.5 - 3])
    queries = rng.standard_normal((25, 6)) * 3
    gmm = ShrunkGaussianMixture(n_components=2, n_init=2, shrinkage=0.01, random_state=0).fit(X)
    # Same EM run through scikit-learn directly, then the shrinkage formula written out.
    ref = GaussianMixture(
        n_components=2, covariance_type="full", n_init=2, reg_covar=1e-6, max_iter=200, random_state=0
    ).fit(X)
    d = X.shape[1]
    expected_cov = np.stack([0.99 * c + 0.01 * np.trace(c) / d * np.eye(d) for c in ref.covariances_])
    np.testing.assert_allclose(gmm.covariances_, expected_cov, rtol=1e-10)
    np.testing.assert_allclose(gmm.means_, ref.means_)
    direct = np.stack(
        [
            np.sqrt(np.einsum("ij,jk,ik->i", queries - mu, np.linalg.inv(cov), queries - mu))
            for mu, cov in zip(gmm.means_, expected_cov, strict=True)
        ],
        axis=1,
    )
    np.testing.assert_allclose(gmm.component_distances(queries), direct, rtol=1e-8)
    np.testing.assert_allclose(gmm.gmm_score(queries), direct.min(axis=1), rtol=1e-8)
    np.testing.assert_allclose(gmm.score_samples(queries), -direct.min(axis=1), rtol=1e-8)
    np.testing.assert_allclose(mahalanobis(queries, gmm.means_[0], expected_cov[0]), direct[:, 0], rtol=1e-8)
    # float32 input (the bundle's hot path) agrees to float32 precision.
    np.testing.assert_allclose(gmm.distances(queries.astype(np.float32)), direct.min(axis=1), rtol=1e-5)


@pytest.mark.parametrize("algorithm", ["ivf", "brute", "sklearn"])
def test_knn_score_is_distance_to_nearest_reference_row(algorithm: str) -> None:
    rng = np.random.default_rng(3)
    reference, queries = rng.standard_normal((300, 8)), rng.standard_normal((150, 8))
    knn = NearestNeighborDetector(algorithm=algorithm, chunk_size=64).fit(reference)
    direct = np.sqrt(((queries[:, None, :] - reference[None, :, :]) ** 2).sum(-1)).min(axis=1)
    np.testing.assert_allclose(knn.knn_score(queries), direct, rtol=1e-5)
    sk_dist, _ = NearestNeighbors(n_neighbors=1).fit(reference).kneighbors(queries)
    np.testing.assert_allclose(knn.knn_score(queries), sk_dist[:, 0], rtol=1e-5)
    np.testing.assert_allclose(knn.knn_score(reference[:5]), 0.0, atol=1e-6)
    np.testing.assert_allclose(knn.score_samples(queries[:3]), -direct[:3], rtol=1e-5)


def _scene_rows(rng: np.random.Generator, centres: np.ndarray, n: int, spread: float) -> np.ndarray:
    return centres[rng.integers(0, len(centres), n)] + spread * rng.standard_normal((n, centres.shape[1]))


def test_ivf_knn_is_exact_and_reads_few_rows_near_seen_scenes() -> None:
    rng = np.random.default_rng(11)
    seen, unseen = rng.standard_normal((30, 16)) * 3.0, rng.standard_normal((30, 16)) * 3.0
    reference = _scene_rows(rng, seen, 3000, 0.3).astype(np.float32)
    near = _scene_rows(rng, seen, 200, 0.9)  # new and shifted states of seen scenes
    far = _scene_rows(rng, unseen, 100, 0.3)  # scenes the reference never saw
    # The index of NearestNeighborDetector, counting the (query, row) pairs it compares.
    knn = _CountingIndex().fit(reference)
    assert len(knn.cluster_radius_) == round(np.sqrt(3000) / 2)
    for queries in (near, far, np.concatenate([near, far, reference[:7]])):
        direct = np.sqrt(((queries[:, None, :] - reference[None].astype(np.float64)) ** 2).sum(-1)).min(
            axis=1
        )
        np.testing.assert_allclose(knn.distances(queries.astype(np.float32)), direct, rtol=1e-5, atol=1e-6)
        one_by_one = [knn.distances(q[None].astype(np.float32))[0] for q in queries[:20]]
        np.testing.assert_allclose(one_by_one, direct[:20], rtol=1e-5, atol=1e-6)
    knn.compared = 0
    knn.nearest(near.astype(np.float32))
    assert knn.compared < 0.2 * near.shape[0] * reference.shape[0]  # the bound skipped most cells


def test_ivf_knn_chooses_more_cells_for_more_scenes_and_stays_exact() -> None:
    rng = np.random.default_rng(14)
    few, many = rng.standard_normal((8, 16)) * 4.0, rng.standard_normal((160, 16)) * 4.0
    chosen = {}
    for name, centres in (("few", few), ("many", many)):
        reference = _scene_rows(rng, centres, 4096, 0.2).astype(np.float32)
        knn = NearestNeighborDetector(random_state=3).fit(reference)
        assert sorted(knn.cell_costs_) == [16, 32, 64, 128]  # sqrt(4096) x (1/4, 1/2, 1, 2)
        chosen[name] = min(knn.cell_costs_, key=knn.cell_costs_.__getitem__)
        assert len(knn.cluster_radius_) == chosen[name]
        again = NearestNeighborDetector(random_state=3).fit(reference)
        assert again.cell_costs_ == knn.cell_costs_  # seeded: the same choice on every load of a bundle
        queries = _scene_rows(rng, centres, 300, 0.5).astype(np.float32)
        direct = np.sqrt(((queries[:, None, :] - reference[None].astype(np.float64)) ** 2).sum(-1)).min(
            axis=1
        )
        np.testing.assert_allclose(knn.distances(queries), direct, rtol=1e-5, atol=1e-6)
    # 160 scenes in 16 or 32 cells would put several scenes in each cell, and the bounds would admit most cells.
    assert chosen["many"] >= 64 and chosen["many"] > chosen["few"]


def test_ivf_knn_bounds_stay_exact_far_from_the_origin() -> None:
    # float32 rounding of ||q||^2 - 2 q.c + ||c||^2 grows with the norms; the bound's slack must cover it.
    rng = np.random.default_rng(13)
    centres = rng.standard_normal((20, 8)) + 300.0
    reference = _scene_rows(rng, centres, 2000, 0.05).astype(np.float32)
    queries = np.concatenate([_scene_rows(rng, centres, 300, 0.1), reference[:50] + 1e-3]).astype(np.float32)
    knn = NearestNeighborDetector().fit(reference)
    direct = np.sqrt(((queries[:, None, :] - reference[None].astype(np.float64)) ** 2).sum(-1)).min(axis=1)
    np.testing.assert_allclose(knn.distances(queries), direct, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        [knn.distances(q[None])[0] for q in queries[::7]], direct[::7], rtol=1e-4, atol=1e-5
    )


def test_ivf_knn_stays_exact_without_structure_and_with_duplicate_rows() -> None:
    rng = np.random.default_rng(12)
    flat = rng.standard_normal((2000, 24)).astype(np.float32)
    queries = rng.standard_normal((300, 24)).astype(np.float32)
    for reference in (flat, np.repeat(flat[:5], 40, axis=0)):  # 200 rows, 5 distinct: empty k-means cells
        knn = NearestNeighborDetector().fit(reference)
        direct = np.sqrt(((queries[:, None, :] - reference[None].astype(np.float64)) ** 2).sum(-1)).min(
            axis=1
        )
        np.testing.assert_allclose(knn.distances(queries), direct, rtol=1e-5)
    np.testing.assert_allclose(
        NearestNeighborDetector().fit(flat[:1]).distances(queries[:3]),
        np.linalg.norm(queries[:3] - flat[0], axis=1),
        rtol=1e-6,
    )


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"n_neighbors": 2}, "only 1-NN"),
        ({"algorithm": "annoy"}, "algorithm must be one of"),
        ({"n_clusters": 0}, "n_clusters must be >= 1"),
        ({"chunk_size": 0}, "chunk_size must be >= 1"),
    ],
)
def test_knn_rejects_bad_hyper_parameters(params: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        NearestNeighborDetector(**params).fit(np.zeros((4, 2)))


def test_shrinkage_keeps_covariance_invertible_with_fewer_samples_than_dims() -> None:
    rng = np.random.default_rng(4)
    n, d = 6, 20
    sample_cov = np.cov(rng.standard_normal((n, d)), rowvar=False)
    assert np.linalg.matrix_rank(sample_cov) < d  # singular: no inverse, no Cholesky
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(sample_cov)
    shrunk = shrink_covariance(sample_cov, 0.01)
    eigenvalues = np.linalg.eigvalsh(shrunk)
    assert eigenvalues.min() >= 0.01 * np.trace(sample_cov) / d * (1 - 1e-9)
    np.linalg.cholesky(shrunk)
    np.testing.assert_allclose(shrunk @ np.linalg.inv(shrunk), np.eye(d), atol=1e-8)
    np.testing.assert_allclose(np.trace(shrunk), np.trace(sample_cov))  # shrinkage keeps the total variance
    # A whole GMM fitted on n < d rows still scores every query finitely.
    gmm = ShrunkGaussianMixture(n_components=2, n_init=2, random_state=0).fit(rng.standard_normal((12, d)))
    assert np.isfinite(gmm.gmm_score(rng.standard_normal((4, d)))).all()
    with pytest.raises(ValueError, match="shrinkage"):
        shrink_covariance(sample_cov, 1.5)


# scikit-learn's own estimator checks on these estimators: tests/test_estimator_checks.py.


# ----------------------------------------------------------------------------- dataset


def test_dataset_round_trip(small_ds: Dataset, tmp_path: Path) -> None:
    path = _save(small_ds, tmp_path / "d.npz")
    with np.load(path, allow_pickle=False) as npz:
        assert "z_fused" not in npz.files and npz["meta_json"].shape == ()
    loaded = load_dataset(path)
    for name in ("z_vis", "z_text", "outcome", "episode_id", "suite", "variant"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(small_ds, name))
    np.testing.assert_array_equal(loaded.z_text_think, small_ds.z_text_think)
    assert loaded.meta["backbone_id"] == "synthetic-smolvla" and loaded.meta["vision_dim"] == 48
    assert loaded.has_think.sum() == small_ds.has_think.sum() > 0
    np.testing.assert_allclose(loaded.z_fused, fuse(small_ds.z_vis, small_ds.z_text))


def _corrupt(arrays: dict[str, np.ndarray], case: str) -> dict[str, np.ndarray]:
    arrays = dict(arrays)
    n = arrays["z_vis"].shape[0]
    if case == "missing z_text":
        del arrays["z_text"]
    elif case == "z_vis float64":
        arrays["z_vis"] = arrays["z_vis"].astype(np.float64)
    elif case == "z_vis 1-D":
        arrays["z_vis"] = arrays["z_vis"][:, 0].copy()
    elif case == "z_text rows":
        arrays["z_text"] = arrays["z_text"][:-1]
    elif case == "z_vis NaN":
        arrays["z_vis"] = arrays["z_vis"].copy()
        arrays["z_vis"][7, 3] = np.nan
    elif case == "z_text Inf":
        arrays["z_text"] = arrays["z_text"].copy()
        arrays["z_text"][2, 0] = np.inf
    elif case == "z_text_think partial NaN":
        think = arrays["z_text_think"].copy()
        row = int(np.flatnonzero(np.isfinite(think).all(axis=1))[0])
        think[row, 0] = np.nan
        arrays["z_text_think"] = think
    elif case == "z_text_think columns":
        arrays["z_text_think"] = arrays["z_text_think"][:, :-1]
    elif case == "outcome int64":
        arrays["outcome"] = arrays["outcome"].astype(np.int64)
    elif case == "outcome values":
        arrays["outcome"] = arrays["outcome"].copy()
        arrays["outcome"][0] = 2
    elif case == "outcome rows":
        arrays["outcome"] = arrays["outcome"][:-2]
    elif case == "suite bytes":
        arrays["suite"] = arrays["suite"].astype("S")
    elif case == "variant rows":
        arrays["variant"] = arrays["variant"][: n // 2]
    elif case == "episode_id duplicate":
        arrays["episode_id"] = arrays["episode_id"].copy()
        arrays["episode_id"][1] = arrays["episode_id"][0]
    elif case == "episode_id object":
        arrays["episode_id"] = arrays["episode_id"].astype(object)
    elif case == "meta_json not JSON":
        arrays["meta_json"] = np.array("{not json")
    elif case == "meta_json 1-D":
        arrays["meta_json"] = np.array(["{}"])
    elif case == "meta_json dims":
        arrays["meta_json"] = np.array(json.dumps({"vision_dim": 999}))
    return arrays


@pytest.mark.parametrize(
    ("case", "array", "problem"),
    [
        ("missing z_text", "z_text", "missing"),
        ("z_vis float64", "z_vis", "float32"),
        ("z_vis 1-D", "z_vis", "2-D"),
        ("z_text rows", "z_text", "rows"),
        ("z_vis NaN", "z_vis", "NaN"),
        ("z_text Inf", "z_text", "Inf"),
        ("z_text_think partial NaN", "z_text_think", "all-NaN"),
        ("z_text_think columns", "z_text_think", "columns"),
        ("outcome int64", "outcome", "int8"),
        ("outcome values", "outcome", "0 or 1"),
        ("outcome rows", "outcome", "shape"),
        ("suite bytes", "suite", "unicode"),
        ("variant rows", "variant", "shape"),
        ("episode_id duplicate", "episode_id", "unique"),
        ("episode_id object", "episode_id", "pickle"),
        ("meta_json not JSON", "meta_json", "JSON"),
        ("meta_json 1-D", "meta_json", "0-d"),
        ("meta_json dims", "meta_json", "vision_dim"),
    ],
)
def test_bad_dataset_names_the_array(
    small_ds: Dataset, tmp_path: Path, case: str, array: str, problem: str
) -> None:
    path = tmp_path / "bad.npz"
    arrays = _corrupt(_dataset_arrays(small_ds), case)
    np.savez(path, allow_pickle=True, **arrays) if case == "episode_id object" else np.savez(path, **arrays)
    with pytest.raises(DatasetError, match=problem) as info:
        load_dataset(path)
    assert info.value.array == array
    assert str(info.value).startswith(f"{array}:")


def test_unreadable_dataset_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "absent.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="not a readable .npz") as info:
        load_dataset(tmp_path / "junk.npz")
    assert info.value.array == "file"


def test_save_dataset_refuses_bad_arrays(small_ds: Dataset, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="outcome: dtype must be int8"):
        save_dataset(
            tmp_path / "x.npz",
            z_vis=small_ds.z_vis,
            z_text=small_ds.z_text,
            outcome=small_ds.outcome.astype(np.int32),
            episode_id=small_ds.episode_id,
            suite=small_ds.suite,
            variant=small_ds.variant,
        )
    assert not (tmp_path / "x.npz").exists()


def test_split_is_stratified_disjoint_and_seeded() -> None:
    outcome = np.array([1] * 120 + [0] * 80, dtype=np.int8)
    splits = split_dataset(outcome, seed=5)
    parts = [splits.detector, splits.mlp, splits.validation]
    assert sum(p.size for p in parts) == 200
    assert len(np.unique(np.concatenate(parts))) == 200
    assert [p.size for p in parts] == [100, 50, 50]
    for p in parts:
        assert outcome[p].mean() == pytest.approx(0.6)
    again = split_dataset(outcome, seed=5)
    np.testing.assert_array_equal(again.validation, splits.validation)
    assert not np.array_equal(split_dataset(outcome, seed=6).validation, splits.validation)


def test_mixup_think_samples_lie_between_success_and_failure(small_ds: Dataset) -> None:
    rows = np.arange(60)
    samples = labelled_samples(small_ds, rows, np.random.default_rng(0), think_ratio=0.5)
    n_real = rows.size
    assert samples.labels.shape[0] == n_real + 30
    np.testing.assert_array_equal(
        samples.labels[:n_real],
        np.where(small_ds.outcome[rows] == 1, int(Decision.ACT), int(Decision.ABSTAIN)),
    )
    assert (samples.labels[n_real:] == int(Decision.THINK)).all()
    success = small_ds.z_vis[rows][small_ds.outcome[rows] == 1]
    failure = small_ds.z_vis[rows][small_ds.outcome[rows] == 0]
    lo = np.minimum(success.min(0), failure.min(0)) - 1e-5
    hi = np.maximum(success.max(0), failure.max(0)) + 1e-5
    assert ((samples.z_vis[n_real:] >= lo) & (samples.z_vis[n_real:] <= hi)).all()


# ----------------------------------------------------------------------------- router, metrics


@pytest.mark.parametrize("architecture", ["router", "baseline"])
def test_numpy_forward_matches_torch(architecture: str) -> None:
    torch.manual_seed(0)
    network = build_network(architecture, 5)
    network.train()
    with torch.no_grad():  # populate BatchNorm running statistics
        for _ in range(3):
            network(torch.randn(32, 5) * 3 + 1)
    network.eval()
    u = np.random.default_rng(0).standard_normal((16, 5)).astype(np.float32)
    with torch.no_grad():
        expected = torch.softmax(network(torch.from_numpy(u)), dim=1).numpy()
    np.testing.assert_allclose(forward_numpy(architecture, network_arrays(network), u), expected, atol=1e-5)


def test_metrics_on_a_hand_made_example() -> None:
    labels = [0, 0, 1, 1, 2, 2]
    predictions = [0, 1, 1, 1, 2, 0]
    m = three_class_metrics(labels, predictions)
    # per class P = (1/2, 2/3, 1), R = (1/2, 1, 1/2)
    assert m["precision"] == pytest.approx((0.5 + 2 / 3 + 1) / 3)
    assert m["recall"] == pytest.approx((0.5 + 1 + 0.5) / 3)
    failed = [True, True, True, False, False]
    abstained = [True, True, False, True, False]
    b = binary_metrics(failed, abstained, [0.9, 0.8, 0.3, 0.6, 0.1])
    assert b["tpr"] == pytest.approx(2 / 3) and b["tnr"] == pytest.approx(0.5)
    assert b["balanced_accuracy"] == pytest.approx((2 / 3 + 0.5) / 2)
    assert b["roc_auc"] == pytest.approx(5 / 6)
    assert binary_metrics([True, True], [True, False], [0.5, 0.2])["roc_auc"] is None


# ----------------------------------------------------------------------------- end to end


def test_gmm_fused_beats_mlp_raw_on_three_regimes() -> None:
    ds = make_three_regime_dataset(n=480, seed=0)
    report, _ = component_analysis(ds, seeds=1, configs=("mlp_raw", "gmm_fused"), train_settings=FAST)
    fused = report["configs"]["gmm_fused"]["macro_f1"]["mean"]
    raw = report["configs"]["mlp_raw"]["macro_f1"]["mean"]
    assert fused > raw + 0.05, (fused, raw)
    assert report["configs"]["gmm_fused"]["roc_auc"]["mean"] > 0.7


def test_bundle_round_trip_gives_identical_scores(
    small_ds: Dataset, bundle_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = calibrate(small_ds, "gmm_fused", seed=0, train_settings=FAST)

    def no_pickle(*args: object, **kwargs: object) -> None:
        raise AssertionError("bundle loading must never unpickle")

    monkeypatch.setattr("pickle.load", no_pickle)
    monkeypatch.setattr("pickle.loads", no_pickle)
    loaded = CalibrationBundle.load(bundle_dir, backbone_id="synthetic-smolvla", vision_dim=48, text_dim=40)
    assert loaded.config == "gmm_fused" and loaded.score_vector_names == ("gmm_fused",)
    assert loaded.bundle_id == json.loads((bundle_dir / "manifest.json").read_text())["bundle_id"]
    assert loaded.bundle_id.startswith("gmm_fused-")
    u = loaded.detector_scores(small_ds.z_vis, small_ds.z_text)
    assert u.shape == (len(small_ds), len(DETECTOR_NAMES)) and u.dtype == np.float32
    np.testing.assert_array_equal(u, original.detector_scores(small_ds.z_vis, small_ds.z_text))
    np.testing.assert_array_equal(loaded.score_vector(small_ds.z_vis, small_ds.z_text), u[:, 2:3])
    probabilities = loaded.classify(u[:, 2:3])
    assert probabilities.shape == (len(small_ds), 3)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(probabilities, original.classify(u[:, 2:3]))
    manifest = loaded.manifest
    for key in (
        "library_versions",
        "dataset",
        "validation_episode_ids",
        "metrics",
        "detector_settings",
        "files",
    ):
        assert key in manifest
    assert manifest["dataset"]["sha256"] == small_ds.content_hash()
    assert manifest["metrics"]["three_class"].keys() == {"precision", "recall", "macro_f1"}
    # Save the loaded bundle again: same files, same id.
    again = loaded.save(bundle_dir.parent / "again")
    assert CalibrationBundle.load(again).bundle_id == loaded.bundle_id


def test_detector_scores_match_the_estimators_in_float64(small_ds: Dataset, bundle_dir: Path) -> None:
    bundle = CalibrationBundle.load(bundle_dir)
    bank = bundle.detectors
    vis, text = small_ds.z_vis.astype(np.float64), small_ds.z_text.astype(np.float64)
    fused = np.concatenate(
        [
            vis / np.linalg.norm(vis, axis=1, keepdims=True),
            text / np.linalg.norm(text, axis=1, keepdims=True),
        ],
        axis=1,
    )
    # The unimodal projectors see L2-normalised rows under the "l2" normalisation, raw rows under "standardise".
    unit = bank.normalisation == "l2"
    vision_pca = bank.projectors["gmm_vision"].transform(fused[:, : vis.shape[1]] if unit else vis)
    text_in = fused[:, vis.shape[1] :] if unit else text
    expected = np.stack(
        [
            bank.mixtures["gmm_vision"].gmm_score(vision_pca),
            bank.mixtures["gmm_text"].gmm_score(bank.projectors["gmm_text"].transform(text_in)),
            bank.mixtures["gmm_fused"].gmm_score(bank.projectors["gmm_fused"].transform(fused)),
            np.sqrt(
                ((vision_pca[:, None, :] - bank.knn.reference_[None].astype(np.float64)) ** 2).sum(-1)
            ).min(axis=1),
        ],
        axis=1,
    )
    checked = bundle.detector_scores(small_ds.z_vis, small_ds.z_text)
    np.testing.assert_allclose(checked, expected, rtol=1e-4, atol=1e-3)
    # The checked path hands its squared norms to the fused projection; the unchecked path computes its own.
    np.testing.assert_array_equal(
        bundle.detector_scores(small_ds.z_vis, small_ds.z_text, check_finite=False), checked
    )


def test_one_sample_scores_match_batch(small_ds: Dataset, bundle_dir: Path) -> None:
    bundle = CalibrationBundle.load(bundle_dir)
    batch = bundle.detector_scores(small_ds.z_vis[:8], small_ds.z_text[:8])
    one = bundle.detector_scores(small_ds.z_vis[3], small_ds.z_text[3])
    np.testing.assert_allclose(one[0], batch[3], rtol=1e-5)


def test_bundle_input_errors_name_the_argument(bundle_dir: Path) -> None:
    bundle = CalibrationBundle.load(bundle_dir)
    good_vis, good_text = np.zeros((2, 48), np.float32), np.zeros((2, 40), np.float32)
    with pytest.raises(ValueError, match=r"z_vis: expected shape \(B, 48\)"):
        bundle.detector_scores(np.zeros((2, 47)), good_text)
    with pytest.raises(ValueError, match="z_text: contains NaN"):
        bundle.detector_scores(good_vis, np.full((2, 40), np.nan))
    with pytest.raises(ValueError, match="z_text: has 3 rows but z_vis has 2"):
        bundle.score_vector(good_vis, np.zeros((3, 40)))
    with pytest.raises(ValueError, match=r"u: expected shape \(B, 1\)"):
        bundle.classify(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="z_text_think: contains NaN"):
        resolve_think(bundle, good_vis[0], np.full(40, np.nan))
    with pytest.raises(ValueError, match="one episode"):
        resolve_think(bundle, good_vis, good_text)


def test_resolve_think_acts_only_on_act(small_ds: Dataset, bundle_dir: Path) -> None:
    bundle = CalibrationBundle.load(bundle_dir)
    rows = np.flatnonzero(small_ds.has_think)[:20]
    decisions = set()
    for row in rows:
        result = resolve_think(bundle, small_ds.z_vis[row], small_ds.z_text_think[row])
        expected_u = bundle.detector_scores(small_ds.z_vis[row], small_ds.z_text_think[row])[0, 2:3]
        np.testing.assert_allclose(result.score_vector, expected_u)
        top = int(np.argmax(result.probabilities))
        assert result.decision == (Decision.ACT if top == Decision.ACT else Decision.ABSTAIN)
        decisions.add(result.decision)
    assert decisions <= {Decision.ACT, Decision.ABSTAIN}
    # An in-distribution success re-prompted with its own instruction acts; a far-OOD failure abstains.
    act_row = int(np.flatnonzero((small_ds.variant == "base") & (small_ds.outcome == 1))[0])
    ood_row = int(np.flatnonzero(small_ds.variant == "task")[0])
    assert resolve_think(bundle, small_ds.z_vis[act_row], small_ds.z_text[act_row]).decision == Decision.ACT
    assert (
        resolve_think(bundle, small_ds.z_vis[ood_row], small_ds.z_text[ood_row]).decision == Decision.ABSTAIN
    )


def test_vision_only_config_checks_think_with_the_fused_gmm(small_ds: Dataset, tmp_path: Path) -> None:
    bundle = calibrate(small_ds, "gmm_vision", seed=0, train_settings=FAST, evaluate=False)
    assert bundle.score_vector_names == ("gmm_vision",)
    assert bundle.think_score_vector_names == ("gmm_fused",)
    loaded = CalibrationBundle.load(bundle.save(tmp_path / "vision"))
    u = loaded.think_score_vector(small_ds.z_vis[:5], small_ds.z_text[:5])
    np.testing.assert_allclose(u[:, 0], loaded.detector_scores(small_ds.z_vis[:5], small_ds.z_text[:5])[:, 2])
    np.testing.assert_array_equal(loaded.classify_think(u), bundle.classify_think(u))


@pytest.mark.parametrize(
    "config", [c for c in CONFIGS if c not in ("gmm_fused", "gmm_vision")] + ["u:knn_vision+gmm_text"]
)
def test_every_config_round_trips(small_ds: Dataset, tmp_path: Path, config: str) -> None:
    bundle = calibrate(
        small_ds, config, seed=1, train_settings=TrainSettings(max_epochs=5, patience=2), evaluate=False
    )
    loaded = CalibrationBundle.load(bundle.save(tmp_path / config))
    u = loaded.score_vector(small_ds.z_vis[:10], small_ds.z_text[:10])
    assert u.shape[1] == len(loaded.score_vector_names)
    np.testing.assert_array_equal(u, bundle.score_vector(small_ds.z_vis[:10], small_ds.z_text[:10]))
    np.testing.assert_array_equal(loaded.classify(u), bundle.classify(u))


def test_any_subset_of_u_can_be_chosen(small_ds: Dataset, tmp_path: Path) -> None:
    bundle = calibrate(small_ds, "u:knn_vision+gmm_vision", seed=0, train_settings=FAST, evaluate=False)
    assert bundle.config == "u:gmm_vision+knn_vision"
    assert bundle.score_vector_names == ("gmm_vision", "knn_vision")
    assert bundle.think_score_vector_names == ("gmm_fused",)  # vision-only: post-Think check on the fused GMM
    loaded = CalibrationBundle.load(bundle.save(tmp_path / "custom"))
    u = loaded.score_vector(small_ds.z_vis[:4], small_ds.z_text[:4])
    np.testing.assert_array_equal(
        u, loaded.detector_scores(small_ds.z_vis[:4], small_ds.z_text[:4])[:, [0, 3]]
    )
    for bad in ("u:", "u:gmm_magic", "u:gmm_text+gmm_text", "gmm_everything"):
        with pytest.raises(ValueError, match="config"):
            calibrate(small_ds, bad, seed=0, evaluate=False)


# ----------------------------------------------------------------------------- bad bundles


def _copy_bundle(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _rewrite_tensors(bundle: Path, file: str, edit) -> None:  # type: ignore[no-untyped-def]
    import hashlib

    tensors = load_file(str(bundle / file))
    edit(tensors)
    save_file(tensors, str(bundle / file))
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"][file]["sha256"] = hashlib.sha256((bundle / file).read_bytes()).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest))


def _edit_manifest(bundle: Path, **changes: object) -> None:
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest.update(changes)
    (bundle / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("not a directory", "not a directory"),
        ("no manifest", "manifest.json is missing"),
        ("bad json", "not valid JSON"),
        ("format version", "format"),
        ("missing key", "lacks the key 'backbone_id'"),
        ("unknown config", "manifest config: unknown .gmm_magic."),
        ("tampered detectors", "detectors.safetensors sha256"),
        ("missing router file", "router.safetensors is missing"),
        ("truncated detectors", "not a readable safetensors"),
        ("gmm shape", "gmm_fused.means"),
        ("missing tensor", "lacks the tensor 'knn_vision.reference'"),
        ("router shape", "router.1.weight"),
        ("non-finite tensor", "NaN or Inf"),
    ],
)
def test_bad_bundle_is_refused_with_a_clear_message(
    bundle_dir: Path, tmp_path: Path, case: str, message: str
) -> None:
    bundle = _copy_bundle(bundle_dir, tmp_path / "b")
    target: Path = bundle
    if case == "not a directory":
        target = bundle / "manifest.json"
    elif case == "no manifest":
        (bundle / "manifest.json").unlink()
    elif case == "bad json":
        (bundle / "manifest.json").write_text("{")
    elif case == "format version":
        _edit_manifest(bundle, format_version=99)
    elif case == "missing key":
        manifest = json.loads((bundle / "manifest.json").read_text())
        del manifest["backbone_id"]
        (bundle / "manifest.json").write_text(json.dumps(manifest))
    elif case == "unknown config":
        _edit_manifest(bundle, config="gmm_magic")
    elif case == "tampered detectors":
        data = bytearray((bundle / "detectors.safetensors").read_bytes())
        data[-1] ^= 0xFF
        (bundle / "detectors.safetensors").write_bytes(bytes(data))
    elif case == "missing router file":
        (bundle / "router.safetensors").unlink()
    elif case == "truncated detectors":
        import hashlib

        (bundle / "detectors.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}garbage")
        manifest = json.loads((bundle / "manifest.json").read_text())
        manifest["files"]["detectors.safetensors"]["sha256"] = hashlib.sha256(
            (bundle / "detectors.safetensors").read_bytes()
        ).hexdigest()
        (bundle / "manifest.json").write_text(json.dumps(manifest))
    elif case == "gmm shape":
        _rewrite_tensors(
            bundle,
            "detectors.safetensors",
            lambda t: t.update({"gmm_fused.means": t["gmm_fused.means"][:, :-1].copy()}),
        )
    elif case == "missing tensor":
        _rewrite_tensors(bundle, "detectors.safetensors", lambda t: t.pop("knn_vision.reference"))
    elif case == "router shape":
        _rewrite_tensors(
            bundle,
            "router.safetensors",
            lambda t: t.update({"router.1.weight": t["router.1.weight"][:-1].copy()}),
        )
    elif case == "non-finite tensor":

        def poison(t: dict[str, np.ndarray]) -> None:
            t["gmm_vision.weights"] = t["gmm_vision.weights"].copy()
            t["gmm_vision.weights"][0] = np.nan

        _rewrite_tensors(bundle, "detectors.safetensors", poison)
    with pytest.raises(BundleError, match=message):
        CalibrationBundle.load(target)


@pytest.mark.parametrize(
    ("expect", "message"),
    [
        (
            {"backbone_id": "pi0-libero"},
            "backbone_id 'synthetic-smolvla' does not match the expected 'pi0-libero'",
        ),
        ({"vision_dim": 768}, "vision_dim 48 does not match the expected 768"),
        ({"text_dim": 960}, "text_dim 40 does not match the expected 960"),
    ],
)
def test_bundle_for_another_backbone_is_refused(
    bundle_dir: Path, expect: dict[str, object], message: str
) -> None:
    with pytest.raises(BundleError, match=message):
        CalibrationBundle.load(bundle_dir, **expect)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- CLI


def _att(*argv: str) -> int:
    from tools.cli import main

    return main(list(argv))


def test_cli_calibrate_and_evaluate(
    small_ds: Dataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _save(small_ds, tmp_path / "d.npz")
    assert (
        _att(
            "calibrate",
            "--dataset",
            str(data),
            "--out",
            str(tmp_path / "bundle"),
            "--config",
            "gmm_fused",
            "--seed",
            "0",
        )
        == 0
    )
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert manifest["dataset"]["path"] == str(data)
    assert (
        _att(
            "evaluate",
            "--bundle",
            str(tmp_path / "bundle"),
            "--dataset",
            str(data),
            "--report",
            str(tmp_path / "r"),
        )
        == 0
    )
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["three_class"].keys() == {"precision", "recall", "macro_f1"}
    assert report["binary"].keys() == {"balanced_accuracy", "tpr", "tnr", "roc_auc"}
    # On its own dataset: the validation episodes only, reproducing the calibration metrics.
    assert report["counts"]["rows"] == len(manifest["validation_episode_ids"]) == 60
    assert report["three_class"] == pytest.approx(manifest["metrics"]["three_class"])
    # On another dataset: every row.
    other = make_three_regime_dataset(n=90, seed=11)
    other_path = _save(other, tmp_path / "other.npz")
    assert (
        _att(
            "evaluate",
            "--bundle",
            str(tmp_path / "bundle"),
            "--dataset",
            str(other_path),
            "--report",
            str(tmp_path / "r2"),
        )
        == 0
    )
    assert json.loads((tmp_path / "r2" / "report.json").read_text())["counts"]["rows"] == 90
    capsys.readouterr()


def test_cli_errors_exit_2_with_the_reason(
    small_ds: Dataset, bundle_dir: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    other = make_three_regime_dataset(n=60, seed=1, backbone_id="pi0-libero")
    path = _save(other, tmp_path / "pi0.npz")
    assert (
        _att("evaluate", "--bundle", str(bundle_dir), "--dataset", str(path), "--report", str(tmp_path / "r"))
        == 2
    )
    assert "backbone_id 'synthetic-smolvla' does not match the expected 'pi0-libero'" in caplog.text
    bad = tmp_path / "bad.npz"
    np.savez(bad, **_corrupt(_dataset_arrays(small_ds), "z_vis NaN"))
    assert _att("calibrate", "--dataset", str(bad), "--out", str(tmp_path / "b")) == 2
    assert "z_vis: contains NaN or Inf" in caplog.text
    with pytest.raises(SystemExit):
        _att("ablate", "--dataset", str(bad), "--report", str(tmp_path / "a"), "--fractions", "0,2")


@pytest.mark.slow
def test_cli_ablate_writes_tables_and_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _save(make_three_regime_dataset(n=96, seed=2), tmp_path / "d.npz")
    report = tmp_path / "ablation"
    assert (
        _att(
            "ablate",
            "--dataset",
            str(data),
            "--report",
            str(report),
            "--seeds",
            "2",
            "--fractions",
            "0.1,0.5",
        )
        == 0
    )
    table = json.loads((report / "component_analysis.json").read_text())
    assert set(table["configs"]) == set(CONFIGS)
    for config in CONFIGS:
        for metric in ("precision", "recall", "macro_f1"):
            stats = table["configs"][config][metric]
            assert 0.0 <= stats["mean"] <= 1.0 and stats["std"] >= 0.0 and stats["n"] == 2
    assert "MLP + GMM (fused)" in (report / "component_analysis.md").read_text()
    scaling = json.loads((report / "data_scaling.json").read_text())
    assert scaling["fractions"] == [0.1, 0.5]
    # 10% of 96 rows is below the floor of 16 training rows; 50% is 48 (class-wise rounding may move one row).
    assert abs(scaling["train_rows"]["0.1"] - 16) <= 1 and abs(scaling["train_rows"]["0.5"] - 48) <= 1
    assert scaling["configs"]["gmm_fused"]["0.5"]["n"] == 2
    for png in ("data_scaling.png", "fused_scores_kde.png"):
        assert (report / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()


def test_embedding_check_finds_every_non_finite_entry_and_passes_huge_finite_ones() -> None:
    from detector.bundle import embedding_rows, finite_squared_norms

    rows = np.ones((4, 6), dtype=np.float32)
    for bad in (np.nan, np.inf, -np.inf):
        broken = rows.copy()
        broken[2, 5] = bad
        with pytest.raises(ValueError, match="z_vis: contains NaN or Inf"):
            finite_squared_norms("z_vis", embedding_rows("z_vis", broken, 6))
        assert embedding_rows("z_vis", broken, 6).shape == (4, 6)  # the shape check alone lets it through
    huge = rows * np.float32(1e30)  # squared norms overflow, the entries are finite
    np.testing.assert_array_equal(embedding_rows("z_vis", huge, 6), huge)
    finite_squared_norms("z_vis", huge)  # no error
