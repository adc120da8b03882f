"""What every service's client shares: the channel and its deadline, and the messages several services send."""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import grpc
import numpy as np

from att_wire.channel import MiB, create_channel
from att_wire.frames import EncoderInput, FrameEncoding, client_sizes, encoder_inputs_from_proto
from att_wire.observation import observation_dict_to_proto
from att_wire.pb import router_pb2, tensor_pb2
from att_wire.services import IDEMPOTENT
from att_wire.tensors import from_proto


def decision_name(decision: int) -> str:
    """The proto enum's own name without its prefix: "act", "think", "abstain" or "unspecified"."""
    try:
        return (
            tensor_pb2.Decision.Name(tensor_pb2.Decision.ValueType(decision))
            .removeprefix("DECISION_")
            .lower()
        )
    except ValueError:  # a value this version of the wire does not know
        return "unspecified"


def timings_dict(t: tensor_pb2.StageTimings) -> dict[str, float]:
    return {
        "embed": t.embed_seconds,
        "score": t.score_seconds,
        "route": t.route_seconds,
        "think": t.think_seconds,
        "policy": t.policy_seconds,
        "total": t.total_seconds,
    }


def backbone_info_dict(info: tensor_pb2.BackboneInfo) -> dict[str, Any]:
    return {
        "backbone_id": info.backbone_id,
        "vision_dim": info.vision_dim,
        "text_dim": info.text_dim,
        "cameras": tuple(info.cameras),
        "state_dim": info.state_dim,
        "action_dim": info.action_dim,
        "image_height": info.image_height,
        "image_width": info.image_width,
    }


def think_trace_dict(t: router_pb2.ThinkTrace) -> dict[str, Any] | None:
    """A ThinkTrace as a dict, None when Think did not run."""
    if not t.ran:
        return None
    return {
        "ran": True,
        "parsed": t.parsed,
        "raw_text": t.raw_text,
        "parse_error": t.parse_error,
        "enriched_instruction": t.enriched_instruction,
        "decision_after": decision_name(t.decision_after),
        "score_vector_before": np.array(t.score_vector_before, np.float32),
        "score_vector_after": np.array(t.score_vector_after, np.float32),
        "score_vector_after_names": tuple(t.score_vector_after_names),
        "probabilities_before": np.array(t.probabilities_before, np.float32),
        "probabilities_after": np.array(t.probabilities_after, np.float32),
        "z_text_think": (
            np.array(from_proto(t.z_text_think, "think.z_text_think", dtype="float32", ndim=2))
            if t.HasField("z_text_think") and t.z_text_think.data
            else None
        ),
    }


_Client = TypeVar("_Client", bound="ServiceClient")


class FramePacker:
    """Observations as a client puts them on the wire: frames in ``encoding`` (raw when None) and, with its
    ``resize_at_client``, each first resized to the size the service's backbone feeds its vision encoder. That
    size comes from ``backbone_info`` (the service's GetBackboneInfo, under the client's deadline), asked once,
    at the first observation sent; a backbone that says none (or a server without GetBackboneInfo) gets its
    frames as they are."""

    def __init__(
        self, encoding: FrameEncoding | None, backbone_info: Callable[[], tensor_pb2.BackboneInfo]
    ) -> None:
        self.encoding = encoding
        self._backbone_info = backbone_info
        self._inputs: dict[str, EncoderInput] | None = None
        self._lock = threading.Lock()

    def encoder_inputs(self) -> dict[str, EncoderInput]:
        """Per camera, what the backbone resizes its frames to (empty without resize_at_client)."""
        if self.encoding is None or not self.encoding.resize_at_client:
            return {}
        with self._lock:  # one GetBackboneInfo however many threads send their first observation at once
            if self._inputs is None:
                try:
                    self._inputs = encoder_inputs_from_proto(self._backbone_info())
                except grpc.RpcError as exc:
                    if exc.code() != grpc.StatusCode.UNIMPLEMENTED:
                        raise  # asked again with the next observation
                    self._inputs = {}  # a server without GetBackboneInfo says no size either
            return self._inputs

    def sizes(self, images: Mapping[str, np.ndarray]) -> dict[str, tuple[int, int] | None]:
        """Per camera, the size its frame is resized to before encoding (None: sent at its own size)."""
        return client_sizes(self.encoder_inputs(), images)

    def to_proto(self, observation: Mapping[str, Any]) -> tensor_pb2.Observation:
        sizes = {c: s for c, s in self.sizes(observation["images"]).items() if s is not None}
        return observation_dict_to_proto(observation, encoding=self.encoding, sizes=sizes)


class ServiceClient:
    """A channel to one service with a deadline of ``timeout_s`` on every call. The channel retries UNAVAILABLE
    for the idempotent methods of att_wire.services.IDEMPOTENT only. ``tls_ca`` / ``tls_cert`` / ``tls_key`` (PEM
    file paths) and ``token`` as in att_wire.channel.create_channel."""

    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 30.0,
        max_message_bytes: int = 16 * MiB,
        tls_ca: str | Path | None = None,
        tls_cert: str | Path | None = None,
        tls_key: str | Path | None = None,
        token: str | None = None,
    ):
        if timeout_s <= 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s}")
        self.target = target
        self.timeout_s = timeout_s
        self.channel = create_channel(
            target,
            idempotent=IDEMPOTENT,
            max_message_bytes=max_message_bytes,
            tls_ca=tls_ca,
            tls_cert=tls_cert,
            tls_key=tls_key,
            token=token,
        )

    def wait_until_ready(self, timeout_s: float = 30.0) -> None:
        """Blocks until the channel connects (raises grpc.FutureTimeoutError otherwise)."""
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self: _Client) -> _Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
