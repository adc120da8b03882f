"""The paper's choices exposed (K auto, D', rho, the normalisation before PCA, the explained-variance check) and
the split-conformal decision rule: its coverage, its bundle round trip, and the router serving it."""

from __future__ import annotations

import json
import logging
import uuid
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch

from att_wire.observation import observation_dict_to_proto
from att_wire.pb import router_pb2, router_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto, to_proto
from detector import BundleError, CalibrationBundle, Dataset, save_dataset, split_dataset
from detector.calibrate import (
    DecisionSettings,
    DetectorSettings,
    calibrate,
    choose_gmm_components,
)
from detector.conformal import ConformalRule, conformal_quantile, fit_conformal, minimum_rows
from detector.decision import choose_decision_rule, with_decision_rule
from detector.router import TrainSettings
from services.common.server import ServerConfig
from services.router.core import RouterSettings
from services.router.server import RouterServiceConfig, build_router_server
from testing.synthetic import SyntheticBackbone, start_synthetic_embedding, synthetic_dataset

torch.set_num_threads(1)
FAST_TRAIN = TrainSettings(max_epochs=60, patience=10)
ACT, THINK, ABSTAIN = tensor_pb2.DECISION_ACT, tensor_pb2.DECISION_THINK, tensor_pb2.DECISION_ABSTAIN


def _dataset(z_vis: np.ndarray, z_text: np.ndarray, outcome: np.ndarray, backbone_id: str = "toy") -> Dataset:
    n = len(outcome)
    return Dataset(
        z_vis=z_vis.astype(np.float32),
        z_text=z_text.astype(np.float32),
        outcome=outcome.astype(np.int8),
        episode_id=np.array([f"e{i:04d}" for i in range(n)]),
        suite=np.array(["toy"] * n),
        variant=np.array(["base"] * n),
        meta={"backbone_id": backbone_id},
    )


def _three_clusters(seed: int = 0, per_cluster: int = 40, failures: int = 60) -> Dataset:
    """Successes in three tight clusters, A and B close together, C far off; two kinds of failures.

    K = 1 (mean between the three, wide spread) puts A, B and C at one Mahalanobis radius: failures placed at
    that radius beside the clusters look like successes. K = 2 merges A and B into one long component: failures
    just off the middle of A-B, one short-axis sigma out, sit at the radius of A's and B's own rows. With
    K = 3 both kinds are many sigma off every cluster.
    """
    rng = np.random.default_rng(seed)
    centres = np.array([[-3.0, 0.0], [3.0, 0.0], [0.0, 14.0]])
    success = np.repeat(centres, per_cluster, axis=0) + 0.4 * rng.standard_normal((3 * per_cluster, 2))
    mean, spread = success.mean(axis=0), success.std(axis=0)
    off_k1 = mean + np.array([[-1.0, 0.0], [1.0, 0.0]]) * np.sqrt(2.0) * spread  # the clusters' K=1 radius
    off_k2 = np.array([[0.0, -0.45], [0.0, 0.45]])  # one short-axis sigma off the merged A-B component
    places = np.concatenate([off_k1, off_k2])
    failure = places[np.arange(failures) % len(places)] + 0.15 * rng.standard_normal((failures, 2))
    latent = np.concatenate([success, failure])
    outcome = np.r_[np.ones(3 * per_cluster), np.zeros(failures)]
    dims = 8
    # Vision and text see the same latent (task clusters are joint), through different bases, off the origin.
    views = []
    for _ in range(2):
        basis = np.linalg.qr(rng.standard_normal((dims, 2)))[0].T
        views.append(latent @ basis + 0.05 * rng.standard_normal((len(latent), dims)) + 10.0)
    return _dataset(views[0], views[1], outcome)


