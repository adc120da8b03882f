"""PolicyClient: a policy service called directly, without routing."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Unpack

import numpy as np

from att_wire.channel import ChannelSecurity, MiB
from att_wire.client._base import FramePacker, ServiceClient, backbone_info_dict
from att_wire.frames import FrameEncoding
from att_wire.pb import policy_pb2, policy_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto


class PolicyClient(ServiceClient):
    """Direct access to a policy service (e.g. for baselines that never route); ``encoding`` as GatewayClient's,
    so a baseline's frames travel as a routed episode's do."""

    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 30.0,
        encoding: FrameEncoding | None = None,
        max_message_bytes: int = 16 * MiB,
        **security: Unpack[ChannelSecurity],
    ):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes, **security)
        self.stub = policy_pb2_grpc.PolicyStub(self.channel)
        self.frames = FramePacker(encoding, self._backbone_info)

    def reset(self, episode_id: str) -> None:
        self.stub.Reset(policy_pb2.ResetRequest(episode_id=episode_id), timeout=self.timeout_s)

    def predict_chunk(
        self, episode_id: str, observation: Mapping[str, Any], chunk_length: int = 0
    ) -> np.ndarray:
        request = policy_pb2.PredictChunkRequest(
            episode_id=episode_id,
            observation=self.frames.to_proto(observation),
            chunk_length=chunk_length,
        )
        response = self.stub.PredictChunk(request, timeout=self.timeout_s)
        return np.array(from_proto(response.actions, "actions", dtype="float32", ndim=2, finite=True))

    def _backbone_info(self) -> tensor_pb2.BackboneInfo:
        return self.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=self.timeout_s)

    def backbone_info(self) -> dict[str, Any]:
        return backbone_info_dict(self._backbone_info())
