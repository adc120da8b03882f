"""clients.pipelining: the action queue, its timestep bookkeeping (fake clock, futures completed by hand) and
the merge functions on hand-made chunks."""

from __future__ import annotations

from concurrent.futures import Future

import numpy as np
import pytest

from clients.pipelining import ActionQueue, ChunkPipeline, check_pipelining, check_rtc, seam_jerk


def chunk(values, dim: int = 2) -> np.ndarray:
    return np.repeat(np.asarray(values, dtype=np.float64)[:, None], dim, axis=1)


@pytest.mark.parametrize(
    ("aggregate", "overlap"),
    [("latest", [10.0, 10.0]), ("average", [6.5, 7.0]), ("weighted", [7.9, 8.2])],
)
def test_merge_drops_stale_actions_and_aggregates_the_overlap(aggregate, overlap):
    queue = ActionQueue(aggregate)
    queue.merge(chunk([1, 2, 3, 4]), 0)
    assert [queue.pop()[0] for _ in range(2)] == [1, 2]  # timesteps 0, 1 executed
    # Asked at timestep 1: its action for timestep 1 is stale; 2 and 3 overlap the queued 3 and 4; 4, 5 are new.
    stale = queue.merge(chunk([10, 10, 10, 10, 10]), 1)
    assert stale == 1 and queue.timesteps() == [2, 3, 4, 5]
    got = [queue.pop()[0] for _ in range(4)]
    assert got[:2] == pytest.approx(overlap) and got[2:] == [10, 10]
    assert queue.pop() is None and queue.timestep == 6


def test_a_chunk_older_than_everything_executed_is_dropped_whole():
    queue = ActionQueue()
    queue.merge(chunk([1, 2, 3]), 0)
    for _ in range(3):
        queue.pop()
    assert queue.merge(chunk([7, 8]), 0) == 2 and len(queue) == 0 and queue.pop() is None
    assert queue.timestep == 3  # a dry queue holds: the timestep does not move


def test_queued_actions_beyond_the_new_chunk_are_replaced_as_lerobot_does():
    queue = ActionQueue("average")
    queue.merge(chunk([1, 1, 1, 1, 1, 1]), 0)
    queue.pop()
    queue.merge(chunk([3, 3]), 1)
    assert queue.timesteps() == [1, 2] and queue.pop()[0] == 2.0


def test_bad_options_and_chunks_name_what_is_wrong():
    with pytest.raises(ValueError, match="chunk_threshold: must be in"):
        check_pipelining(1.5, "latest")
    with pytest.raises(ValueError, match="aggregate: must be one of"):
        ActionQueue("conservative")
    with pytest.raises(ValueError, match="from_timestep"):
        ActionQueue().merge(chunk([1]), -1)
    with pytest.raises(ValueError, match="actions: expected shape"):
        ActionQueue().merge(np.zeros((0, 2)), 0)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class ManualRequests:
    """Requests that answer when the test says so, with what the test says."""

    def __init__(self) -> None:
        self.asked: list[tuple[object, int]] = []
        self.futures: list[Future] = []

    def __call__(self, observation, timestep):  # the request itself (sync mode calls it in place)
        self.asked.append((observation, timestep))
        return chunk(np.arange(timestep, timestep + 4) * 10.0), timestep

    def submit(self, fn, observation, timestep) -> Future:
        self.asked.append((observation, timestep))
        future: Future = Future()
        self.futures.append(future)
        return future


