"""The Step runner on its own (services/gateway/stepping.py), on a scripted policy: what it asks the policy,
one Step in flight, the episode's state, policy failures, and what a monitor verdict changes."""

from __future__ import annotations

import numpy as np
import pytest

from att_wire.observation import CheckedObservation
from att_wire.pb import tensor_pb2
from detector.constants import Decision
from services.common.peers import Deadline, PeerError
from services.gateway.episodes import Episode, EpisodeState
from services.gateway.errors import EpisodeStateError, PolicyFailure, RTCUnavailable, StepInFlight
from services.gateway.monitoring import JudgedStep, MonitorVerdict
from services.gateway.ports import PolicyChunkRequest, PredictedChunk
from services.gateway.settings import GatewaySettings
from services.gateway.stepping import StepRunner, check_step_request

OBSERVATION = tensor_pb2.Observation(instruction="pick")
FIRST = np.arange(70, dtype=np.float32).reshape(10, 7)
CHUNK = np.ones((10, 7), np.float32)
Z_VIS = np.ones((1, 4), np.float32)
WATCH = object()  # an episode's watch: the runner only hands it to the alarm policy


class Policy:
    def __init__(self, answer: np.ndarray | PeerError = CHUNK):
        self.answer = answer
        self.requests: list[PolicyChunkRequest] = []

    def predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> PredictedChunk:
        self.requests.append(request)
        if isinstance(self.answer, PeerError):
            raise self.answer
        return PredictedChunk(self.answer, Z_VIS if request.want_z_vis else None)


class Alarms:
    """Stands in for the AlarmPolicy: answers ``judged``, keeping what it was given."""

    def __init__(self, judged: JudgedStep):
        self.judged = judged
        self.seen: list[tuple] = []

    def judge(self, watch, observation, z_vis, actions, deadline, *, episode_id, step_index):  # type: ignore[no-untyped-def]
        self.seen.append((z_vis, episode_id, step_index))
        return self.judged


def _verdict(action: str, reason: str) -> MonitorVerdict:
    return MonitorVerdict(("knn_vision",), (3.0,), (1.0,), True, ("knn_vision",), action, reason, 0.5)


def _episode(state: EpisodeState = EpisodeState.ACTING, **fields) -> Episode:
    episode = Episode(
        episode_id="ep-1",
        state=state,
        decision=Decision.ACT,
        initial_decision=Decision.ACT,
        reason="in distribution",
        instruction="pick",
        policy_instruction="pick. Objects: bowl",
        tags={},
        started_at=0.0,
        last_seen=0.0,
        **fields,
    )
    episode.timeline.hand_out(FIRST, 0)  # StartEpisode's chunk
    return episode


def _runner(policy: Policy, alarms: Alarms | None = None) -> StepRunner:
    return StepRunner(
        policy, GatewaySettings(chunk_length=10), action_dim=7, alarms=alarms, clock=lambda: 42.0
    )  # type: ignore[arg-type]


def _step(runner: StepRunner, episode: Episode, instruction: str = "pick", **options):  # type: ignore[no-untyped-def]
    checked = CheckedObservation(frames={}, state=None, instruction=instruction)
    return runner.step(episode, OBSERVATION, checked, Deadline(None), **options)


def test_a_step_asks_the_episodes_instruction_and_hands_the_chunk_out():
    policy, episode = Policy(), _episode()
    result = _step(_runner(policy), episode, timestep=4)
    assert policy.requests == [PolicyChunkRequest("ep-1", OBSERVATION, "pick. Objects: bowl", 10)]
    assert result.actions is CHUNK and result.step_index == 1 and result.actions_from_timestep == 4
    assert result.monitor is None and episode.steps == 1 and episode.last_seen == 42.0
    assert episode.timeline.last_chunk == (CHUNK, 4) and episode.timeline.chunk_before[0] is FIRST
    untimed = _step(_runner(policy), episode)
    assert untimed.actions_from_timestep is None and episode.timeline.last_chunk == (CHUNK, 4)


def test_rtc_sends_the_committed_leftover():
    policy = Policy()
    _step(_runner(policy), _episode(), timestep=4, rtc=True, inference_delay_steps=2)
    prefix = policy.requests[0].rtc
    np.testing.assert_array_equal(prefix.actions, FIRST[4:])
    assert prefix.inference_delay == 2


def test_one_step_in_flight_per_episode():
    episode = _episode()
    episode.timeline.in_flight.acquire()  # another Step of it is with the policy
    try:
        with pytest.raises(StepInFlight) as err:
            _step(_runner(Policy()), episode)
    finally:
        episode.timeline.in_flight.release()
    assert str(err.value) == (
        "episode_id: episode ep-1 already has a Step in flight; at most one at a time per episode "
        "(send the next when its chunk has arrived)"
    )
    assert _step(_runner(Policy()), episode).step_index == 1


