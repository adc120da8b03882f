"""The cores' types <-> att.v1 messages that more than one service sends: decisions, the Think trace and the route
verdict (the router's and the gateway's edges), and the backbone's description (the embedding's and the
policy's), one conversion each.

detector.Decision <-> att.v1.Decision:
The wire enum keeps 0 for "unspecified" (ACT=1, THINK=2, ABSTAIN=3); here that is None: no decision was made,
e.g. when scoring was unreachable before the router MLP could classify.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from att_wire.frames import EncoderInput, encoder_input_to_proto
from att_wire.observation import ObservationSpec
from att_wire.pb import router_pb2, tensor_pb2
from att_wire.tensors import from_proto, to_proto
from detector.constants import Decision
from services.common.peers import PeerFailure
from services.common.think import ThinkTrace
from services.common.verdict import RouteVerdict, StageTimings

_TO_PROTO = {
    Decision.ACT: tensor_pb2.DECISION_ACT,
    Decision.THINK: tensor_pb2.DECISION_THINK,
    Decision.ABSTAIN: tensor_pb2.DECISION_ABSTAIN,
}
_FROM_PROTO: dict[int, Decision] = {value: decision for decision, value in _TO_PROTO.items()}


def decision_to_proto(decision: Decision | None) -> tensor_pb2.Decision.ValueType:
    return tensor_pb2.DECISION_UNSPECIFIED if decision is None else _TO_PROTO[decision]


def decision_from_proto(value: int) -> Decision | None:
    """None for DECISION_UNSPECIFIED, and for a value this code does not know."""
    return _FROM_PROTO.get(value)


def floats(array: np.ndarray | None) -> list[float]:
    """A repeated float field's values: the array flattened, [] for None."""
    return [] if array is None else [float(x) for x in np.asarray(array).reshape(-1)]


def float_vector(values: Sequence[float]) -> np.ndarray | None:
    """A repeated float field as a float32 vector, None when empty."""
    return np.array(values, dtype=np.float32) if len(values) else None


def think_trace_to_proto(trace: ThinkTrace) -> router_pb2.ThinkTrace:
    message = router_pb2.ThinkTrace(
        ran=trace.ran,
        parsed=trace.parsed,
        raw_text=trace.raw_text,
        enriched_instruction=trace.enriched_instruction,
        score_vector_before=floats(trace.score_vector_before),
        score_vector_after=floats(trace.score_vector_after),
        probabilities_before=floats(trace.probabilities_before),
        probabilities_after=floats(trace.probabilities_after),
        decision_after=decision_to_proto(trace.decision_after),
        score_vector_after_names=list(trace.score_vector_after_names),
        parse_error=trace.parse_error,
    )
    if trace.z_text_think is not None:
        to_proto(trace.z_text_think, out=message.z_text_think)
    return message


def think_trace_from_proto(message: router_pb2.ThinkTrace, field: str = "think") -> ThinkTrace:
    """Raises TensorError (a ValueError naming ``field``) for a malformed z_text_think."""
    z_text_think = None
    if message.HasField("z_text_think") and message.z_text_think.data:
        z_text_think = from_proto(
            message.z_text_think, f"{field}.z_text_think", dtype="float32", shape=(1, None)
        )
    return ThinkTrace(
        ran=message.ran,
        parsed=message.parsed,
        raw_text=message.raw_text,
        enriched_instruction=message.enriched_instruction,
        parse_error=message.parse_error,
        score_vector_before=float_vector(message.score_vector_before),
        score_vector_after=float_vector(message.score_vector_after),
        score_vector_after_names=tuple(message.score_vector_after_names),
        probabilities_before=float_vector(message.probabilities_before),
        probabilities_after=float_vector(message.probabilities_after),
        decision_after=decision_from_proto(message.decision_after),
        z_text_think=z_text_think,
    )


def timings_to_proto(t: StageTimings) -> tensor_pb2.StageTimings:
    return tensor_pb2.StageTimings(
        embed_seconds=t.embed,
        score_seconds=t.score,
        route_seconds=t.route,
        think_seconds=t.think,
        policy_seconds=t.policy,
        total_seconds=t.total,
    )


