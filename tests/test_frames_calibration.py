"""Frames that travel small, end to end: the client resizes each frame to the backbone's encoder input (asked of
the gateway) and encodes it inside the call; the collected dataset D and the bundle calibrated on it record how
the frames travelled; the gateway counts episodes whose frames are of another kind than its bundle's."""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path

import numpy as np
import pytest
from metrics_page import metrics_text

from att_wire.client import EmbeddingClient, GatewayClient, PolicyClient, RoutedPolicy
from att_wire.frames import EncoderInput, FrameEncoding
from att_wire.observation import check_observation
from detector import CalibrationBundle, DetectorSettings, TrainSettings, calibrate, load_dataset
from detector.bundle import manifest_frames
from services.common.config import cache_dir
from services.common.server import ServerConfig
from services.gateway.store import EpisodeStore
from services.scoring.core import bundle_info
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
    start_synthetic_embedding,
    start_synthetic_policy,
    synthetic_dataset,
)

CACHE = cache_dir()


@pytest.fixture(scope="module")
def world():
    backbone = SyntheticBackbone()
    path = cached_synthetic_bundle(CACHE, backbone, seed=0)
    cases = embeddings_by_decision(CalibrationBundle.load(path), backbone)
    backbone.embeddings["act task"] = cases[0]
    return {"backbone": backbone, "bundle_path": path}


def _frames(observation) -> dict[str, tuple[str, int, int]]:
    checked = check_observation(observation)
    return {cam: (h.encoding, h.height, h.width) for cam, h in checked.frames.items()}


# ---- resize at the client -----------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
def test_frames_reach_the_services_resized_to_the_encoder_input(world, encoding) -> None:
    # a 32x48 camera whose "image" encoder takes 16x16: aspect kept, 10x16; the wrist camera has no encoder size
    backbone = dataclasses.replace(
        world["backbone"], image_shape=(32, 48), camera_inputs=(EncoderInput("image", 16, 16),)
    )
    chain = start_chain(backbone, world["bundle_path"])
    try:
        observation = backbone.observation("act task")
        with GatewayClient(chain.target, encoding=FrameEncoding(encoding)) as client:
            start = client.start_episode(observation)
            assert start.acts
            sent = chain.embedding.servicer.last_observation
            assert _frames(sent) == {"image": (encoding, 10, 16), "wrist_image": (encoding, 32, 48)}
            client.step(start.episode_id, observation)
            client.end_episode(start.episode_id, success=True)
        # without resize_at_client the frames go at the camera's size
        unsized = FrameEncoding(encoding, resize_at_client=False)
        with GatewayClient(chain.target, encoding=unsized) as client:
            start = client.start_episode(observation)
            assert _frames(chain.embedding.servicer.last_observation) == {
                "image": (encoding, 32, 48),
                "wrist_image": (encoding, 32, 48),
            }
            client.end_episode(start.episode_id, success=True)
    finally:
        chain.stop()


def test_no_encoder_size_no_resize_and_routed_policy_takes_the_encoding(world) -> None:
    backbone = world["backbone"]  # says no camera_inputs
    chain = start_chain(backbone, world["bundle_path"])
    try:
        policy = RoutedPolicy(chain.target, encoding=FrameEncoding("png"))
        try:
            assert policy.start(backbone.observation("act task")).acts
            assert _frames(chain.embedding.servicer.last_observation) == {
                "image": ("png", 32, 32),
                "wrist_image": ("png", 32, 32),
            }
            policy.end(success=True)
        finally:
            policy.close()
        with pytest.raises(ValueError, match="encoding: give it to the GatewayClient"):
            RoutedPolicy(GatewayClient(chain.target), encoding=FrameEncoding("png"))
    finally:
        chain.stop()


def test_the_embedding_client_sends_what_the_gateway_client_does(world) -> None:
    backbone = dataclasses.replace(
        world["backbone"], image_shape=(32, 48), camera_inputs=(EncoderInput("wrist_image", 8, 8),)
    )
    peer = start_synthetic_embedding(backbone)
    try:
        with EmbeddingClient(peer.target, encoding=FrameEncoding("jpeg", 80)) as client:
            observation = backbone.observation("act task")
            client.embed([observation])
            assert _frames(peer.servicer.last_observation) == {
                "image": ("jpeg", 32, 48),
                "wrist_image": ("jpeg", 5, 8),
            }
            assert client.frames.sizes(observation["images"]) == {"image": None, "wrist_image": (5, 8)}
    finally:
        peer.stop()


