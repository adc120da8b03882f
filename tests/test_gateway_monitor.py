"""The gateway's run-time monitor through the real gateway: stop / think / log, on in-process
servers on port 0 with the synthetic services; and the shared vision pass that gives the monitor its z_vis."""

# ruff: noqa: F811  (pytest fixtures imported from test_gateway)
from __future__ import annotations

import grpc
import numpy as np
import pytest
from metrics_page import metrics_text
from test_gateway import _start_stack, _stop_stack, world  # noqa: F401

from att_wire.client import MonitorStopped
from att_wire.observation import observation_dict_to_proto
from att_wire.pb import gateway_pb2, tensor_pb2
from detector.monitor import StepMonitor
from testing.synthetic import bundle_with_monitor, monitor_around

ENRICHED = "act task. Objects: red bowl. Target: red bowl. Plan: 1. grasp 2. place."


def _monitor_around(z_vis: np.ndarray, z_text: np.ndarray) -> StepMonitor:
    return monitor_around(z_vis, z_text)


def _bundle_with(world, monitor: StepMonitor, path) -> str:
    return str(bundle_with_monitor(world["bundle_path"], monitor, path))


@pytest.fixture(scope="module")
def monitors(world, tmp_path_factory):
    """Bundles whose monitor expects the "act task" episode (its z_vis and z_text), or its Think-enriched text."""
    backbone = world["backbone"]
    z_vis, z_text = backbone.embedding_of("act task")
    z_think = (z_text + 3.0).astype(np.float32)
    backbone.thoughts["act task"] = (ENRICHED, z_think)
    root = tmp_path_factory.mktemp("monitors")
    return {
        "plain": _bundle_with(world, _monitor_around(z_vis, z_text), root / "plain"),
        "enriched": _bundle_with(world, _monitor_around(z_vis, z_think), root / "enriched"),
    }


def _step(stub, episode_id, obs) -> gateway_pb2.StepResponse:
    request = gateway_pb2.StepRequest(episode_id=episode_id, observation=observation_dict_to_proto(obs))
    return stub.Step(request, timeout=5.0)


def _moved(backbone, obs, offset: float = 5.0) -> dict:
    """The same observation with the scene changed: its z_vis moves (for Embed and the policy's pass alike)."""
    moved = {**obs, "images": {k: (v + 1).astype(np.uint8) for k, v in obs["images"].items()}}
    backbone.scene_offsets[backbone.scene_key(moved["images"])] = np.full(
        backbone.vision_dim, offset, np.float32
    )
    return moved


@pytest.fixture(params=["stop", "think", "log"])
def watched(request, world, monitors, tmp_path):
    stack, client = _start_stack(world, tmp_path, monitor_bundle=monitors["plain"], on_alarm=request.param)
    yield request.param, stack, client
    _stop_stack(stack, client)


def test_unchanged_scene_passes_and_a_moved_object_alarms(watched, world):
    on_alarm, stack, client = watched
    backbone = world["backbone"]
    obs = backbone.observation("act task")
    start = client.start_episode(obs)
    assert start.acts
    raw = stack["gateway"].gateway  # the core, for the episode's watch state
    assert raw.table.get(start.episode_id).watch is not None
    calls_before = dict(stack["policy"].controls.calls), dict(stack["embedding"].controls.calls)
    first = _step(client.stub, start.episode_id, obs)
    assert first.monitor.action == "continue" and not first.monitor.fired
    assert list(first.monitor.signal_names) == ["gmm_fused", "knn_vision"]
    assert all(s <= t for s, t in zip(first.monitor.scores, first.monitor.thresholds, strict=True))
    assert first.HasField("actions") and first.monitor.progress == pytest.approx(10 / raw.monitor.horizon_)
    moved = _moved(backbone, obs)
    second = _step(client.stub, start.episode_id, moved)
    m = second.monitor
    assert m.fired and set(m.fired_signals) == {"gmm_fused", "knn_vision"}
    # One PredictChunk per Step and no Embed: the monitor's z_vis came with the chunk (no second vision pass).
    assert stack["policy"].controls.calls["PredictChunk"] == calls_before[0]["PredictChunk"] + 2
    assert stack["embedding"].controls.calls.get("Embed", 0) == calls_before[1].get("Embed", 0)
    metrics = metrics_text(stack["gateway"].handle.metrics_port)
    if on_alarm == "log":
        assert m.action == "log" and m.decision == tensor_pb2.DECISION_ACT and second.HasField("actions")
        assert 'att_monitor_alarms_total{action="log",signal="knn_vision"} 1.0' in metrics
        assert client.step(start.episode_id, moved).shape == (10, 7)  # it goes on, alarming again
        again = metrics_text(stack["gateway"].handle.metrics_port)
        assert 'att_monitor_alarms_total{action="log",signal="knn_vision"} 2.0' in again
        assert 'att_monitor_score_count{signal="gmm_fused"} 3.0' in again
        end = client.end_episode(start.episode_id, success=True)
        assert end.steps == 3
        return
    # stop, and think on a frame whose vision moved (Think changes only the text): the episode stops.
    assert m.action == "stop" and m.decision == tensor_pb2.DECISION_ABSTAIN and not second.HasField("actions")
    assert m.reason.startswith("monitor: ")
    assert 'att_monitor_alarms_total{action="stop",signal="knn_vision"} 1.0' in metrics
    if on_alarm == "think":
        assert stack["embedding"].controls.calls.get("Think", 0) == calls_before[1].get("Think", 0) + 1
        assert "after Think still" in m.reason
    with pytest.raises(grpc.RpcError) as err:
        _step(client.stub, start.episode_id, obs)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "stopped by the monitor at step 2" in err.value.details()
    end = client.end_episode(start.episode_id, success=False)
    assert not end.recorded and end.decision == "abstain" and "stopped by the monitor at step 2" in end.reason
    assert 'att_episodes_total{outcome="monitor_stopped"} 1.0' in metrics_text(
        stack["gateway"].handle.metrics_port
    )


