"""Metrics from the first second: every service's /metrics page carries its labelled ``att_`` series at zero before
any traffic, so ``rate()``, the recording rules and the dashboard work before the first episode.

The five real servers run in this process on port 0 with a metrics port 0 (embedding and policy on the tiny
SmolVLA, scoring and router on a synthetic bundle); nothing is sent to them but the gateway's startup calls.
"""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from backbone_fixtures import tiny_backbone, tiny_checkpoint  # noqa: F401
from metrics_page import metrics_text
from prometheus_client.parser import text_string_to_metric_families

from backbone import BackboneConfig
from services.common.config import cache_dir
from services.common.server import ServerConfig
from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import build_gateway_server
from services.policy.backend import LerobotPolicyBackend
from services.policy.server import PolicyServiceConfig, build_policy_server
from services.router.server import RouterServiceConfig, build_router_server
from services.scoring.server import ScoringServiceConfig, build_scoring_server
from testing.synthetic import SyntheticBackbone, cached_synthetic_bundle

DECISIONS = ("act", "think", "abstain")
KINDS = ("unavailable", "deadline", "invalid", "failed")
DETECTORS = ("gmm_vision", "gmm_text", "gmm_fused", "knn_vision")

Series = tuple[str, frozenset[tuple[str, str]]]


def server() -> ServerConfig:
    return ServerConfig(port=0, metrics_port=0, max_workers=2, shutdown_grace_s=0.2)


@pytest.fixture(scope="module")
def services(tiny_backbone, tiny_checkpoint) -> Iterator[dict[str, Any]]:
    bundle = str(cached_synthetic_bundle(cache_dir(), SyntheticBackbone(), seed=0))
    started: dict[str, Any] = {}
    try:
        started["embedding"] = build_embedding_server(
            EmbeddingServiceConfig(backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)), server=server()),
            backbone=tiny_backbone,
        )
        started["policy"] = build_policy_server(
            PolicyServiceConfig(
                backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)), chunk_length=4, server=server()
            ),
            backend=LerobotPolicyBackend(tiny_backbone, chunk_length=4),
        )
        started["scoring"] = build_scoring_server(ScoringServiceConfig(bundle=bundle, server=server()))
        embedding = f"127.0.0.1:{started['embedding'].port}"
        scoring = f"127.0.0.1:{started['scoring'].port}"
        started["router"] = build_router_server(
            RouterServiceConfig(
                bundle=bundle, scoring_target=scoring, embedding_target=embedding, server=server()
            )
        )
        started["gateway"] = build_gateway_server(
            GatewayServiceConfig(
                embedding_target=embedding,
                scoring_target=scoring,
                router_target=f"127.0.0.1:{started['router'].port}",
                policy_target=f"127.0.0.1:{started['policy'].port}",
                startup_timeout_s=60.0,
                server=server(),
            )
        )
        yield started
    finally:
        for name in ("gateway", "router", "scoring", "policy", "embedding"):
            if name in started:
                started[name].stop(0)


def att_samples(text: str) -> dict[Series, float]:
    """Every ``att_`` sample of a /metrics page, by name and labels."""
    return {
        (sample.name, frozenset(sample.labels.items())): sample.value
        for family in text_string_to_metric_families(text)
        if family.name.startswith("att_")
        for sample in family.samples
    }


def series(name: str, **labels: str) -> Series:
    return name, frozenset(labels.items())


def expected(name: str) -> list[Series]:
    """The series each service must export from startup (written out here, not taken from the services)."""
    if name == "gateway":
        return [
            *(series("att_decisions_total", decision=d) for d in DECISIONS),
            *(series("att_initial_decisions_total", decision=d) for d in DECISIONS),
            *(series("att_think_resolutions_total", resolution=r) for r in ("act", "abstain")),
            *(
                series("att_episodes_total", outcome=o)
                for o in ("success", "failure", "abstained", "policy_failed", "expired")
            ),
            *(
                series("att_failsafe_abstains_total", reason=f"{peer} {kind}")
                for peer in ("embedding", "router", "policy", "scoring", "think")
                for kind in KINDS
            ),
            series("att_failsafe_abstains_total", reason="bundle mismatch"),
            *(series("att_speculative_first_chunks_total", result=r) for r in ("used", "discarded")),
            *(
                series("att_stage_duration_seconds_count", stage=s)
                for s in ("embed", "score", "route", "think", "policy", "total")
            ),
            series("att_time_to_first_action_seconds_count"),
            series("att_steps_total"),
            series("att_open_episodes"),
        ]
    if name == "router":
        return [
            *(
                series("att_router_decisions_total", stage=s, decision=d)
                for s in ("initial", "final")
                for d in DECISIONS
            ),
            *(series("att_router_think_resolutions_total", resolution=r) for r in ("act", "abstain")),
            *(
                series("att_router_failsafe_abstains_total", reason=f"{peer} {kind}")
                for peer in ("scoring", "think")
                for kind in KINDS
            ),
            series("att_router_failsafe_abstains_total", reason="bundle mismatch"),
            *(
                series("att_router_stage_duration_seconds_count", stage=s)
                for s in ("score", "route", "think", "total")
            ),
        ]
    if name == "scoring":
        return [
            *(series("att_detector_score_count", detector=d) for d in DETECTORS),
            series("att_scored_embeddings_total"),
            *(series("att_bundle_reloads_total", result=r) for r in ("loaded", "refused")),
        ]
    if name == "policy":
        return [
            *(series("att_policy_chunks_total", vision=v) for v in ("shared", "own")),
            series("att_policy_batch_rows_count"),
        ]
    return [
        series("att_embedded_observations_total"),
        series("att_embed_batch_rows_count"),
        *(series("att_think_total", result=r) for r in ("parsed", "unparsed")),
    ]


@pytest.mark.parametrize("name", ["gateway", "embedding", "scoring", "router", "policy"])
def test_labelled_series_are_at_zero_before_any_traffic(services: dict[str, Any], name: str) -> None:
    samples = att_samples(metrics_text(services[name].handle.metrics_port))
    missing = [s for s in expected(name) if s not in samples]
    assert not missing, f"{name}'s /metrics lacks {missing}"
    counted = {k: v for k, v in samples.items() if not k[0].endswith("_created")}
    assert all(v == 0 for v in counted.values()), {k: v for k, v in counted.items() if v != 0}