def test_the_policy_client_sends_what_the_gateway_client_does(world) -> None:
    # a baseline episode (straight to the policy) travels as a routed one
    backbone = dataclasses.replace(
        world["backbone"], image_shape=(32, 48), camera_inputs=(EncoderInput("image", 16, 16),)
    )
    peer = start_synthetic_policy(backbone)
    try:
        with PolicyClient(peer.target, encoding=FrameEncoding("jpeg", 80)) as client:
            client.predict_chunk("baseline-1", backbone.observation("act task"))
            assert _frames(peer.servicer.last_observation) == {
                "image": ("jpeg", 10, 16),
                "wrist_image": ("jpeg", 32, 48),
            }
        with PolicyClient(peer.target) as client:  # no encoding: raw at the camera's size, as before
            client.predict_chunk("baseline-2", backbone.observation("act task"))
            assert _frames(peer.servicer.last_observation) == {
                "image": ("raw", 32, 48),
                "wrist_image": ("raw", 32, 48),
            }
    finally:
        peer.stop()


# ---- what calibration recorded ------------------------------------------------------------------------------
def _dataset(tmp_path: Path, backbone: SyntheticBackbone, meta: dict) -> Path:
    path = synthetic_dataset(tmp_path / "D.npz", backbone)
    ds = load_dataset(path)
    from detector import save_dataset

    return save_dataset(
        tmp_path / "D-frames.npz",
        z_vis=ds.z_vis,
        z_text=ds.z_text,
        outcome=ds.outcome,
        episode_id=ds.episode_id,
        suite=ds.suite,
        variant=ds.variant,
        meta={**ds.meta, **meta},
    )


def test_the_manifest_records_the_frames_of_its_dataset_and_old_ones_read_unknown(world, tmp_path) -> None:
    backbone = world["backbone"]
    sizes = {"image": "10x16", "wrist_image": "none"}
    recorded = load_dataset(_dataset(tmp_path, backbone, {"frame_encoding": "jpeg90", "frame_sizes": sizes}))
    bundle = calibrate(
        recorded,
        "gmm_vision",
        detector_settings=DetectorSettings(pca_dim=8, n_init=1),
        train_settings=TrainSettings(max_epochs=20),
        evaluate=False,
    )
    assert (bundle.manifest["frame_encoding"], bundle.manifest["frame_sizes"]) == ("jpeg90", sizes)
    saved = CalibrationBundle.load(bundle.save(tmp_path / "bundle"))
    assert manifest_frames(saved.manifest) == ("jpeg90", sizes)
    info = bundle_info(saved, "bundle")
    assert (info["frame_encoding"], info["frame_sizes"]) == ("jpeg90", sizes)

    # calibrated on a D that says nothing of its frames ("unknown"), or before they were recorded (no entry)
    old = CalibrationBundle.load(world["bundle_path"])
    assert old.manifest.get("frame_encoding", "unknown") == "unknown"
    assert manifest_frames(old.manifest) == ("", {}) == manifest_frames({})
    unknown = calibrate(
        load_dataset(_dataset(tmp_path, backbone, {})),
        "gmm_vision",
        detector_settings=DetectorSettings(pca_dim=8, n_init=1),
        train_settings=TrainSettings(max_epochs=20),
        evaluate=False,
    )
    assert (unknown.manifest["frame_encoding"], unknown.manifest["frame_sizes"]) == ("unknown", "unknown")


def test_the_gateway_store_records_the_frames_kind_for_recalibration(world, tmp_path) -> None:
    store_dir = tmp_path / "episodes"
    chain = start_chain(world["backbone"], world["bundle_path"], episode_store=store_dir)
    try:
        observation = world["backbone"].observation("act task")
        for encoding in ("jpeg", "jpeg"):
            with GatewayClient(chain.target, encoding=FrameEncoding(encoding)) as client:
                start = client.start_episode(observation)
                client.end_episode(start.episode_id, success=True)
        store = EpisodeStore(store_dir)
        assert [r["frame_encoding"] for r in store.records()] == ["jpeg", "jpeg"]
        assert load_dataset(store.export(tmp_path / "d.npz")).meta["frame_encoding"] == "jpeg"
        with GatewayClient(chain.target, encoding=FrameEncoding("png")) as client:
            start = client.start_episode(observation)
            client.end_episode(start.episode_id, success=True)
        # episodes in two encodings: the exported dataset does not claim either
        assert "frame_encoding" not in load_dataset(store.export(tmp_path / "mixed.npz")).meta
    finally:
        chain.stop()