@pytest.mark.parametrize(
    ("state", "fields", "message"),
    [
        (
            EpisodeState.ABSTAINED,
            {},
            "episode_id: episode ep-1 abstained (in distribution); it has no actions",
        ),
        (
            EpisodeState.POLICY_FAILED,
            {"policy_failure": "policy unavailable: gone"},
            "episode_id: episode ep-1 ended after a policy failure: policy unavailable: gone",
        ),
        (
            EpisodeState.MONITOR_STOPPED,
            {"steps": 3},
            "episode_id: episode ep-1 was stopped by the monitor at step 3 (in distribution)",
        ),
        (EpisodeState.ENDED, {"outcome": "success"}, "episode_id: episode ep-1 has ended (success)"),
    ],
)
def test_only_an_acting_episode_steps(state, fields, message):
    policy = Policy()
    with pytest.raises(EpisodeStateError) as err:
        _step(_runner(policy), _episode(state, **fields))
    assert str(err.value) == message and policy.requests == []


def test_another_instruction_is_refused():
    with pytest.raises(
        ValueError, match=r"^observation\.instruction: differs from the episode's instruction"
    ):
        _step(_runner(Policy()), _episode(), instruction="place")


def test_what_the_policy_refuses_is_the_callers_error_and_the_episode_goes_on():
    refused = PeerError("policy", "invalid", "INVALID_ARGUMENT: x", remote_detail="observation.state: bad")
    episode = _episode()
    with pytest.raises(ValueError, match=r"^observation\.state: bad$"):
        _step(_runner(Policy(refused)), episode)
    no_rtc = PeerError(
        "policy", "failed", "x", code="FAILED_PRECONDITION", remote_detail="no real-time chunking"
    )
    with pytest.raises(RTCUnavailable, match="^rtc: the policy cannot: no real-time chunking$"):
        _step(_runner(Policy(no_rtc)), episode, timestep=1, rtc=True)
    assert episode.state is EpisodeState.ACTING and episode.steps == 0


@pytest.mark.parametrize(
    "answer",
    [
        PeerError("policy", "unavailable", "gone"),
        PeerError("policy", "failed", "x", code="FAILED_PRECONDITION"),  # without rtc: a failure like any
        np.full((10, 7), np.inf, np.float32),
    ],
)
def test_a_policy_failure_ends_the_episode(answer):
    episode = _episode()
    with pytest.raises(PolicyFailure) as err:
        _step(_runner(Policy(answer)), episode)
    assert str(err.value).endswith("; episode ep-1 is ended (start a new one)")
    assert episode.state is EpisodeState.POLICY_FAILED and episode.policy_failure == str(err.value.error)
    assert episode.last_seen == 42.0


def test_a_watched_step_asks_for_z_vis_and_a_stop_ends_the_episode_without_actions():
    stop = _verdict("stop", "monitor: monitor alarm (knn_vision); on_alarm stop")
    alarms, policy = Alarms(JudgedStep(stop)), Policy()
    episode = _episode(watch=WATCH)
    result = _step(_runner(policy, alarms), episode, timestep=4)
    assert policy.requests[0].want_z_vis and alarms.seen == [(Z_VIS, "ep-1", 1)]
    assert result.actions is None and result.monitor is stop and result.step_index == 1
    assert episode.state is EpisodeState.MONITOR_STOPPED and episode.decision is Decision.ABSTAIN
    assert episode.reason == stop.reason and episode.timeline.last_chunk == (FIRST, 0)


def test_the_alarms_think_is_kept_for_the_episode_store():
    think = _verdict("think", "monitor alarm (knn_vision); after Think the step passes")
    z_think = np.full(3, 5.0, np.float32)
    episode = _episode(watch=WATCH)
    result = _step(_runner(Policy(), Alarms(JudgedStep(think, "pick. Target: bowl", z_think))), episode)
    assert result.actions is CHUNK and episode.state is EpisodeState.ACTING
    assert episode.enriched_instruction == "pick. Target: bowl" and episode.z_text_think is z_think


@pytest.mark.parametrize(
    ("timestep", "rtc", "delay", "message"),
    [
        (-1, False, 0, "timestep: must be >= 0, got -1"),
        (1, True, -1, "inference_delay_steps: must be >= 0, got -1"),
        (1, False, 2, "inference_delay_steps: only with rtc"),
        (None, True, 0, "timestep: is required with rtc (the committed actions are counted from it)"),
    ],
)
def test_bad_step_requests_name_the_field(timestep, rtc, delay, message):
    with pytest.raises(ValueError) as err:
        check_step_request(timestep, rtc, delay)
    assert str(err.value) == message
