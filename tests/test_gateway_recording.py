"""What EndEpisode records (services/gateway/recording.py): an acted episode's row in a real episode store, and
for every other ending the reason it is not recorded."""

from __future__ import annotations

import errno

import numpy as np
import pytest

from detector.constants import Decision
from services.gateway.episodes import Episode, EpisodeState
from services.gateway.recording import Closing, EpisodeRecorder
from services.gateway.store import EpisodeStore, StoreWriteError


def _episode(state: EpisodeState = EpisodeState.ACTING, **fields) -> Episode:
    base = {
        "episode_id": "ep-1",
        "state": state,
        "decision": Decision.ACT,
        "initial_decision": Decision.THINK,
        "reason": "Think resolved to Act",
        "instruction": "pick the bowl",
        "policy_instruction": "pick the bowl. Objects: bowl",
        "tags": {"suite": "spatial"},
        "started_at": 1000.0,
        "last_seen": 5.0,
        "bundle_id": "b1",
        "backbone_id": "synthetic",
        "z_vis": np.ones(4, np.float32),
        "z_text": np.full(3, 2.0, np.float32),
        "z_text_think": np.full(3, 3.0, np.float32),
        "enriched_instruction": "pick the bowl. Objects: bowl",
        "steps": 4,
    }
    return Episode(**{**base, **fields})


class FullDisk:
    def append(self, record):  # type: ignore[no-untyped-def]
        raise StoreWriteError(errno.ENOSPC, "No space left on device")


def test_an_acted_episode_is_written_with_how_it_was_routed(tmp_path):
    store = EpisodeStore(tmp_path / "episodes")
    closing = EpisodeRecorder(store, wall_clock=lambda: 2000.0).close(_episode(), success=True)
    assert closing == Closing("success", True, "")
    (row,) = list(store.records())
    assert row["episode_id"] == "ep-1" and row["outcome"] == 1
    np.testing.assert_array_equal(row["z_text_think"], np.full(3, 3.0, np.float32))
    assert (row["decision"], row["initial_decision"], row["bundle_id"], row["steps"]) == (
        "act",
        "think",
        "b1",
        4,
    )
    assert (row["started_at"], row["ended_at"], row["tags"]) == (1000.0, 2000.0, {"suite": "spatial"})


def test_an_acted_episode_needs_its_outcome():
    with pytest.raises(
        ValueError, match="^outcome: must be EPISODE_OUTCOME_SUCCESS or EPISODE_OUTCOME_FAILURE$"
    ):
        EpisodeRecorder(None, lambda: 0.0).close(_episode(), success=None)


@pytest.mark.parametrize(
    ("recorder", "episode", "closing"),
    [
        (
            EpisodeRecorder(None, lambda: 0.0),
            _episode(),
            Closing("failure", False, "no episode store configured"),
        ),
        (
            EpisodeRecorder(FullDisk(), lambda: 0.0),  # type: ignore[arg-type]
            _episode(z_vis=None),
            Closing("failure", False, "the episode has no embeddings"),
        ),
        (
            EpisodeRecorder(FullDisk(), lambda: 0.0),  # type: ignore[arg-type]
            _episode(),
            Closing("failure", False, "not recorded: No space left on device"),
        ),
    ],
)
def test_an_acted_episode_not_recorded_says_why(recorder, episode, closing):
    assert recorder.close(episode, success=False) == closing


@pytest.mark.parametrize(
    ("episode", "closing"),
    [
        (
            _episode(EpisodeState.ABSTAINED),
            Closing(
                "abstained",
                False,
                "the episode abstained: the policy never ran, so its outcome says nothing about the policy",
            ),
        ),
        (
            _episode(EpisodeState.MONITOR_STOPPED, reason="monitor: alarm"),
            Closing("monitor_stopped", False, "stopped by the monitor at step 4: monitor: alarm"),
        ),
        (
            _episode(EpisodeState.POLICY_FAILED, policy_failure="policy unavailable: down"),
            Closing("policy_failed", False, "the policy failed: policy unavailable: down"),
        ),
    ],
)
def test_other_endings_are_never_recorded(tmp_path, episode, closing):
    store = EpisodeStore(tmp_path / "episodes")
    assert EpisodeRecorder(store, lambda: 0.0).close(episode, success=True) == closing
    assert len(store) == 0