def test_collection_records_one_encoding_and_refuses_a_mix(tmp_path) -> None:
    from clients.sim.collection import write_collection
    from clients.sim.records import EpisodeRecord, RunnerError

    (tmp_path / "embeddings").mkdir()

    def record(i: int, encoding: str, sizes: dict[str, str]) -> EpisodeRecord:
        name = f"embeddings/{i}.npz"
        np.savez(tmp_path / name, z_vis=np.full((1, 4), i, np.float32), z_text=np.ones((1, 3), np.float32))
        return EpisodeRecord(
            "libero_object", "base", i, 0, 0, "baseline", success=bool(i % 2), embedding_file=name,
            backbone_id="bb", frame_encoding=encoding, frame_sizes=sizes,
        )  # fmt: skip

    sizes = {"image": "224x224", "wrist_image": "none"}
    same = [record(i, "jpeg90", sizes) for i in range(3)]
    write_collection(same, tmp_path / "episodes.jsonl", tmp_path / "D.npz")
    meta = load_dataset(tmp_path / "D.npz").meta
    assert (meta["frame_encoding"], meta["frame_sizes"]) == ("jpeg90", sizes)

    older = [record(i, "", {}) for i in range(2)]  # a cache from before the frames were recorded
    write_collection(older, tmp_path / "episodes.jsonl", tmp_path / "old.npz")
    meta = load_dataset(tmp_path / "old.npz").meta
    assert (meta["frame_encoding"], meta["frame_sizes"]) == ("unknown", "unknown")

    for other in (record(3, "raw", sizes), record(3, "jpeg90", {**sizes, "image": "none"}), older[0]):
        with pytest.raises(RunnerError, match="frame_encoding: the episodes were embedded from different"):
            write_collection([*same, other], tmp_path / "episodes.jsonl", tmp_path / "mixed.npz")


# ---- the gateway counts episodes sent otherwise than its bundle was calibrated on --------------------------
def _mismatches(chain) -> dict[tuple[str, str], float]:
    text = metrics_text(chain.gateway.handle.metrics_port)
    pattern = r'att_encoding_mismatch_total\{bundle_encoding="(\w+)",episode_encoding="(\w+)"\} ([\d.]+)'
    return {(b, e): float(v) for b, e, v in re.findall(pattern, text) if float(v)}


def _episode(chain, backbone, encoding: str, steps: int = 2) -> None:
    observation = backbone.observation("act task")
    with GatewayClient(chain.target, encoding=FrameEncoding(encoding)) as client:
        start = client.start_episode(observation)
        assert start.acts
        for _ in range(steps):
            client.step(start.episode_id, observation)
        client.end_episode(start.episode_id, success=True)


@pytest.mark.parametrize("route_in_process", [False, True], ids=["router service", "route in process"])
def test_episodes_of_another_encoding_than_the_bundle_are_counted_once(
    world, tmp_path, caplog, route_in_process
):
    backbone = world["backbone"]
    bundle = CalibrationBundle.load(world["bundle_path"])
    bundle.manifest["frame_encoding"] = "jpeg75"
    path = bundle.save(tmp_path / "jpeg-bundle")
    chain = start_chain(
        backbone, path, server=ServerConfig(metrics_port=0), route_in_process=route_in_process
    )
    try:
        with caplog.at_level(logging.WARNING, logger="services.gateway.servicer"):
            _episode(chain, backbone, "raw")  # StartEpisode and two Steps: one episode
            assert _mismatches(chain) == {("jpeg", "raw"): 1.0}
            # the quality is not in the frames' bytes: jpeg90 frames on a jpeg75 bundle are the same kind
            _episode(chain, backbone, "jpeg")
            _episode(chain, backbone, "png")
            assert _mismatches(chain) == {("jpeg", "raw"): 1.0, ("jpeg", "png"): 1.0}
        warned = [m for m in caplog.messages if "calibrated on jpeg frames" in m]
        assert len(warned) == 2 and bundle.bundle_id in warned[0] and "raw frames" in warned[0]
    finally:
        chain.stop()


def test_a_bundle_that_does_not_say_its_encoding_counts_nothing(world) -> None:
    backbone = world["backbone"]
    chain = start_chain(backbone, world["bundle_path"], server=ServerConfig(metrics_port=0))
    try:
        _episode(chain, backbone, "png", steps=0)
        assert _mismatches(chain) == {}
        # every pair of differing kinds is exported at zero from startup
        text = metrics_text(chain.gateway.handle.metrics_port)
        assert 'att_encoding_mismatch_total{bundle_encoding="raw",episode_encoding="jpeg"} 0.0' in text
    finally:
        chain.stop()