def test_pipeline_asks_at_the_threshold_executes_meanwhile_and_times_the_chunk():
    clock, requests = FakeClock(), ManualRequests()
    pipe = ChunkPipeline(
        requests, chunk_threshold=0.5, aggregate="latest", clock=clock, submit=requests.submit
    )
    pipe.begin(chunk([0, 1, 2, 3]))
    observed = []

    def observe():
        observed.append(pipe.timestep)
        return f"obs@{pipe.timestep}"

    assert pipe.tick(observe)[0] == 0 and pipe.tick(observe)[0] == 1 and not requests.asked
    assert pipe.wants_chunk(executed=0)  # 2 of 4 left: the next tick asks (the client renders for it)
    assert pipe.tick(observe)[0] == 2  # asked at timestep 2 with 2 queued, and executed meanwhile
    assert requests.asked == [("obs@2", 2)] and pipe.in_flight and pipe.stats.queue_at_request == [2]
    assert pipe.tick(observe)[0] == 3 and len(requests.asked) == 1  # one request in flight at most
    assert pipe.tick(observe) is None and pipe.tick(observe) is None  # dry: hold, timestep stays at 4
    assert pipe.timestep == 4 and pipe.stats.ticks_without_action == 2
    clock.now += 0.75
    requests.futures[0].set_result((chunk([20, 30, 40, 50]), 2))  # for timesteps 2..5: 2 and 3 are stale
    assert pipe.tick(observe)[0] == 40  # never the stale 20 or 30
    assert pipe.stats.stale_actions_dropped == 2 and pipe.stats.chunk_ages_s == [pytest.approx(0.75)]
    assert pipe.stats.seams == [4] and observed == [2, 4]  # and it asked again at once (1 of 4 left)
    assert requests.asked[-1] == ("obs@4", 4)
    assert pipe.stats.ticks == 7


def test_a_failed_request_raises_from_the_next_tick():
    requests = ManualRequests()
    pipe = ChunkPipeline(requests, chunk_threshold=1.0, submit=requests.submit)
    pipe.begin(chunk([0, 1]))
    pipe.tick(lambda: "obs")
    requests.futures[0].set_exception(TimeoutError("Step missed its deadline"))
    with pytest.raises(TimeoutError, match="deadline"):
        pipe.tick(lambda: "obs")


def test_sync_asks_only_when_the_queue_is_empty_and_waits():
    clock, requests = FakeClock(), ManualRequests()
    pipe = ChunkPipeline(requests, sync=True, clock=clock)
    pipe.begin(chunk([0, 1]))
    assert [pipe.tick(lambda: "obs")[0] for _ in range(2)] == [0, 1] and not requests.asked
    assert pipe.tick(lambda: "obs")[0] == 20  # asked at timestep 2, waited, nothing stale
    assert requests.asked == [("obs", 2)] and pipe.stats.ticks_without_action == 0


def test_pipeline_runs_requests_in_a_background_thread():
    pipe = ChunkPipeline(ManualRequests(), chunk_threshold=1.0)
    pipe.begin(chunk([0, 1, 2, 3]))
    assert pipe.tick(lambda: "obs")[0] == 0  # asked at once (threshold 1), executing meanwhile
    assert pipe.wait(timeout_s=10)
    assert pipe.tick(lambda: "obs")[0] == 10  # asked at timestep 0: its action for timestep 0 was stale
    assert pipe.stats.stale_actions_dropped == 1
    pipe.close(timeout_s=10)


def test_seam_jerk_is_zero_on_a_straight_line_and_large_at_a_jump():
    line = chunk(np.arange(10.0))
    assert seam_jerk(line, [5]) == pytest.approx(0.0)
    jump = line.copy()
    jump[5:] += 3.0
    assert seam_jerk(jump, [5]) > 5.0 and np.isnan(seam_jerk(line, []))


def test_rtc_delay_is_the_most_actions_run_while_a_chunk_was_in_flight_and_seam_gaps_are_kept():
    requests = ManualRequests()
    pipe = ChunkPipeline(requests, chunk_threshold=0.5, submit=requests.submit)
    pipe.begin(chunk([0, 1, 2, 3]))
    assert pipe.inference_delay_steps == 0  # nothing measured yet
    for expected in (0, 1, 2):  # the third tick asks at timestep 2, and executes 2 meanwhile
        assert pipe.tick(lambda: "obs")[0] == expected
    requests.futures[0].set_result((chunk([12, 13, 14, 15]), 2))
    assert pipe.tick(lambda: "obs")[0] == 13  # merged at timestep 3: one action ran while it was in flight
    assert pipe.inference_delay_steps == 1
    assert pipe.stats.seam_gaps == [pytest.approx(np.hypot(10, 10))]  # 13 replaced the queued 3


def test_rtc_needs_pipelining_and_the_latest_merge():
    check_rtc(False, True, "weighted")  # off: nothing to check
    check_rtc(True, False, "latest")
    with pytest.raises(ValueError, match="rtc: needs pipelining"):
        check_rtc(True, True, "latest")
    with pytest.raises(ValueError, match="use --aggregate latest"):
        check_rtc(True, False, "average")
