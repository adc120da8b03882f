"""The robot-side SDK, a client per att.v1 service; import them from here (``from att_wire.client import ...``).

- GatewayClient: the episode API (StartEpisode, Step, EndEpisode, GetBackboneInfo); RoutedPolicy wraps it.
- EmbeddingClient, ScoringClient, RouterClient, PolicyClient: each service on its own.

Every call has the client's deadline (``timeout_s``); the channel retries UNAVAILABLE for the idempotent methods
of att_wire.services.IDEMPOTENT only. Arrays go in and come out as numpy (att_wire.tensors); observations are
plain dicts ``{"images": {camera: HxWx3 uint8}, "state": float32 (S,), "instruction": str}``. Errors surface
as ``grpc.RpcError``: ``.code()`` and ``.details()``, which names the offending field.

Every client takes ``tls_ca=``, ``tls_cert=``, ``tls_key=`` (PEM paths) and ``token=`` for a server behind
``--server-tls-dir`` / ``--server-auth-tokens``: e.g. ``GatewayClient("lab:50051", tls_ca="certs/ca.pem",
token=os.environ["ATT_TOKEN"])`` (add ``tls_cert`` / ``tls_key`` where the server asks for mutual TLS).
"""

from att_wire.client.embedding import EmbeddingClient
from att_wire.client.gateway import (
    EpisodeEnd,
    EpisodeNotActing,
    EpisodeStart,
    GatewayClient,
    MonitorStopped,
    RoutedPolicy,
    TimedChunk,
)
from att_wire.client.policy import PolicyClient
from att_wire.client.router import RouteDecision, RouterClient
from att_wire.client.scoring import BundleInfo, Scores, ScoringClient

__all__ = [
    "BundleInfo",
    "EmbeddingClient",
    "EpisodeEnd",
    "EpisodeNotActing",
    "EpisodeStart",
    "GatewayClient",
    "MonitorStopped",
    "PolicyClient",
    "RouteDecision",
    "RouterClient",
    "RoutedPolicy",
    "Scores",
    "ScoringClient",
    "TimedChunk",
]
