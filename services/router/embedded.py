"""The router hosted inside another service's process (the gateway's ``route_in_process``).

This is the router package's one entry point for other services: they get its core and its servicer (whose
decisions, Think orchestration, metrics and ReloadBundle are the router service's own) without importing its
server module.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
from prometheus_client import CollectorRegistry, Counter

from att_wire.pb import router_pb2_grpc
from detector.constants import Decision
from services.router.core import InProcessScoring, Router, RouterSettings, classify
from services.router.peers import GrpcThinkingPeer
from services.router.server import RouterServicer
from services.scoring.core import BundleExpectation, BundleHolder, Scorer
from services.scoring.metrics import ScoreMetrics

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmbeddedRouter:
    router: Router
    servicer: RouterServicer

    def register(self, server: grpc.Server) -> None:
        """Serves att.v1.Router (ReloadBundle, GetBundleInfo, ...) on the host's server."""
        router_pb2_grpc.add_RouterServicer_to_server(self.servicer, server)


def embedded_router(
    bundle: str,
    bundle_root: str | Path,
    expectation: BundleExpectation,
    embedding_channel: grpc.Channel,
    registry: CollectorRegistry,
    settings: RouterSettings,
) -> EmbeddedRouter:
    """A router on its own copy of ``bundle``, which must meet ``expectation`` (refused at startup and at every
    reload otherwise; reloads by name under ``bundle_root``); it scores in process and thinks through
    ``embedding_channel``."""
    holder = BundleHolder(bundle, expectation, bundle_root)
    router = Router(
        holder,
        InProcessScoring(holder, ScoreMetrics(registry).observe),
        GrpcThinkingPeer(embedding_channel, settings.think_max_new_tokens),
        settings,
    )
    logger.info("routing in process on bundle %s", holder.info.get("bundle_id") or "none (collection mode)")
    return EmbeddedRouter(router, RouterServicer(router, registry))


class ShadowRouter:
    """A candidate bundle scored beside the one in service (the gateway's shadow mode): its first decision on each
    episode's embeddings is counted and compared with the serving router's, and never routes anything.

    Starts with no bundle; ``set(name)`` loads one by name under ``bundle_root`` (the ReloadBundle rules: a
    refused one changes nothing), ``set("")`` stops shadowing."""

    def __init__(self, bundle_root: str | Path, expectation: BundleExpectation, registry: CollectorRegistry):
        self.holder = BundleHolder("", expectation, bundle_root)
        self._active = False
        self.decisions = Counter(
            "att_shadow_decisions_total",
            "First decisions of the shadow bundle (scored beside the one in service, never routing).",
            ["bundle_id", "decision"],
            registry=registry,
        )
        self.disagreements = Counter(
            "att_shadow_disagreements_total",
            "Episodes whose first decision differs between the bundle in service and the shadow bundle.",
            ["served_bundle_id", "shadow_bundle_id"],
            registry=registry,
        )

    def set(self, name: str) -> str:
        """Shadows the bundle ``name`` (empty: none); returns the shadow bundle's id ("" when none)."""
        if not name:
            self._active = False
            logger.info("shadow mode off")
            return ""
        loaded = self.holder.reload(name)
        self._active = True
        logger.info("shadow mode: scoring with %s beside the bundle in service", loaded.info["bundle_id"])
        return str(loaded.info["bundle_id"])

    @property
    def bundle_id(self) -> str:
        return str(self.holder.info.get("bundle_id", "")) if self._active else ""

    def observe(
        self, episode_id: str, z_vis: Any, z_text: Any, served_bundle_id: str, served: Decision | None
    ) -> Decision | None:
        """The shadow bundle's first decision on one episode, counted (and logged when it disagrees)."""
        if not self._active:
            return None
        loaded = self.holder.current
        bundle = loaded.bundle
        u = Scorer(self.holder).score(z_vis, z_text).score_vector
        _, decisions = classify(bundle, u)
        decision = Decision(int(decisions[0]))
        shadow_id = str(bundle.bundle_id)
        self.decisions.labels(shadow_id, decision.label).inc()
        if served is not None and decision is not served:
            self.disagreements.labels(served_bundle_id, shadow_id).inc()
            logger.info(
                "shadow: episode %s: %s says %s, %s (in service) said %s",
                episode_id,
                shadow_id,
                decision.label,
                served_bundle_id,
                served.label,
            )
        return decision
