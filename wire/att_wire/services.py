"""The five att.v1 services' full names, and the one table of their idempotent methods.

Channels between services, and those of att_wire.client, retry UNAVAILABLE only for the methods listed in
``IDEMPOTENT`` (see att_wire/channel.py): calls with no side effects, or whose repetition changes nothing (Reset
of an episode). StartEpisode / Step / EndEpisode (open, advance, record an episode), Route / ContinueRoute (Think
once, claims the episode), Think (expensive, may sample), PredictChunk (advances the policy's per-episode state)
and ReloadBundle are never retried.
"""

from __future__ import annotations

from typing import Any

from att_wire.pb import embedding_pb2, gateway_pb2, policy_pb2, router_pb2, scoring_pb2


def service_full_name(pb2_module: Any, service: str) -> str:
    """'att.v1.Scoring' from a generated module and a service name, for health and reflection."""
    return pb2_module.DESCRIPTOR.services_by_name[service].full_name


GATEWAY_SERVICE = service_full_name(gateway_pb2, "Gateway")
EMBEDDING_SERVICE = service_full_name(embedding_pb2, "Embedding")
SCORING_SERVICE = service_full_name(scoring_pb2, "Scoring")
ROUTER_SERVICE = service_full_name(router_pb2, "Router")
POLICY_SERVICE = service_full_name(policy_pb2, "Policy")

# Service name by role, as `att stack` and the benchmarks name the five processes.
SERVICE_BY_ROLE = {
    "gateway": GATEWAY_SERVICE,
    "embedding": EMBEDDING_SERVICE,
    "scoring": SCORING_SERVICE,
    "router": ROUTER_SERVICE,
    "policy": POLICY_SERVICE,
}

IDEMPOTENT: tuple[tuple[str, str], ...] = (
    (GATEWAY_SERVICE, "GetBackboneInfo"),
    (EMBEDDING_SERVICE, "Embed"),
    (EMBEDDING_SERVICE, "EmbedText"),
    (EMBEDDING_SERVICE, "GetBackboneInfo"),
    (SCORING_SERVICE, "Score"),
    (SCORING_SERVICE, "GetBundleInfo"),
    (ROUTER_SERVICE, "Classify"),
    (ROUTER_SERVICE, "GetBundleInfo"),
    (POLICY_SERVICE, "Reset"),
    (POLICY_SERVICE, "GetBackboneInfo"),
)
