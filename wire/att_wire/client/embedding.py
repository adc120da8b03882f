"""EmbeddingClient: the backbone's embeddings of observations and texts, and Think."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Unpack

import numpy as np

from att_wire.channel import ChannelSecurity, MiB
from att_wire.client._base import FramePacker, ServiceClient, backbone_info_dict
from att_wire.frames import FrameEncoding
from att_wire.pb import embedding_pb2, embedding_pb2_grpc, tensor_pb2
from att_wire.tensors import from_proto


class EmbeddingClient(ServiceClient):
    """``encoding`` as GatewayClient's: a calibration run embeds the frames a serving gateway would forward."""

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
        self.stub = embedding_pb2_grpc.EmbeddingStub(self.channel)
        self.frames = FramePacker(encoding, self._backbone_info)

    def embed(self, observations: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        """(z_vis (B, Dv), z_text (B, Dt)) float32."""
        request = embedding_pb2.EmbedRequest(observations=[self.frames.to_proto(o) for o in observations])
        r = self.stub.Embed(request, timeout=self.timeout_s)
        n = len(observations)
        return (
            np.array(from_proto(r.z_vis, "z_vis", dtype="float32", shape=(n, None))),
            np.array(from_proto(r.z_text, "z_text", dtype="float32", shape=(n, None))),
        )

    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        r = self.stub.EmbedText(embedding_pb2.EmbedTextRequest(texts=list(texts)), timeout=self.timeout_s)
        return np.array(from_proto(r.z_text, "z_text", dtype="float32", shape=(len(texts), None)))

    def think(self, observation: Mapping[str, Any], max_new_tokens: int = 0) -> dict[str, Any]:
        request = embedding_pb2.ThinkRequest(
            observation=self.frames.to_proto(observation), max_new_tokens=max_new_tokens
        )
        r = self.stub.Think(request, timeout=self.timeout_s)
        z_text = np.array(from_proto(r.z_text, "z_text", dtype="float32", ndim=2)) if r.z_text.data else None
        return {
            "parsed": r.parsed,
            "raw_text": r.raw_text,
            "objects": r.objects,
            "target": r.target,
            "steps": list(r.steps),
            "enriched_instruction": r.enriched_instruction,
            "z_text": z_text,
            "parse_error": r.parse_error,
        }

    def _backbone_info(self) -> tensor_pb2.BackboneInfo:
        return self.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=self.timeout_s)

    def backbone_info(self) -> dict[str, Any]:
        return backbone_info_dict(self._backbone_info())