def test_gmm_components_auto_picks_the_true_k() -> None:
    data = _three_clusters()
    settings = DetectorSettings(pca_dim=4, n_init=1, n_components="auto")
    bundle = calibrate(
        data, "gmm_fused", 0, detector_settings=settings, train_settings=FAST_TRAIN, evaluate=False
    )
    chosen = bundle.manifest["gmm_components"]
    assert chosen["requested"] == "auto" and chosen["chosen"] == 3
    f1 = {int(k): v for k, v in chosen["validation_macro_f1"].items()}
    assert sorted(f1) == [1, 2, 3, 4, 5]
    assert max(f1[1], f1[2]) < f1[3] - 0.05, f1  # too few components miss one kind of failure each
    assert bundle.manifest["detector_settings"]["n_components"] == 3
    assert all(k == 3 for k in chosen["fitted"].values())
    with pytest.raises(ValueError, match="feeds it no GMM score"):
        choose_gmm_components(data, "knn_vision", 0, split_dataset(data.outcome, 0), settings, FAST_TRAIN)


def _att(*argv: str) -> int:
    from tools.cli import main

    return main(list(argv))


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
    )


def test_flags_reach_the_manifest_and_the_variance_warning_fires(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    rng = np.random.default_rng(3)
    n = 80
    # Isotropic 24-dim noise: two principal components keep about 2/24 of the variance.
    data = _dataset(
        rng.standard_normal((n, 24)), rng.standard_normal((n, 24)), (np.arange(n) % 2 == 0).astype(np.int8)
    )
    path = _save(data, tmp_path / "d.npz")
    flags = [
        "--pca-dim",
        "2",
        "--gmm-components",
        "2",
        "--shrinkage",
        "0.05",
        "--normalisation",
        "standardise",
    ]
    with caplog.at_level(logging.WARNING, logger="detector.calibrate"):
        assert _att("calibrate", "--dataset", str(path), "--out", str(tmp_path / "b"), *flags) == 0
    out = capsys.readouterr()
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert manifest["detector_settings"] == {
        "pca_dim": 2,
        "n_components": 2,
        "n_init": 5,
        "shrinkage": 0.05,
        "normalisation": "standardise",
    }
    assert manifest["normalisation"] == "standardise" and manifest["pca_dims"]["gmm_fused"] == 2
    variance = manifest["pca_explained_variance"]
    assert set(variance) == {"gmm_vision", "gmm_text", "gmm_fused"} and all(
        0 < v < 0.5 for v in variance.values()
    )
    assert len(manifest["warnings"]) == 3 and "below 95%" in manifest["warnings"][0]
    assert "att calibrate: warning: PCA of gmm_vision keeps" in out.err
    assert json.loads(out.out)["warnings"] == manifest["warnings"]
    assert any(r.levelno == logging.WARNING and "PCA of gmm_text" in r.getMessage() for r in caplog.records)
    # With D' spanning the data, no warning.
    assert _att("calibrate", "--dataset", str(path), "--out", str(tmp_path / "c"), "--pca-dim", "64") == 0
    assert json.loads((tmp_path / "c" / "manifest.json").read_text())["warnings"] == []
    assert "warning" not in capsys.readouterr().err
    for bad in (["--gmm-components", "0"], ["--gmm-components", "many"], ["--normalisation", "zscore"]):
        with pytest.raises(SystemExit):
            _att("calibrate", "--dataset", str(path), "--out", str(tmp_path / "x"), *bad)
    assert _att("calibrate", "--dataset", str(path), "--out", str(tmp_path / "x"), "--shrinkage", "2") == 2


@pytest.mark.parametrize("normalisation", ["l2", "standardise"])
def test_both_normalisations_round_trip_in_a_bundle(normalisation: str, tmp_path: Path) -> None:
    data = _three_clusters(seed=1, per_cluster=30, failures=30)
    # Rows of very different norms: L2 normalisation then changes what the unimodal GMMs see.
    scale = np.linspace(0.5, 3.0, len(data.outcome), dtype=np.float32)[:, None]
    data = _dataset(data.z_vis * scale, data.z_text * scale, data.outcome)
    settings = DetectorSettings(pca_dim=4, n_init=1, normalisation=normalisation)
    bundle = calibrate(data, "gmm_all_knn", 0, detector_settings=settings, train_settings=FAST_TRAIN)
    bundle.save(tmp_path / "b")
    loaded = CalibrationBundle.load(tmp_path / "b")
    assert loaded.detectors.normalisation == normalisation == loaded.manifest["normalisation"]
    np.testing.assert_array_equal(
        loaded.detector_scores(data.z_vis, data.z_text), bundle.detector_scores(data.z_vis, data.z_text)
    )
    # The float64 reference: what the unimodal projectors were fitted on.
    vis = data.z_vis.astype(np.float64)
    if normalisation == "l2":
        vis = vis / np.linalg.norm(vis, axis=1, keepdims=True)
    expected = loaded.detectors.mixtures["gmm_vision"].gmm_score(
        loaded.detectors.projectors["gmm_vision"].transform(vis)
    )
    np.testing.assert_allclose(
        loaded.detector_scores(data.z_vis, data.z_text)[:, 0], expected, rtol=1e-4, atol=1e-3
    )
    # A bundle from before the field is read as standardised; an unknown value is refused, naming the field.
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    del manifest["normalisation"]
    (tmp_path / "b" / "manifest.json").write_text(json.dumps(manifest))
    assert CalibrationBundle.load(tmp_path / "b").detectors.normalisation == "standardise"
    manifest["normalisation"] = "zscore"
    (tmp_path / "b" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="normalisation must be one of"):
        CalibrationBundle.load(tmp_path / "b")


def test_conformal_quantile_has_the_finite_sample_correction() -> None:
    scores = np.arange(1.0, 10.0)  # n = 9
    assert conformal_quantile(scores, 0.1) == 9.0  # k = ceil(10 * 0.9) = 9
    assert conformal_quantile(scores, 0.2) == 8.0  # k = ceil(10 * 0.8) = 8
    assert conformal_quantile(scores[:8], 0.1) is None  # k = 9 > n = 8: no finite threshold
    assert [minimum_rows(a) for a in (0.1, 0.2, 0.5)] == [9, 4, 1]
    with pytest.raises(ValueError, match=r"needs at least 9 held-out successful episodes, have 8"):
        fit_conformal(scores[:8], 0.1)
    rule = fit_conformal(np.arange(1.0, 20.0), 0.2)  # n = 19: abstain level 0.1 -> k = 18
    assert (rule.act_threshold, rule.abstain_threshold) == (16.0, 18.0)
    np.testing.assert_array_equal(rule.decide([16.0, 16.5, 18.0, 18.5, np.nan]), [0, 1, 1, 2, 2])
    # Too few rows for the abstain level: no upper edge, every non-Act score thinks.
    loose = fit_conformal(np.arange(1.0, 10.0), 0.2, abstain_alpha=0.05)
    assert loose.abstain_threshold is None and loose.decide([100.0]).tolist() == [1]
    assert ConformalRule.from_manifest(json.loads(json.dumps(rule.to_manifest()))) == rule
    for bad, field in (
        ({**rule.to_manifest(), "alpha": "x"}, "alpha"),
        ({**rule.to_manifest(), "abstain_threshold": 1.0}, "abstain_threshold"),
    ):
        with pytest.raises(ValueError, match=field):
            ConformalRule.from_manifest(bad)


def test_conformal_false_abstain_rate_stays_within_alpha_over_many_seeds() -> None:
    """Split conformal: for fresh successes of the calibration distribution, P(not Act) <= alpha, and it is at
    least alpha - 1 / (n + 1) (continuous scores); P(Abstain) <= abstain_alpha likewise."""
    alpha, n, fresh, seeds = 0.1, 39, 400, 500
    rng = np.random.default_rng(7)
    non_act, abstain = [], []
    for _ in range(seeds):
        rule = fit_conformal(rng.gamma(3.0, 2.0, size=n), alpha)
        decisions = rule.decide(rng.gamma(3.0, 2.0, size=fresh))
        non_act.append(np.mean(decisions != 0))
        abstain.append(np.mean(decisions == 2))
    # Over seeds the mean rate is the exact marginal rate up to sampling error; the per-seed rate varies with
    # the calibration draw (Beta-distributed coverage), so the bound is on the mean.
    error = 3 * np.std(non_act) / np.sqrt(seeds)
    assert alpha - 1 / (n + 1) - error <= np.mean(non_act) <= alpha + error, np.mean(non_act)
    assert np.mean(abstain) <= alpha / 2 + 3 * np.std(abstain) / np.sqrt(seeds)


def _regimes(n: int, seed: int) -> Dataset:
    from detector_synthetic import make_three_regime_dataset

    return make_three_regime_dataset(n=n, seed=seed, vision_dim=16, text_dim=12)


def test_conformal_bundle_calibrates_on_held_out_successes_and_covers_fresh_ones(tmp_path: Path) -> None:
    data = _regimes(240, seed=0)
    settings = DetectorSettings(pca_dim=6, n_init=1)
    bundle = calibrate(
        data,
        "gmm_fused",
        0,
        detector_settings=settings,
        train_settings=FAST_TRAIN,
        decision_settings=DecisionSettings(rule="conformal", alpha=0.2),
    )
    rule = bundle.conformal
    assert bundle.decision_rule == "conformal" and rule is not None and rule.abstain_alpha == 0.1
    # The thresholds are order statistics of the MLP split's successes, which the GMMs never saw.
    splits = split_dataset(data.outcome, 0)
    held = splits.mlp[data.outcome[splits.mlp] == 1]
    scores = np.sort(bundle.detectors.scores(data.z_vis[held], data.z_text[held], ("gmm_fused",))[:, 0])
    assert rule.calibration_rows == held.size
    assert rule.act_threshold == pytest.approx(scores[int(np.ceil((held.size + 1) * 0.8)) - 1])
    # Fresh successes of the same distribution (the generator's centres come from the seed; the rows after the
    # first 240 are new draws): the non-Act rate is alpha up to the calibration draw's spread.
    fresh = _regimes(3000, seed=0)
    rows = np.flatnonzero(fresh.outcome == 1)[200:]
    u = bundle.score_vector(fresh.z_vis[rows], fresh.z_text[rows])
    rate = np.mean(bundle.decide(u, bundle.classify(u)) != 0)
    spread = 3 * np.sqrt(0.2 * 0.8 / (held.size + 2))
    assert rate <= 0.2 + spread, rate
    # Saved and loaded, the rule is a property of the bundle (and of its id).
    bundle.save(tmp_path / "b")
    loaded = CalibrationBundle.load(tmp_path / "b")
    assert loaded.conformal == rule and loaded.available_rules == ("mlp", "conformal")
    np.testing.assert_array_equal(loaded.decide(u, loaded.classify(u)), bundle.decide(u, bundle.classify(u)))
    mlp = calibrate(
        data,
        "gmm_fused",
        0,
        detector_settings=settings,
        train_settings=FAST_TRAIN,
        decision_settings=DecisionSettings(rule="mlp", alpha=0.2),
        evaluate=False,
    ).save(tmp_path / "m")
    assert CalibrationBundle.load(mlp).bundle_id != loaded.bundle_id
    assert CalibrationBundle.load(mlp).conformal == rule  # thresholds are recorded for comparison either way
    switched = with_decision_rule(CalibrationBundle.load(mlp), "conformal").save(tmp_path / "s")
    assert (
        CalibrationBundle.load(switched).bundle_id == loaded.bundle_id
    )  # same files, same rule: same bundle
    # att evaluate lays both rules side by side (on a file other than the bundle's own data: every row).
    report = tmp_path / "r"
    path = _save(data, tmp_path / "d.npz")
    assert (
        _att("evaluate", "--bundle", str(tmp_path / "b"), "--dataset", str(path), "--report", str(report))
        == 0
    )
    rules = json.loads((report / "report.json").read_text())["rules"]
    assert set(rules) == {"mlp", "conformal"} and "alpha=0.2" in rules["conformal"]["description"]
    for result in rules.values():
        assert result["binary"].keys() == {"balanced_accuracy", "tpr", "tnr", "roc_auc"}
        assert result["counts"]["rows"] == len(data)
    # The demo's chooser says which rule the validation rows prefer, and why.
    choice = choose_decision_rule(loaded, data, splits.validation)
    assert choice.rule in ("mlp", "conformal") and choice.rule in choice.reason
    assert set(choice.metrics) == {"mlp", "conformal"}
    assert (
        "balanced accuracy" in choice.reason and f"{splits.validation.size} validation rows" in choice.reason
    )
    # Asked for with too few successes, or on a configuration without the fused score: a clear refusal.
    with pytest.raises(ValueError, match="needs at least 49"):
        calibrate(
            data,
            "gmm_fused",
            0,
            detector_settings=settings,
            train_settings=FAST_TRAIN,
            decision_settings=DecisionSettings(rule="conformal", alpha=0.02),
            evaluate=False,
        )
    with pytest.raises(ValueError, match="does not score gmm_fused"):
        calibrate(
            data,
            "gmm_vision",
            0,
            detector_settings=settings,
            train_settings=FAST_TRAIN,
            decision_settings=DecisionSettings(rule="conformal", alpha=0.2),
            evaluate=False,
        )


def test_decision_auto_serves_the_rule_the_validation_split_prefers(tmp_path: Path) -> None:
    data = _regimes(240, seed=1)
    settings = DetectorSettings(pca_dim=6, n_init=1)
    auto = calibrate(
        data,
        "gmm_fused",
        0,
        detector_settings=settings,
        train_settings=FAST_TRAIN,
        decision_settings=DecisionSettings(rule="auto", alpha=0.2),
    )
    splits = split_dataset(data.outcome, 0)
    # The same choice as the chooser makes on the MLP-rule bundle of the same fit, recorded with its reason.
    mlp = calibrate(
        data,
        "gmm_fused",
        0,
        detector_settings=settings,
        train_settings=FAST_TRAIN,
        decision_settings=DecisionSettings(rule="mlp", alpha=0.2),
    )
    expected = choose_decision_rule(mlp, data, splits.validation)
    assert auto.decision_rule == expected.rule
    chosen = auto.manifest["decision"]["chosen"]
    assert chosen["reason"] == expected.reason and "optimistic" in chosen["by"]
    # Its validation metrics are the chosen rule's, and it round-trips as that rule.
    assert auto.manifest["metrics"]["rule"] == expected.rule
    loaded = CalibrationBundle.load(auto.save(tmp_path / "auto"))
    assert loaded.decision_rule == expected.rule and loaded.manifest["decision"]["chosen"] == chosen
    # A baseline has no router to choose for; auto K is refused for it, by name.
    with pytest.raises(ValueError, match="baseline 'safe_mlp' has no router"):
        calibrate(data, "safe_mlp", 0, detector_settings=DetectorSettings(n_components="auto"))


def _decision_cases(
    bundle: CalibrationBundle, backbone: SyntheticBackbone
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """One (z_vis, z_text) per conformal decision, on lines from the success cluster out to the failures."""
    rng = np.random.default_rng(0)
    found: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(20):
        a_v, a_t = rng.normal(size=backbone.vision_dim), rng.normal(size=backbone.text_dim)
        lam = np.linspace(0.0, 1.5, 151)[:, None]
        z_vis = (a_v + lam * 3.0).astype(np.float32)
        z_text = (a_t + lam * 3.0).astype(np.float32)
        u = bundle.score_vector(z_vis, z_text)
        for d, i in ((int(d), i) for i, d in enumerate(bundle.decide(u, bundle.classify(u)))):
            found.setdefault(d, (z_vis[i], z_text[i]))
        if len(found) == 3:
            break
    return found


def test_router_serves_a_conformal_bundle(tmp_path: Path) -> None:
    backbone = SyntheticBackbone()
    from detector import load_dataset

    data = load_dataset(synthetic_dataset(tmp_path / "d.npz", backbone, n=200))
    bundle = calibrate(
        data,
        "gmm_fused",
        0,
        detector_settings=DetectorSettings(pca_dim=8, n_init=1),
        train_settings=FAST_TRAIN,
        decision_settings=DecisionSettings(rule="conformal", alpha=0.2, abstain_alpha=0.04),
        evaluate=False,
    )
    path = bundle.save(tmp_path / "bundle")
    rule = bundle.conformal
    assert rule is not None and rule.abstain_threshold is not None
    cases = _decision_cases(bundle, backbone)
    assert sorted(cases) == [0, 1, 2], "the conformal bundle must make all three decisions"
    think_vis = cases[1][0]
    texts: dict[int, np.ndarray] = {}
    for lam in np.linspace(0.0, 2.0, 81):  # a post-Think text the rule accepts, and one it refuses
        z_text = (cases[0][1] + lam * 3.0).astype(np.float32)
        u = bundle.think_score_vector(think_vis, z_text)
        texts.setdefault(0 if bundle.decide_think(u, bundle.classify_think(u))[0] == 0 else 2, z_text)
    assert sorted(texts) == [0, 2]
    backbone.thoughts["think and act"] = ("think and act. Objects: a. Target: a. Plan: 1. act.", texts[0])
    backbone.thoughts["think and abstain"] = (
        "think and abstain. Objects: b. Target: b. Plan: 1. stop.",
        texts[2],
    )
    embedding = start_synthetic_embedding(backbone)
    router = build_router_server(
        RouterServiceConfig(
            bundle=str(path),
            score_in_process=True,
            scoring_target="",
            embedding_target=embedding.target,
            settings=RouterSettings(think_timeout_s=5.0),
            server=ServerConfig(),
        )
    )
    channel = grpc.insecure_channel(f"127.0.0.1:{router.port}")
    try:
        stub = router_pb2_grpc.RouterStub(channel)

        def route(case: int, instruction: str) -> router_pb2.RouteResponse:
            z_vis, z_text = cases[case]
            request = router_pb2.RouteRequest(
                episode_id=uuid.uuid4().hex,
                observation=observation_dict_to_proto(backbone.observation(instruction)),
                z_vis=to_proto(np.asarray(z_vis).reshape(1, -1)),
                z_text=to_proto(np.asarray(z_text).reshape(1, -1)),
            )
            return stub.Route(request, timeout=10)

        act = route(0, "pick the bowl")
        assert (act.initial_decision, act.decision) == (ACT, ACT) and "conformal alpha=0.2" in act.reason
        assert act.score_vector[0] <= rule.act_threshold and len(act.probabilities) == 3
        abstain = route(2, "pick the bowl")
        assert (abstain.initial_decision, abstain.decision) == (ABSTAIN, ABSTAIN)
        assert abstain.score_vector[0] > rule.abstain_threshold and not abstain.think.ran
        thought = route(1, "think and act")
        assert (thought.initial_decision, thought.decision) == (THINK, ACT) and thought.think.ran
        assert thought.think.score_vector_after[0] <= rule.act_threshold < thought.score_vector[0]
        refused = route(1, "think and abstain")
        assert (refused.initial_decision, refused.decision) == (THINK, ABSTAIN)
        assert refused.think.score_vector_after[0] > rule.act_threshold
        # Classify applies the bundle's rule too (the MLP's probabilities still come back beside it).
        edges = (rule.act_threshold - 0.01, rule.act_threshold + 0.01, rule.abstain_threshold + 1.0)
        u = np.array(edges, np.float32)[:, None]
        response = stub.Classify(router_pb2.ClassifyRequest(score_vector=to_proto(u)), timeout=5)
        assert list(response.decisions) == [ACT, THINK, ABSTAIN]
        probabilities = from_proto(response.probabilities, "p", dtype="float32", shape=(3, 3))
        np.testing.assert_allclose(probabilities, bundle.classify(u), rtol=1e-6)
    finally:
        channel.close()
        router.stop()
        embedding.stop()


def test_ablate_compares_the_normalisations_under_table_one() -> None:
    from detector.ablate import normalisation_comparison, normalisation_markdown

    data = _regimes(120, seed=3)
    report = normalisation_comparison(
        data,
        1,
        ("mlp_raw", "gmm_vision", "gmm_fused"),
        detector_settings=DetectorSettings(pca_dim=6, n_init=1),
        train_settings=FAST_TRAIN,
    )
    assert set(report["normalisations"]) == {"l2", "standardise"}
    for table in report["normalisations"].values():
        assert set(table) == {"gmm_vision", "gmm_fused"}  # mlp_raw sees z_fused, which neither changes
    f1 = {n: t["gmm_fused"]["macro_f1"]["mean"] for n, t in report["normalisations"].items()}
    assert report["winner"] == max(f1, key=f1.__getitem__) or f1["l2"] == f1["standardise"]
    text = normalisation_markdown(report)
    assert "## Normalisation before PCA" in text and f"**{report['winner']}**" in text
    assert text.count("| MLP + GMM (fused) |") == 2