def test_think_on_an_alarm_goes_on_when_the_enriched_instruction_fits(world, monitors, tmp_path):
    """The monitor expects the enriched text: the first Step alarms on the fused score only, Think runs once,
    the re-scored step passes and the episode goes on; a later alarm stops it (its one Think has run)."""
    stack, client = _start_stack(world, tmp_path, monitor_bundle=monitors["enriched"], on_alarm="think")
    try:
        backbone = world["backbone"]
        obs = backbone.observation("act task")
        start = client.start_episode(obs)
        first = _step(client.stub, start.episode_id, obs)
        assert first.monitor.fired and list(first.monitor.fired_signals) == ["gmm_fused"]
        assert first.monitor.action == "think" and first.HasField("actions")
        assert "after Think the step passes" in first.monitor.reason
        assert stack["embedding"].controls.calls["Think"] == 1
        again = _step(client.stub, start.episode_id, obs)
        assert again.monitor.action == "continue" and not again.monitor.fired  # scored with the enriched text
        with pytest.raises(MonitorStopped) as stopped:
            client.step(start.episode_id, _moved(backbone, obs, offset=4.0))
        assert stopped.value.step_index == 3 and "one Think already ran" in stopped.value.monitor["reason"]
        assert stack["embedding"].controls.calls["Think"] == 1
    finally:
        _stop_stack(stack, client)


def test_a_gateway_without_a_monitor_answers_as_before(world, tmp_path):
    stack, client = _start_stack(world, tmp_path)
    try:
        obs = world["backbone"].observation("act task")
        start = client.start_episode(obs)
        raw = client.stub.StartEpisode(
            gateway_pb2.StartEpisodeRequest(observation=observation_dict_to_proto(obs)), timeout=5.0
        )
        assert not raw.monitored
        response = _step(client.stub, start.episode_id, _moved(world["backbone"], obs))
        assert not response.HasField("monitor") and response.HasField("actions")
    finally:
        _stop_stack(stack, client)


def test_a_monitor_bundle_without_a_monitor_is_refused(world, tmp_path):
    with pytest.raises(ValueError, match="has no monitor"):
        _start_stack(world, tmp_path, monitor_bundle=str(world["bundle_path"]))


def test_end_episode_stores_the_monitor_trace_and_export_makes_the_step_arrays(world, monitors, tmp_path):
    from detector import load_dataset
    from services.gateway.store import EpisodeRecord, EpisodeStore

    stack, client = _start_stack(world, tmp_path, monitor_bundle=monitors["plain"], on_alarm="log")
    try:
        backbone = world["backbone"]
        obs = backbone.observation("act task")
        start = client.start_episode(obs)
        client.step(start.episode_id, obs)
        client.step(start.episode_id, _moved(backbone, obs))
        assert client.end_episode(start.episode_id, success=True).recorded
    finally:
        _stop_stack(stack, client)
    store = EpisodeStore(tmp_path / "episodes")
    (row,) = list(store.records())
    z_vis = backbone.embedding_of("act task")[0]
    assert row["steps_t"].tolist() == [0, 10, 20]  # the first frame, then one entry per Step
    np.testing.assert_allclose(row["steps_z_vis"][:2], [z_vis, z_vis], rtol=1e-6)
    np.testing.assert_allclose(row["steps_z_vis"][2], z_vis + 5.0, rtol=1e-6)
    assert np.isnan(row["steps_action_disagreement"]).all()  # whole chunks ran: no overlap to compare
    # An episode without a monitor trace exports with no valid step.
    store.append(
        EpisodeRecord(
            "plain", z_vis, backbone.embedding_of("act task")[1], False, backbone_id=row["backbone_id"]
        )
    )
    dataset = load_dataset(store.export(tmp_path / "d.npz"))
    assert dataset.steps_valid.tolist() == [[True, True, True], [False, False, False]]
    assert dataset.steps_z_vis.shape == (2, 3, backbone.vision_dim) and dataset.steps_t[0].tolist() == [
        0,
        10,
        20,
    ]
