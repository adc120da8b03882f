"""The StartEpisode pipeline on its own (services/gateway/starting.py), on scripted peers: Embed -> Route ->
Think via ContinueRoute -> first chunk, speculative or not, the fail-safe, shadow mode."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from att_wire.observation import CheckedObservation
from att_wire.pb import tensor_pb2
from detector.constants import Decision
from services.common.bundles import NoBundle
from services.common.peers import Deadline, PeerError, PeerFailure
from services.common.think import ThinkTrace
from services.common.verdict import RouteVerdict, StageTimings
from services.gateway.episodes import EpisodeState
from services.gateway.errors import DownstreamFailure
from services.gateway.ports import PolicyChunkRequest, PredictedChunk
from services.gateway.settings import GatewaySettings
from services.gateway.starting import (
    StartPipeline,
    StartRequest,
    check_tags,
    opened_episode,
)

OBSERVATION = tensor_pb2.Observation(instruction="pick")
Z_VIS, Z_TEXT = np.ones((1, 4), np.float32), np.full((1, 3), 2.0, np.float32)
CHUNK = np.zeros((10, 7), np.float32)
ENRICHED = "pick. Objects: bowl"
ACT = RouteVerdict(
    Decision.ACT,
    Decision.ACT,
    "in distribution: Act",
    "b1",
    timings=StageTimings(score=1.0, route=2.0, think=0.0, total=3.0),
)
ABSTAIN = RouteVerdict(Decision.ABSTAIN, Decision.ABSTAIN, "out of distribution: Abstain", "b1")
THINK_FIRST = RouteVerdict(
    Decision.THINK,
    Decision.THINK,
    "Think",
    "b1",
    timings=StageTimings(score=1.0, route=2.0, think=0.0, total=3.0),
    observation_needed=True,
)
THOUGHT_ACT = RouteVerdict(
    Decision.ACT,
    Decision.THINK,
    "Think resolved to Act",
    "b1",
    think=ThinkTrace(ran=True, parsed=True, enriched_instruction=ENRICHED, z_text_think=Z_TEXT + 1),
    timings=StageTimings(score=0.0, route=4.0, think=5.0, total=6.0),
)


class Embedder:
    def __init__(self, error: PeerError | None = None):
        self.error = error
        self.calls = 0

    def embed(self, observation, episode_id, timeout_s):  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.error is not None:
            raise self.error
        return Z_VIS, Z_TEXT, "synthetic"

    def start_embed(self, observation, episode_id, timeout_s):  # type: ignore[no-untyped-def]
        embedder = self

        class Pending:
            started = 0.0

            def result(self):  # type: ignore[no-untyped-def]
                return embedder.embed(observation, episode_id, timeout_s)

        return Pending()

    def think(self, observation, timeout_s):  # type: ignore[no-untyped-def]
        raise AssertionError("StartEpisode's Think is the router's")


class Router:
    def __init__(self, first: RouteVerdict | PeerError, second: RouteVerdict | None = None):
        self.first, self.second = first, second
        self.continued: list[tensor_pb2.Observation] = []

    def route(self, episode_id, z_vis, z_text, timeout_s):  # type: ignore[no-untyped-def]
        if isinstance(self.first, PeerError):
            raise self.first
        return self.first

    def continue_route(self, episode_id, observation, timeout_s):  # type: ignore[no-untyped-def]
        self.continued.append(observation)
        return self.second


class Pending:
    """A speculative PredictChunk, answered (or failed) at once."""

    def __init__(self, request: PolicyChunkRequest, answer: np.ndarray | PeerError):
        self.request, self.answer = request, answer
        self.cancelled = self.discarded = False

    def result(self) -> PredictedChunk:
        if isinstance(self.answer, PeerError):
            raise self.answer
        return PredictedChunk(self.answer)

    def seconds(self) -> float:
        return 0.25

    def cancel(self) -> None:
        self.cancelled = True

    def discard(self, reset_timeout_s: float) -> None:
        self.discarded = True


class Policy:
    def __init__(self, answer: np.ndarray | PeerError = CHUNK, speculative: np.ndarray | PeerError = CHUNK):
        self.answer, self.speculative_answer = answer, speculative
        self.requests: list[PolicyChunkRequest] = []
        self.pending: list[Pending] = []
        self.resets: list[str] = []
        self.background_resets: list[str] = []

    def predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> PredictedChunk:
        self.requests.append(request)
        if isinstance(self.answer, PeerError):
            raise self.answer
        return PredictedChunk(self.answer)

    def start_predict_chunk(self, request: PolicyChunkRequest, timeout_s: float) -> Pending:
        self.pending.append(Pending(request, self.speculative_answer))
        return self.pending[-1]

    def reset(self, episode_id: str, timeout_s: float) -> None:
        self.resets.append(episode_id)

    def reset_in_background(self, episode_id: str, timeout_s: float) -> None:
        self.background_resets.append(episode_id)


class Shadow:
    bundle_id = "candidate"

    def __init__(self, fail: bool = False):
        self.fail = fail
        self.seen: list[tuple] = []

    def set(self, name: str) -> str:
        return name

    def observe(self, episode_id, z_vis, z_text, served_bundle_id, served):  # type: ignore[no-untyped-def]
        self.seen.append((episode_id, served_bundle_id, served))
        if self.fail:
            raise RuntimeError("shadow bundle broke")
        return Decision.ABSTAIN


def _request(instruction: str = "pick") -> StartRequest:
    checked = CheckedObservation(frames={}, state=None, instruction=instruction)
    return StartRequest("ep-1", OBSERVATION, checked, {}, Deadline(None), started=0.0, owner="robot")


def _run(
    router: Router, policy: Policy | None = None, embedder: Embedder | None = None, shadow=None, **settings
):  # type: ignore[no-untyped-def]
    policy = policy or Policy()
    pipeline = StartPipeline(
        embedder or Embedder(),
        router,
        policy,
        GatewaySettings(**{"chunk_length": 10, **settings}),
        action_dim=7,
        shadow=shadow,
    )
    return pipeline.run(_request()), policy


def test_act_asks_the_first_chunk_with_the_robots_instruction():
    progress, policy = _run(Router(ACT))
    assert progress.decision is Decision.ACT and progress.first_chunk is CHUNK
    assert progress.reason == "in distribution: Act" and progress.speculation == ""
    (asked,) = policy.requests
    assert asked == PolicyChunkRequest("ep-1", OBSERVATION, "pick", 10)
    assert (progress.timings.score, progress.timings.route) == (1.0, 2.0)


def test_think_continues_with_the_observation_and_acts_on_the_enriched_instruction():
    router = Router(THINK_FIRST, THOUGHT_ACT)
    progress, policy = _run(router)
    assert router.continued == [OBSERVATION]
    assert progress.decision is Decision.ACT and progress.initial_decision is Decision.THINK
    assert policy.requests[0].instruction == ENRICHED
    # One verdict for both phases: phase 1's score, both phases' routing and totals.
    assert progress.verdict.timings == StageTimings(score=1.0, route=6.0, think=5.0, total=9.0)
    assert (progress.timings.score, progress.timings.route, progress.timings.think) == (1.0, 6.0, 5.0)
    _, policy = _run(Router(THINK_FIRST, THOUGHT_ACT), act_with_enriched_instruction=False)
    assert policy.requests[0].instruction == "pick"


def test_an_unreachable_embedding_abstains_or_fails_the_call():
    down = PeerError("embedding", "unavailable", "connection refused")
    progress, policy = _run(Router(ACT), embedder=Embedder(down))
    assert progress.decision is Decision.ABSTAIN and progress.verdict is None and policy.requests == []
    assert progress.reason == "no evidence, abstaining: embedding unavailable: connection refused"
    assert progress.failure == PeerFailure("embedding", "unavailable")
    with pytest.raises(DownstreamFailure, match="embedding unavailable"):
        _run(Router(ACT), embedder=Embedder(down), on_downstream_failure="error")


def test_an_observation_the_embedding_refuses_is_the_callers_error():
    refused = PeerError(
        "embedding", "invalid", "INVALID_ARGUMENT: x", remote_detail="observation.images: bad"
    )
    with pytest.raises(ValueError, match=r"^observation\.images: bad$"):
        _run(Router(ACT), embedder=Embedder(refused))


def test_a_router_without_a_bundle_refuses_the_start_with_its_message():
    detail = str(NoBundle())
    with pytest.raises(NoBundle) as err:
        _run(Router(PeerError("router", "failed", detail, code="FAILED_PRECONDITION")))
    assert str(err.value) == detail


def test_the_routers_own_failure_is_a_downstream_failure():
    failed = RouteVerdict(
        Decision.ABSTAIN,
        None,
        "no evidence: scoring unavailable: down",
        "b1",
        failure=PeerFailure("scoring", "unavailable"),
    )
    progress, _ = _run(Router(failed))
    assert progress.failure == PeerFailure("scoring", "unavailable") and progress.decision is Decision.ABSTAIN
    with pytest.raises(DownstreamFailure) as err:
        _run(Router(failed), on_downstream_failure="error")
    assert err.value.error.kind == "unavailable" and err.value.error.peer == "scoring"
    mismatch = replace(failed, failure=PeerFailure("bundle", "mismatch"))
    with pytest.raises(DownstreamFailure) as err:
        _run(Router(mismatch), on_downstream_failure="error")
    assert err.value.error.kind == "failed"


@pytest.mark.parametrize(("decision", "said"), [(Decision.THINK, "think"), (None, "unspecified")])
def test_anything_but_act_or_abstain_abstains(decision, said):
    progress, policy = _run(Router(RouteVerdict(decision, Decision.THINK, "?", "b1")))
    assert progress.decision is Decision.ABSTAIN and progress.reason == f"router answered {said}, abstaining"
    assert policy.requests == []


@pytest.mark.parametrize(
    ("answer", "why"),
    [
        (PeerError("policy", "deadline", "too slow"), "policy deadline: too slow"),
        (np.full((10, 7), np.nan, np.float32), "policy failed: returned NaN or Inf actions"),
        (np.zeros((10, 6), np.float32), "policy failed: returned 6-dim actions, expected 7"),
    ],
)
def test_a_first_chunk_that_fails_abstains(answer, why):
    progress, _ = _run(Router(ACT), Policy(answer))
    assert progress.decision is Decision.ABSTAIN and progress.first_chunk is None
    assert progress.reason == f"policy failed on the first chunk, abstaining: {why}"


def test_the_speculative_chunk_is_used_on_act_for_the_same_instruction():
    progress, policy = _run(Router(ACT), speculative_first_chunk=True)
    (pending,) = policy.pending
    assert pending.request == PolicyChunkRequest("ep-1", OBSERVATION, "pick", 10)
    assert progress.speculation == "used" and progress.first_chunk is CHUNK and policy.requests == []
    assert progress.timings.policy == 0.25 and not pending.discarded


def test_the_speculative_chunk_is_discarded_on_abstain():
    progress, policy = _run(Router(ABSTAIN), speculative_first_chunk=True)
    assert (
        progress.speculation == "discarded" and policy.pending[0].discarded and progress.first_chunk is None
    )


def test_after_think_changed_the_instruction_the_episode_is_reset_and_asked_again():
    progress, policy = _run(Router(THINK_FIRST, THOUGHT_ACT), speculative_first_chunk=True)
    assert policy.pending[0].cancelled and policy.resets == ["ep-1"]
    assert [r.instruction for r in policy.requests] == [ENRICHED] and progress.first_chunk is CHUNK


def test_a_speculative_chunk_that_failed_releases_the_policys_episode():
    policy = Policy(speculative=PeerError("policy", "unavailable", "gone"))
    progress, _ = _run(Router(ACT), policy, speculative_first_chunk=True)
    assert progress.decision is Decision.ABSTAIN and progress.speculation == "discarded"
    assert policy.background_resets == ["ep-1"]


def test_the_speculative_chunk_is_discarded_when_the_start_fails():
    refused = PeerError("embedding", "invalid", "bad", remote_detail="observation: bad")
    policy = Policy()
    with pytest.raises(ValueError):
        _run(Router(ACT), policy, Embedder(refused), speculative_first_chunk=True)
    assert policy.pending[0].discarded


def test_shadow_mode_sees_the_first_decision_and_never_changes_the_episode():
    shadow = Shadow()
    progress, _ = _run(Router(ACT), shadow=shadow)
    assert shadow.seen == [("ep-1", "b1", Decision.ACT)] and progress.decision is Decision.ACT
    broken = Shadow(fail=True)
    assert _run(Router(ACT), shadow=broken)[0].decision is Decision.ACT
    failed = replace(ABSTAIN, failure=PeerFailure("scoring", "deadline"))
    quiet = Shadow()
    _run(Router(failed), shadow=quiet)
    assert quiet.seen == []  # no evidence was scored: nothing to compare


def test_the_opened_episode_keeps_one_dimensional_embeddings():
    request = _request()
    progress, _ = _run(Router(THINK_FIRST, THOUGHT_ACT))
    episode = opened_episode(request, progress, started_at=1000.0, now=5.0)
    assert episode.state is EpisodeState.ACTING and episode.policy_instruction == ENRICHED
    assert episode.z_vis.shape == (4,) and episode.z_text.shape == (3,) and episode.z_text_think.shape == (3,)
    assert (episode.bundle_id, episode.backbone_id, episode.owner) == ("b1", "synthetic", "robot")
    abstained, _ = _run(Router(ABSTAIN))
    assert opened_episode(request, abstained, 0.0, 0.0).state is EpisodeState.ABSTAINED


def test_tags_are_bounded():
    assert check_tags({"suite": "spatial"}) == {"suite": "spatial"}
    with pytest.raises(ValueError, match="^tags: at most 64 tags, got 65$"):
        check_tags({str(i): "" for i in range(65)})
    with pytest.raises(ValueError, match="keys must be 1-256 characters"):
        check_tags({"": "x"})
