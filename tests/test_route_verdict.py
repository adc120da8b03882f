"""The route verdict, the one type of the router's answer: the router core makes it, the gateway reads it in
process or from the wire; one conversion each way (services/common/messages.py)."""

from __future__ import annotations

import numpy as np
import pytest

from att_wire.pb import router_pb2
from detector.constants import Decision
from services.common.messages import route_verdict_from_proto, route_verdict_to_proto
from services.common.peers import PeerFailure
from services.common.think import ThinkTrace
from services.common.verdict import RouteVerdict, StageTimings


def _full_verdict() -> RouteVerdict:
    return RouteVerdict(
        decision=Decision.ABSTAIN,
        initial_decision=Decision.THINK,
        reason="Think failed, abstaining: think unavailable: down",
        bundle_id="bundle-7",
        score_vector=np.array([0.5, 1.25], np.float32),
        score_vector_names=("gmm_fused", "knn_vision"),
        probabilities=np.array([0.25, 0.5, 0.25], np.float32),
        detector_scores=np.array([1.0, 2.0, 3.0, 4.0], np.float32),
        detector_names=("a", "b", "c", "d"),
        think=ThinkTrace(
            ran=True,
            parsed=True,
            raw_text="Objects: bowl",
            enriched_instruction="pick the bowl. Objects: bowl",
            score_vector_before=np.array([0.5, 1.25], np.float32),
            score_vector_after=np.array([0.25], np.float32),
            score_vector_after_names=("gmm_fused",),
            probabilities_before=np.array([0.25, 0.5, 0.25], np.float32),
            probabilities_after=np.array([0.5, 0.25, 0.25], np.float32),
            decision_after=Decision.ABSTAIN,
            z_text_think=np.arange(6, dtype=np.float32).reshape(1, 6),
        ),
        timings=StageTimings(score=0.5, route=0.25, think=2.0, total=3.0),
        failure=PeerFailure("think", "unavailable"),
        observation_needed=False,
    )


def _assert_same(a: RouteVerdict, b: RouteVerdict) -> None:
    for name in (
        "decision",
        "initial_decision",
        "reason",
        "bundle_id",
        "score_vector_names",
        "detector_names",
    ):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("score_vector", "probabilities", "detector_scores"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (a.timings, a.failure, a.observation_needed) == (b.timings, b.failure, b.observation_needed)
    for name in (
        "ran",
        "parsed",
        "raw_text",
        "enriched_instruction",
        "score_vector_after_names",
        "decision_after",
    ):
        assert getattr(a.think, name) == getattr(b.think, name), name
    for name in (
        "score_vector_before",
        "score_vector_after",
        "probabilities_before",
        "probabilities_after",
        "z_text_think",
    ):
        np.testing.assert_array_equal(getattr(a.think, name), getattr(b.think, name))


def test_a_verdict_comes_back_from_the_wire_as_it_went():
    verdict = _full_verdict()
    wire = router_pb2.RouteResponse.FromString(route_verdict_to_proto(verdict).SerializeToString())
    assert wire.failure == "think unavailable" and wire.timings.think_seconds == 2.0
    _assert_same(route_verdict_from_proto(wire), verdict)


def test_an_empty_verdict_keeps_its_nones():
    verdict = RouteVerdict(decision=None, initial_decision=None, reason="nothing", observation_needed=True)
    back = route_verdict_from_proto(route_verdict_to_proto(verdict))
    assert back.decision is None and back.initial_decision is None and back.failure is None
    assert back.score_vector is None and back.probabilities is None and back.think.z_text_think is None
    assert back.observation_needed and back.timings == StageTimings()


@pytest.mark.parametrize(
    ("text", "failure"),
    [
        ("scoring unavailable", PeerFailure("scoring", "unavailable")),
        ("deadline", PeerFailure("router", "deadline")),
    ],
)
def test_the_failure_text_names_the_peer_or_the_router(text, failure):
    assert route_verdict_from_proto(router_pb2.RouteResponse(failure=text)).failure == failure
