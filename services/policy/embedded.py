"""The policy hosted inside the embedding service's process on the same backbone (``serve_policy``).

One model serves both att.v1.Embedding and att.v1.Policy, so the first chunk of an episode reuses the vision
pass of its Embed. This is the policy package's one entry point for other services: they get its servicer
without importing its server module.
"""

from __future__ import annotations

from dataclasses import dataclass

import grpc
from prometheus_client import CollectorRegistry

from att_wire.pb import policy_pb2_grpc
from backbone import Backbone
from services.common.batching import BatchingConfig
from services.common.observations import ObservationMetrics
from services.policy.backend import LerobotPolicyBackend
from services.policy.server import PolicyServicer, policy_core


@dataclass(frozen=True)
class EmbeddedPolicy:
    servicer: PolicyServicer

    def register(self, server: grpc.Server) -> None:
        policy_pb2_grpc.add_PolicyServicer_to_server(self.servicer, server)


def embedded_policy(
    backbone: Backbone,
    chunk_length: int | None,
    max_instruction_chars: int,
    registry: CollectorRegistry,
    batching: BatchingConfig | None = None,
    observation_metrics: ObservationMetrics | None = None,
) -> EmbeddedPolicy:
    """The lerobot policy of ``backbone`` (``chunk_length`` actions per chunk; None = the checkpoint's own),
    batching concurrent chunks as ``batching`` says (off when None); ``observation_metrics``: the embedding
    servicer's, in the same ``registry``."""
    backend = LerobotPolicyBackend(backbone, chunk_length)
    core = policy_core(backend, batching, registry)
    return EmbeddedPolicy(PolicyServicer(core, max_instruction_chars, registry, observation_metrics))
