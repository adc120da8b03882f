"""Scoring service on loopback: scores equal the bundle's, bad inputs named, atomic reload, mismatch refused."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc
from metrics_page import metrics_text

from att_wire.pb import scoring_pb2, scoring_pb2_grpc
from att_wire.tensors import from_proto, to_proto
from detector import DETECTOR_NAMES, CalibrationBundle
from services.common.config import cache_dir
from services.common.server import ServerConfig
from services.scoring.core import BundleExpectation, BundleMismatch
from services.scoring.server import ScoringServiceConfig, build_scoring_server
from testing.synthetic import SyntheticBackbone, cached_synthetic_bundle

torch.set_num_threads(1)
CACHE = cache_dir()
BACKBONE = SyntheticBackbone()
OTHER_BACKBONE = SyntheticBackbone(backbone_id="synthetic:other", vision_dim=10)


@pytest.fixture(scope="module")
def bundles() -> dict[str, Path]:
    return {
        "a": cached_synthetic_bundle(CACHE, BACKBONE, seed=0),
        "b": cached_synthetic_bundle(CACHE, BACKBONE, seed=1),
        "other": cached_synthetic_bundle(CACHE, OTHER_BACKBONE, seed=0),
    }


@pytest.fixture
def scoring(bundles):
    built = build_scoring_server(
        ScoringServiceConfig(
            bundle=str(bundles["a"]),
            bundle_root=str(bundles["a"].parent),
            server=ServerConfig(metrics_port=0),
        )
    )
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    yield built, scoring_pb2_grpc.ScoringStub(channel), channel
    channel.close()
    built.stop()


def _batch(n: int, seed: int = 0, dv: int = BACKBONE.vision_dim, dt: int = BACKBONE.text_dim):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, dv)).astype(np.float32) * 2, rng.normal(size=(n, dt)).astype(np.float32) * 2


def _score(stub, z_vis, z_text):
    return stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(z_vis), z_text=to_proto(z_text)), timeout=10)


def test_serving_and_bundle_info(scoring, bundles):
    _built, stub, channel = scoring
    health = health_pb2_grpc.HealthStub(channel)
    status = health.Check(health_pb2.HealthCheckRequest(service="att.v1.Scoring"), timeout=5).status
    assert status == health_pb2.HealthCheckResponse.SERVING
    info = stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5)
    bundle = CalibrationBundle.load(bundles["a"])
    assert info.bundle_id == bundle.bundle_id
    assert info.backbone_id == BACKBONE.backbone_id
    assert (info.vision_dim, info.text_dim) == (BACKBONE.vision_dim, BACKBONE.text_dim)
    assert info.config == "gmm_fused" and info.path == str(bundles["a"])
    assert '"bundle_id"' in info.manifest_json


def test_scores_equal_the_bundles(scoring, bundles):
    _built, stub, _channel = scoring
    z_vis, z_text = _batch(5)
    response = _score(stub, z_vis, z_text)
    bundle = CalibrationBundle.load(bundles["a"])
    detector_scores = from_proto(response.detector_scores, "d", dtype="float32", shape=(5, 4))
    u = from_proto(response.score_vector, "u", dtype="float32", shape=(5, None))
    np.testing.assert_array_equal(detector_scores, bundle.detector_scores(z_vis, z_text))
    np.testing.assert_array_equal(u, bundle.score_vector(z_vis, z_text))
    assert tuple(response.detector_names) == DETECTOR_NAMES
    assert tuple(response.score_vector_names) == bundle.score_vector_names == ("gmm_fused",)
    assert response.bundle_id == bundle.bundle_id


def test_bad_inputs_are_named_and_the_server_keeps_serving(scoring):
    _built, stub, _channel = scoring
    z_vis, z_text = _batch(2)
    nan = z_vis.copy()
    nan[1, 3] = np.nan
    cases = [
        (z_vis[:, :5], z_text, "z_vis", "columns"),
        (z_vis, z_text[:, :3], "z_text", "columns"),
        (nan, z_text, "z_vis", "NaN"),
        (z_vis.astype(np.float64), z_text, "z_vis", "dtype"),
        (z_vis, z_text[:1], "z_text", "rows"),
        (z_vis[:0], z_text[:0], "z_vis", "empty"),
        (z_vis[0], z_text, "z_vis", "dimensions"),
    ]
    for vis, text, field, word in cases:
        with pytest.raises(grpc.RpcError) as err:
            _score(stub, vis, text)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (field, word)
        assert err.value.details().startswith(field) and word in err.value.details(), err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(z_vis)), timeout=5)  # no z_text at all
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "z_text" in err.value.details()
    assert _score(stub, z_vis, z_text).bundle_id


def test_reload_swaps_and_refuses_mismatched_bundles(scoring, bundles):
    built, stub, _channel = scoring
    a = CalibrationBundle.load(bundles["a"])
    b = CalibrationBundle.load(bundles["b"])
    assert a.bundle_id != b.bundle_id
    z_vis, z_text = _batch(3, seed=4)
    info = stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=bundles["b"].name), timeout=30)
    assert info.bundle_id == b.bundle_id and info.path == bundles["b"].name
    response = _score(stub, z_vis, z_text)
    assert response.bundle_id == b.bundle_id
    np.testing.assert_array_equal(from_proto(response.score_vector, "u"), b.score_vector(z_vis, z_text))

    with pytest.raises(grpc.RpcError) as err:
        stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=bundles["other"].name), timeout=30)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "synthetic:other" in err.value.details() or "vision_dim" in err.value.details()
    assert (
        str(bundles["other"].parent) not in err.value.details()
    )  # the bundle is named, the server's path not
    with pytest.raises(grpc.RpcError) as err:
        stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=bundles["a"].name + "-missing"), timeout=30)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND and err.value.details().startswith("name")
    with pytest.raises(grpc.RpcError) as err:
        stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=""), timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    # The refused bundles changed nothing.
    assert stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5).bundle_id == b.bundle_id
    assert _score(stub, z_vis, z_text).bundle_id == b.bundle_id

    text = metrics_text(built.handle.metrics_port)
    assert 'att_bundle_reloads_total{result="loaded"} 1.0' in text
    assert 'att_bundle_reloads_total{result="refused"} 3.0' in text
    assert 'att_detector_score_count{detector="gmm_fused"} 6.0' in text


def test_reload_under_load_never_mixes_bundles(scoring, bundles):
    """Scores in flight while bundles swap back and forth always match the bundle named in their response."""
    _built, stub, _channel = scoring
    loaded = {
        CalibrationBundle.load(p).bundle_id: CalibrationBundle.load(p) for p in (bundles["a"], bundles["b"])
    }
    z_vis, z_text = _batch(64, seed=9)
    expected = {bid: b.score_vector(z_vis, z_text) for bid, b in loaded.items()}
    failures: list[str] = []
    seen: set[str] = set()
    stop = threading.Event()

    def hammer() -> None:
        while not stop.is_set():
            try:
                response = _score(stub, z_vis, z_text)
            except grpc.RpcError as exc:  # noqa: PERF203
                failures.append(f"{exc.code()}: {exc.details()}")
                return
            seen.add(response.bundle_id)
            if not np.array_equal(from_proto(response.score_vector, "u"), expected[response.bundle_id]):
                failures.append(f"scores of {response.bundle_id} do not match that bundle")

    threads = [threading.Thread(target=hammer) for _ in range(3)]
    for t in threads:
        t.start()
    for i in range(6):
        stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=bundles["ab"[i % 2 == 0]].name), timeout=30)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    assert not failures, failures[:3]
    assert seen  # requests did run during the reloads


def test_refuses_to_start_on_a_mismatched_bundle(bundles):
    with pytest.raises(BundleMismatch, match="vision_dim"):
        build_scoring_server(
            ScoringServiceConfig(bundle=str(bundles["a"]), expectation=BundleExpectation(vision_dim=99))
        )
    with pytest.raises(BundleMismatch, match="backbone"):
        build_scoring_server(
            ScoringServiceConfig(
                bundle=str(bundles["a"]), expectation=BundleExpectation(backbone_id="smolvla:elsewhere")
            )
        )


def test_reload_is_confined_to_the_bundle_root(bundles, tmp_path):
    """ReloadBundle takes a name under --bundle-root: paths, "..", symlinks out of the root and hostile bytes are
    INVALID_ARGUMENT naming the field, a missing name NOT_FOUND, a folder that is not a bundle
    FAILED_PRECONDITION; no answer says anything about the file system outside the root."""
    root = tmp_path / "bundles"
    shutil.copytree(bundles["b"], root / "lab" / "b")
    (root / "empty").mkdir()
    (root / "inside").symlink_to(root / "lab" / "b")  # a symlink within the root is fine
    (root / "escape").symlink_to(bundles["b"])  # a valid bundle, but outside the root
    (root / "up").symlink_to("..")
    (root / "loop").symlink_to("loop")
    (root / "locked").mkdir()
    shutil.copytree(bundles["b"], root / "locked" / "b")
    (root / "locked").chmod(0o000)  # a folder this process may not read (as root it still can)
    outside = tmp_path / "outside"
    outside.mkdir()  # a folder that exists outside the root: no answer may tell it apart from a missing one
    built = build_scoring_server(ScoringServiceConfig(bundle=str(bundles["a"]), bundle_root=str(root)))
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    stub = scoring_pb2_grpc.ScoringStub(channel)

    def reload(name: str):
        return stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name=name), timeout=30)

    try:
        b = CalibrationBundle.load(bundles["b"])
        for name in ("lab/b", "inside"):
            assert reload(name).bundle_id == b.bundle_id
        refused = {
            str(root / "lab" / "b"): grpc.StatusCode.INVALID_ARGUMENT,  # absolute, even inside the root
            "/etc": grpc.StatusCode.INVALID_ARGUMENT,
            "../outside": grpc.StatusCode.INVALID_ARGUMENT,
            "lab/../lab/b": grpc.StatusCode.INVALID_ARGUMENT,
            "lab//b": grpc.StatusCode.INVALID_ARGUMENT,
            "./lab/b": grpc.StatusCode.INVALID_ARGUMENT,
            "escape": grpc.StatusCode.INVALID_ARGUMENT,
            "up/outside": grpc.StatusCode.INVALID_ARGUMENT,
            "up": grpc.StatusCode.INVALID_ARGUMENT,
            "loop": grpc.StatusCode.NOT_FOUND,  # a symlink loop inside the root names nothing
            "lab\\b": grpc.StatusCode.INVALID_ARGUMENT,
            "lab/b\x00": grpc.StatusCode.INVALID_ARGUMENT,
            "x" * 5000: grpc.StatusCode.INVALID_ARGUMENT,
            "lab/" + "y" * 300: grpc.StatusCode.INVALID_ARGUMENT,
            "": grpc.StatusCode.INVALID_ARGUMENT,
            "missing": grpc.StatusCode.NOT_FOUND,
            "lab/missing/deeper": grpc.StatusCode.NOT_FOUND,
            "empty": grpc.StatusCode.FAILED_PRECONDITION,
            "lab": grpc.StatusCode.FAILED_PRECONDITION,
            "lab/b/manifest.json": grpc.StatusCode.FAILED_PRECONDITION,
        }
        if os.geteuid() != 0:
            refused["locked/b"] = grpc.StatusCode.FAILED_PRECONDITION
        for name, code in refused.items():
            with pytest.raises(grpc.RpcError) as err:
                reload(name)
            assert err.value.code() == code, (name[:40], err.value.code(), err.value.details())
            assert err.value.details().startswith("name"), err.value.details()
            if (
                str(tmp_path) not in name
            ):  # the caller's own string may come back, nothing else of the server's
                assert str(tmp_path) not in err.value.details(), err.value.details()
        assert stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5).path == "inside"
    finally:
        (root / "locked").chmod(0o755)
        channel.close()
        built.stop()


def test_an_unreadable_bundle_is_refused_not_an_internal_error(bundles, monkeypatch):
    """A folder the service may not read (EACCES; the test may run as root, so the error is raised here)."""
    from services.scoring.core import load_bundle

    def denied(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "exists", denied)
    with pytest.raises(BundleMismatch, match="^name: 'locked' cannot be read") as err:
        load_bundle(bundles["b"], BundleExpectation(), name="locked")
    assert str(bundles["b"]) not in str(err.value)
