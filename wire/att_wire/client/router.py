"""RouterClient: the MLP's decisions over score vectors, an episode's whole first-timestep route, and the
router's copy of the calibration bundle."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Unpack

import numpy as np

from att_wire.channel import ChannelSecurity, MiB
from att_wire.client._base import (
    ServiceClient,
    decision_name,
    think_trace_dict,
    timings_dict,
)
from att_wire.client.scoring import BundleInfo, bundle_info_from_proto
from att_wire.observation import observation_dict_to_proto
from att_wire.pb import router_pb2, router_pb2_grpc, scoring_pb2
from att_wire.tensors import from_proto, to_proto


@dataclass
class RouteDecision:
    """Route's and ContinueRoute's answer. ``decision`` is "act" or "abstain", or "think" with
    ``observation_needed`` when a Route without an observation must be finished by ContinueRoute."""

    decision: str
    initial_decision: str
    reason: str
    failure: str  # "<peer> <kind>" when a failure, not the detectors, decided (then always abstain)
    observation_needed: bool
    score_vector: np.ndarray
    score_vector_names: tuple[str, ...]
    probabilities: np.ndarray
    detector_scores: np.ndarray
    detector_names: tuple[str, ...]
    think: dict[str, Any] | None
    timings: dict[str, float]
    bundle_id: str


def route_decision_from_proto(r: router_pb2.RouteResponse) -> RouteDecision:
    return RouteDecision(
        decision=decision_name(r.decision),
        initial_decision=decision_name(r.initial_decision),
        reason=r.reason,
        failure=r.failure,
        observation_needed=r.observation_needed,
        score_vector=np.array(r.score_vector, np.float32),
        score_vector_names=tuple(r.score_vector_names),
        probabilities=np.array(r.probabilities, np.float32),
        detector_scores=np.array(r.detector_scores, np.float32),
        detector_names=tuple(r.detector_names),
        think=think_trace_dict(r.think),
        timings=timings_dict(r.timings),
        bundle_id=r.bundle_id,
    )


class RouterClient(ServiceClient):
    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 30.0,
        max_message_bytes: int = 16 * MiB,
        **security: Unpack[ChannelSecurity],
    ):
        super().__init__(target, timeout_s=timeout_s, max_message_bytes=max_message_bytes, **security)
        self.stub = router_pb2_grpc.RouterStub(self.channel)

    def classify(self, score_vector: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
        """(probabilities float32 (B, 3) of act, think, abstain; the B decisions) for score vectors (B, k)."""
        u = np.asarray(score_vector, np.float32)
        r = self.stub.Classify(router_pb2.ClassifyRequest(score_vector=to_proto(u)), timeout=self.timeout_s)
        n = int(u.shape[0]) if u.ndim else None
        probabilities = np.array(from_proto(r.probabilities, "probabilities", dtype="float32", shape=(n, 3)))
        return probabilities, tuple(decision_name(d) for d in r.decisions)

    def route(
        self,
        episode_id: str,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        observation: Mapping[str, Any] | None = None,
    ) -> RouteDecision:
        """Routes one episode from its embeddings, z_vis (Dv,) or (1, Dv) and z_text likewise. Without
        ``observation``, a Think verdict comes back with observation_needed: finish it with continue_route."""
        request = router_pb2.RouteRequest(
            episode_id=episode_id,
            z_vis=to_proto(np.atleast_2d(np.asarray(z_vis, np.float32))),
            z_text=to_proto(np.atleast_2d(np.asarray(z_text, np.float32))),
        )
        if observation is not None:
            request.observation.CopyFrom(observation_dict_to_proto(observation))
        return route_decision_from_proto(self.stub.Route(request, timeout=self.timeout_s))

    def continue_route(self, episode_id: str, observation: Mapping[str, Any]) -> RouteDecision:
        """Runs the Think a Route left waiting for ``episode_id`` on ``observation``, and resolves it."""
        request = router_pb2.ContinueRouteRequest(
            episode_id=episode_id, observation=observation_dict_to_proto(observation)
        )
        return route_decision_from_proto(self.stub.ContinueRoute(request, timeout=self.timeout_s))

    def bundle_info(self) -> BundleInfo:
        return bundle_info_from_proto(
            self.stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=self.timeout_s)
        )

    def reload_bundle(self, path: str) -> BundleInfo:
        """Loads the router's own copy of the bundle at ``path``; Route abstains while it differs from the
        scoring service's."""
        return bundle_info_from_proto(
            self.stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(path=str(path)), timeout=self.timeout_s)
        )
