"""The run-time monitor's alarm policy on its own (services/gateway/monitoring.py: AlarmPolicy): continue, log,
stop, the episode's one Think; what it does to the watch. A real StepMonitor fitted around one episode, a
scripted Think."""

from __future__ import annotations

import math

import numpy as np
import pytest

from att_wire.pb import tensor_pb2
from services.common.peers import Deadline, PeerError
from services.gateway.monitoring import AlarmPolicy, EpisodeWatch
from testing.synthetic import monitor_around

VIS = np.linspace(-1, 1, 16).astype(np.float32)
TEXT = np.linspace(0, 1, 8).astype(np.float32)
MOVED = VIS + 5  # the scene changed: both embedding signals alarm
CHUNK = np.zeros((10, 7), np.float32)
OBSERVATION = tensor_pb2.Observation(instruction="pick")


class Thinker:
    """The embedding peer's Think: answers ``answer`` (or raises it), counting the calls."""

    def __init__(self, answer: tuple[str, np.ndarray | None] | PeerError):
        self.answer = answer
        self.timeouts: list[float] = []

    def think(self, observation, timeout_s):  # type: ignore[no-untyped-def]
        self.timeouts.append(timeout_s)
        if isinstance(self.answer, PeerError):
            raise self.answer
        return self.answer

    def embed(self, *args):  # type: ignore[no-untyped-def]
        raise AssertionError("the alarm policy never embeds")

    start_embed = embed


@pytest.fixture(scope="module")
def monitors():
    return {"plain": monitor_around(VIS, TEXT), "enriched": monitor_around(VIS, TEXT + 3)}


def _policy(monitor, on_alarm: str, thinker: Thinker | None = None) -> AlarmPolicy:
    return AlarmPolicy(
        monitor, thinker or Thinker(("", None)), on_alarm, think_timeout_s=7.0, answer_margin_s=0.1
    )


def _judge(policy: AlarmPolicy, watch: EpisodeWatch, z_vis: np.ndarray | None):  # type: ignore[no-untyped-def]
    return policy.judge(watch, OBSERVATION, z_vis, CHUNK, Deadline(None), episode_id="ep", step_index=1)


def test_a_watch_starts_at_the_first_frame_with_the_first_chunk_handed_out(monitors):
    policy = _policy(monitors["plain"], "stop")
    watch = policy.watch(VIS, TEXT, thought=True, first_chunk=CHUNK)
    assert watch.trace_t == [0] and watch.think_ran and watch.env_step == 10
    assert math.isnan(watch.trace()["steps_action_disagreement"][0])
    assert (
        AlarmPolicy(monitors["plain"], Thinker(("", None)), "log", actions_per_chunk=4, think_timeout_s=1.0)
        .watch(None, TEXT, False, CHUNK)
        .env_step
        == 4
    )


def test_an_unchanged_scene_continues_and_the_chunk_counts(monitors):
    policy = _policy(monitors["plain"], "stop")
    watch = policy.watch(VIS, TEXT, False, CHUNK)
    judged = _judge(policy, watch, VIS)
    v = judged.verdict
    assert (v.action, v.fired, v.reason, v.stopped) == ("continue", False, "", False)
    assert v.signal_names == ("gmm_fused", "knn_vision") and len(v.standardised) == 2
    assert judged.z_text_think is None and watch.alarms == 0
    assert watch.trace_t == [0, 10] and watch.env_step == 20


def test_a_step_without_a_usable_z_vis_continues_and_says_why(monitors):
    policy = _policy(monitors["plain"], "stop")
    watch = policy.watch(VIS, TEXT, False, CHUNK)
    missing = _judge(policy, watch, None).verdict
    assert missing.action == "continue"
    assert missing.reason == "the policy sent no z_vis: the monitor could not score this step"
    assert all(math.isnan(s) for s in missing.scores)
    wrong = _judge(policy, watch, VIS[:3]).verdict
    assert wrong.action == "continue" and wrong.reason.startswith("monitor could not score this step: ")


def test_log_reports_the_alarm_and_goes_on(monitors):
    policy = _policy(monitors["plain"], "log")
    watch = policy.watch(VIS, TEXT, False, CHUNK)
    v = _judge(policy, watch, MOVED).verdict
    assert (v.action, v.fired, v.fired_signals) == ("log", True, ("gmm_fused", "knn_vision"))
    assert v.reason == "monitor alarm (gmm_fused, knn_vision), logged only" and not v.stopped
    assert watch.alarms == 1 and watch.env_step == 20


def test_stop_ends_with_the_monitor_as_the_reason(monitors):
    policy = _policy(monitors["plain"], "stop")
    watch = policy.watch(VIS, TEXT, False, CHUNK)
    v = _judge(policy, watch, MOVED).verdict
    assert v.stopped and v.reason == "monitor: monitor alarm (gmm_fused, knn_vision); on_alarm stop"
    assert watch.alarms == 1 and watch.env_step == 10  # the stopped Step's chunk never went out


def test_think_runs_once_and_the_step_passes_with_the_enriched_text(monitors):
    thinker = Thinker(("pick. Objects: bowl", (TEXT + 3).reshape(1, -1)))
    policy = _policy(monitors["enriched"], "think", thinker)
    watch = policy.watch(VIS, TEXT, False, CHUNK)
    judged = _judge(policy, watch, VIS)
    v = judged.verdict
    assert (v.action, v.fired, v.fired_signals, v.stopped) == ("think", True, ("gmm_fused",), False)
    assert v.reason == "monitor alarm (gmm_fused); after Think the step passes"
    assert judged.enriched_instruction == "pick. Objects: bowl"
    np.testing.assert_array_equal(judged.z_text_think, TEXT + 3)
    assert thinker.timeouts == [7.0] and watch.think_ran and watch.env_step == 20
    assert not _judge(policy, watch, VIS).verdict.fired  # scored with the enriched text from now on
    again = _judge(policy, watch, MOVED).verdict
    assert again.stopped and again.reason.endswith("; the episode's one Think already ran")
    assert len(thinker.timeouts) == 1


@pytest.mark.parametrize(
    ("answer", "ending"),
    [
        (PeerError("think", "unavailable", "down"), "; Think failed: think unavailable: down"),
        (("", None), "; Think did not parse"),
        (("still lost", (TEXT + 3).reshape(1, -1)), "; after Think still (gmm_fused, knn_vision)"),
    ],
)
def test_think_that_does_not_help_stops(monitors, answer, ending):
    policy = _policy(monitors["plain"], "think", Thinker(answer))
    watch = policy.watch(VIS, TEXT, False, CHUNK)
    judged = _judge(policy, watch, MOVED)
    assert judged.verdict.stopped and judged.verdict.reason.endswith(ending)
    assert judged.verdict.reason.startswith("monitor: monitor alarm (gmm_fused, knn_vision)")
    assert (judged.z_text_think is not None) == (ending.startswith("; after Think"))  # it parsed: kept


def test_think_already_spent_at_the_start_stops(monitors):
    thinker = Thinker(("x", TEXT.reshape(1, -1)))
    policy = _policy(monitors["plain"], "think", thinker)
    watch = policy.watch(VIS, TEXT, thought=True, first_chunk=CHUNK)
    assert _judge(policy, watch, MOVED).verdict.reason.endswith("; the episode's one Think already ran")
    assert thinker.timeouts == []


def test_an_unknown_action_is_refused(monitors):
    with pytest.raises(ValueError, match="^on_alarm: must be one of stop, think, log, got 'panic'$"):
        _policy(monitors["plain"], "panic")
