"""The router's adapters of its two peers over gRPC: scoring (Score) and the embedding service (Think).

They implement ``services.router.core.ScoringPeer`` and ``ThinkingPeer``: wire messages in, the core's own
types out, RpcErrors as PeerErrors.
"""

from __future__ import annotations

import grpc
import numpy as np

from att_wire.pb import embedding_pb2, embedding_pb2_grpc, scoring_pb2, scoring_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto, to_proto
from services.common.grpc_peers import call_reconnecting
from services.common.peers import PeerError
from services.router.core import ThinkOutput
from services.scoring.core import ScoreResult


class GrpcScoringPeer:
    def __init__(self, channel: grpc.Channel):
        self.channel = channel
        self.stub = scoring_pb2_grpc.ScoringStub(channel)

    def score(self, z_vis: np.ndarray, z_text: np.ndarray, timeout_s: float) -> ScoreResult:
        request = scoring_pb2.ScoreRequest(z_vis=to_proto(z_vis), z_text=to_proto(z_text))
        response = call_reconnecting(
            self.channel, "scoring", timeout_s, lambda t: self.stub.Score(request, timeout=t)
        )
        n = z_vis.shape[0]
        try:
            det = from_proto(
                response.detector_scores, "detector_scores", dtype="float32", shape=(n, None), finite=True
            )
            u = from_proto(
                response.score_vector, "score_vector", dtype="float32", shape=(n, None), finite=True
            )
        except ValueError as exc:
            raise PeerError("scoring", "failed", f"malformed response: {exc}") from None
        return ScoreResult(
            det, tuple(response.detector_names), u, tuple(response.score_vector_names), response.bundle_id
        )


class GrpcThinkingPeer:
    def __init__(self, channel: grpc.Channel, max_new_tokens: int = 0):
        self.channel = channel
        self.stub = embedding_pb2_grpc.EmbeddingStub(channel)
        self.max_new_tokens = max_new_tokens

    def think(self, observation: tensor_pb2.Observation, timeout_s: float) -> ThinkOutput:
        request = embedding_pb2.ThinkRequest(observation=observation, max_new_tokens=self.max_new_tokens)
        response = call_reconnecting(
            self.channel, "think", timeout_s, lambda t: self.stub.Think(request, timeout=t)
        )
        z_text = None
        if response.parsed and response.HasField("z_text"):
            try:
                z_text = from_proto(response.z_text, "z_text", dtype="float32", shape=(1, None), finite=True)
            except ValueError as exc:
                raise PeerError("think", "failed", f"malformed response: {exc}") from None
        return ThinkOutput(
            parsed=response.parsed,
            raw_text=response.raw_text,
            enriched_instruction=response.enriched_instruction,
            z_text=z_text,
            parse_error=response.parse_error,
        )
