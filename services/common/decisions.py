"""detector.Decision <-> att.v1.Decision, the one conversion between them (router and gateway servicer edges).

The wire enum keeps 0 for "unspecified" (ACT=1, THINK=2, ABSTAIN=3); here that is None: no decision was made,
e.g. when scoring was unreachable before the router MLP could classify.
"""

from __future__ import annotations

from att_wire.pb import tensor_pb2
from detector.constants import Decision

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
