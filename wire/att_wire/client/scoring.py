"""ScoringClient: detector scores and score vectors of embeddings, and the calibration bundle behind them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Unpack

import numpy as np

from att_wire.channel import ChannelSecurity, MiB
from att_wire.client._base import ServiceClient
from att_wire.pb import scoring_pb2, scoring_pb2_grpc
from att_wire.tensors import TensorError, from_proto, to_proto


@dataclass(frozen=True)
class BundleInfo:
    """The calibration bundle a scoring or router service serves."""

    bundle_id: str
    path: str
    config: str
    backbone_id: str
    vision_dim: int
    text_dim: int
    manifest: dict[str, Any]


def bundle_info_from_proto(info: scoring_pb2.BundleInfo) -> BundleInfo:
    try:
        manifest = json.loads(info.manifest_json) if info.manifest_json else {}
    except json.JSONDecodeError as exc:
        raise TensorError("manifest_json", f"not JSON ({exc.msg})") from None
    return BundleInfo(
        bundle_id=info.bundle_id,
        path=info.path,
        config=info.config,
        backbone_id=info.backbone_id,
        vision_dim=info.vision_dim,
        text_dim=info.text_dim,
        manifest=manifest,
    )


@dataclass
class Scores:
    """Score's answer for a batch of B embeddings."""

    detector_scores: np.ndarray  # float32 (B, 4), named by detector_names (paper Eq. 4)
    detector_names: tuple[str, ...]
    score_vector: np.ndarray  # float32 (B, k): the router MLP's input, named by score_vector_names
    score_vector_names: tuple[str, ...]
    bundle_id: str


class ScoringClient(ServiceClient):
    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 30.0,
        max_message_bytes: int = 16 * MiB,
        **security: Unpack[ChannelSecurity],
    ):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes, **security)
        self.stub = scoring_pb2_grpc.ScoringStub(self.channel)

    def score(self, z_vis: np.ndarray, z_text: np.ndarray) -> Scores:
        """Scores of z_vis (B, Dv) and z_text (B, Dt), sent as float32."""
        z_vis, z_text = np.asarray(z_vis, np.float32), np.asarray(z_text, np.float32)
        request = scoring_pb2.ScoreRequest(z_vis=to_proto(z_vis), z_text=to_proto(z_text))
        r = self.stub.Score(request, timeout=self.timeout_s)
        n = int(z_vis.shape[0]) if z_vis.ndim else None
        return Scores(
            detector_scores=np.array(
                from_proto(r.detector_scores, "detector_scores", dtype="float32", shape=(n, None))
            ),
            detector_names=tuple(r.detector_names),
            score_vector=np.array(
                from_proto(r.score_vector, "score_vector", dtype="float32", shape=(n, None))
            ),
            score_vector_names=tuple(r.score_vector_names),
            bundle_id=r.bundle_id,
        )

    def bundle_info(self) -> BundleInfo:
        return bundle_info_from_proto(
            self.stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=self.timeout_s)
        )

    def reload_bundle(self, path: str) -> BundleInfo:
        """Loads the bundle at ``path`` (on the service's machine); requests in flight finish on the old one."""
        return bundle_info_from_proto(
            self.stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(path=str(path)), timeout=self.timeout_s)
        )
