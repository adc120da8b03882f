"""The router hosted inside another service's process (the gateway's ``route_in_process``).

This is the router package's one entry point for other services: they get its core and its servicer (whose
decisions, Think orchestration, metrics and ReloadBundle are the router service's own) without importing its
server module.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import grpc
from prometheus_client import CollectorRegistry

from att_wire.pb import router_pb2_grpc
from services.router.core import InProcessScoring, Router, RouterSettings
from services.router.peers import GrpcThinkingPeer
from services.router.server import RouterServicer
from services.scoring.core import BundleExpectation, BundleHolder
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
