"""An episode's Steps in time (services/gateway/timesteps.py): timesteps never go back, a retry, and the
committed leftover real-time chunking sends."""

from __future__ import annotations

import numpy as np
import pytest

from services.gateway.errors import TimestepOutOfOrder
from services.gateway.timesteps import StepTimeline

CHUNK_A = np.arange(20, dtype=np.float32).reshape(10, 2)
CHUNK_B = -np.arange(20, dtype=np.float32).reshape(10, 2)


def test_timesteps_go_forward_and_the_same_one_again_is_a_retry():
    timeline = StepTimeline()
    assert timeline.take(None) is False and timeline.last_timestep is None  # a Step without a timestep
    assert timeline.take(4) is False
    assert timeline.take(4) is True
    assert timeline.take(9) is False
    with pytest.raises(TimestepOutOfOrder) as err:
        timeline.take(8)
    assert str(err.value) == (
        "timestep: 8 is before the episode's previous Step at timestep 9; timesteps never go back"
    )
    assert timeline.last_timestep == 9  # the stale one changed nothing


def test_the_prefix_is_what_is_left_of_the_last_chunk_with_the_delay_cut_to_it():
    timeline = StepTimeline()
    timeline.hand_out(CHUNK_A, 0)
    prefix = timeline.rtc_prefix(4, retry=False, steps_before=0, inference_delay_steps=3)
    assert prefix is not None and prefix.inference_delay == 3
    np.testing.assert_array_equal(prefix.actions, CHUNK_A[4:])
    assert prefix.actions.dtype == np.float32 and prefix.actions.flags["C_CONTIGUOUS"]
    assert timeline.rtc_prefix(8, False, 0, 9).inference_delay == 2  # only 2 left
    assert timeline.rtc_prefix(10, False, 0, 1) is None  # the chunk ran out: nothing committed
    assert timeline.rtc_prefix(None, False, 0, 0) is None
    assert StepTimeline().rtc_prefix(3, False, 0, 0) is None  # nothing handed out yet


def test_a_retry_counts_from_the_chunk_before_its_first_try():
    timeline = StepTimeline()
    timeline.hand_out(CHUNK_A, 0)  # StartEpisode's
    timeline.hand_out(CHUNK_B, 5)  # the Step at 5's first try
    retried = timeline.rtc_prefix(5, retry=True, steps_before=1, inference_delay_steps=0)
    np.testing.assert_array_equal(retried.actions, CHUNK_A[5:])
    timeline.hand_out(CHUNK_A * 2, 5, retry=True)  # the retry's chunk replaces the first try's
    assert timeline.chunk_before[0] is CHUNK_A and timeline.last_chunk[1] == 5
    np.testing.assert_array_equal(timeline.last_chunk[0], CHUNK_A * 2)
    # Before any Step answered there is no first try to skip: the last chunk is the basis.
    fresh = StepTimeline()
    fresh.hand_out(CHUNK_A, 0)
    np.testing.assert_array_equal(fresh.rtc_prefix(0, True, 0, 0).actions, CHUNK_A)