def timings_from_proto(message: tensor_pb2.StageTimings) -> StageTimings:
    return StageTimings(
        embed=message.embed_seconds,
        score=message.score_seconds,
        route=message.route_seconds,
        think=message.think_seconds,
        policy=message.policy_seconds,
        total=message.total_seconds,
    )


def route_verdict_to_proto(verdict: RouteVerdict) -> router_pb2.RouteResponse:
    return router_pb2.RouteResponse(
        decision=decision_to_proto(verdict.decision),
        initial_decision=decision_to_proto(verdict.initial_decision),
        score_vector=floats(verdict.score_vector),
        score_vector_names=list(verdict.score_vector_names),
        probabilities=floats(verdict.probabilities),
        detector_scores=floats(verdict.detector_scores),
        detector_names=list(verdict.detector_names),
        think=think_trace_to_proto(verdict.think),
        reason=verdict.reason,
        timings=timings_to_proto(verdict.timings),
        bundle_id=verdict.bundle_id,
        failure=verdict.failure.label if verdict.failure is not None else "",
        observation_needed=verdict.observation_needed,
    )


def _failure_from_proto(text: str) -> PeerFailure | None:
    """The ``failure`` text, "<peer> <kind>" (e.g. "scoring unavailable"), as the failure it names."""
    if not text:
        return None
    peer, _, kind = text.rpartition(" ")
    return PeerFailure(peer or "router", kind)


def route_verdict_from_proto(response: router_pb2.RouteResponse) -> RouteVerdict:
    """Raises TensorError (a ValueError naming the field) for a malformed Think trace."""
    return RouteVerdict(
        decision=decision_from_proto(response.decision),
        initial_decision=decision_from_proto(response.initial_decision),
        reason=response.reason,
        bundle_id=response.bundle_id,
        score_vector=float_vector(response.score_vector),
        score_vector_names=tuple(response.score_vector_names),
        probabilities=float_vector(response.probabilities),
        detector_scores=float_vector(response.detector_scores),
        detector_names=tuple(response.detector_names),
        think=think_trace_from_proto(response.think),
        timings=timings_from_proto(response.timings),
        failure=_failure_from_proto(response.failure),
        observation_needed=response.observation_needed,
    )


class DescribesBackbone(Protocol):
    """What the embedding service's backbone and every policy backend say about themselves (read-only)."""

    @property
    def backbone_id(self) -> str: ...

    @property
    def vision_dim(self) -> int: ...

    @property
    def text_dim(self) -> int: ...

    @property
    def cameras(self) -> Sequence[str]: ...

    @property
    def state_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def image_height(self) -> int: ...

    @property
    def image_width(self) -> int: ...

    @property
    def camera_inputs(self) -> Sequence[EncoderInput]: ...


def backbone_info_to_proto(info: DescribesBackbone) -> tensor_pb2.BackboneInfo:
    msg = tensor_pb2.BackboneInfo(
        backbone_id=info.backbone_id,
        vision_dim=info.vision_dim,
        text_dim=info.text_dim,
        cameras=list(info.cameras),
        state_dim=info.state_dim,
        action_dim=info.action_dim,
        image_height=info.image_height,
        image_width=info.image_width,
    )
    for entry in info.camera_inputs:
        encoder_input_to_proto(entry, msg.camera_inputs.add())
    return msg


def observation_spec(
    info: DescribesBackbone, max_instruction_chars: int, require_state: bool
) -> ObservationSpec:
    """What a service using the backbone's pixels accepts: its cameras at their size, or resized at the client to
    their encoder input; the state where ``require_state`` and the backbone has one."""
    return ObservationSpec(
        cameras=tuple(info.cameras),
        image_shape=(info.image_height, info.image_width) if info.image_height else None,
        encoder_inputs=tuple(info.camera_inputs),
        state_dim=info.state_dim or None,
        require_state=require_state and info.state_dim > 0,
        max_instruction_chars=max_instruction_chars,
    )
