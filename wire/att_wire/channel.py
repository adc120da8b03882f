"""Outbound channels between services: message limits, and retries on UNAVAILABLE for idempotent methods only.

Retries are declared in the channel's service config (gRPC's own retry machinery), never hand-rolled, and only
for methods listed as idempotent: a Think or a PredictChunk that reached the peer must not run twice.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import grpc

MiB = 1024 * 1024


def retry_service_config(
    idempotent: Sequence[tuple[str, str]],
    *,
    max_attempts: int = 3,
    initial_backoff_s: float = 0.05,
    max_backoff_s: float = 0.5,
) -> str:
    """Service config JSON retrying UNAVAILABLE for the (full service name, method) pairs given.

    A method name of "" means every method of that service.
    """
    if max_attempts < 1:
        raise ValueError(f"max_attempts: must be >= 1, got {max_attempts}")
    names = [{"service": svc, **({"method": m} if m else {})} for svc, m in idempotent]
    config: dict = {"methodConfig": []}
    if names and max_attempts > 1:
        config["methodConfig"].append(
            {
                "name": names,
                "retryPolicy": {
                    "maxAttempts": min(max_attempts, 5),  # gRPC caps attempts at 5
                    "initialBackoff": f"{initial_backoff_s:.3f}s",
                    "maxBackoff": f"{max_backoff_s:.3f}s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"],
                },
            }
        )
    return json.dumps(config)


def create_channel(
    target: str,
    *,
    idempotent: Sequence[tuple[str, str]] = (),
    max_attempts: int = 3,
    max_message_bytes: int = 16 * MiB,
) -> grpc.Channel:
    """An insecure channel to ``target`` with message limits and the retry policy of ``retry_service_config``."""
    options = [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.enable_retries", 1),
        ("grpc.service_config", retry_service_config(idempotent, max_attempts=max_attempts)),
        # Fail fast after a peer goes away instead of waiting for the reconnect backoff to grow.
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
    ]
    return grpc.insecure_channel(target, options=options)
