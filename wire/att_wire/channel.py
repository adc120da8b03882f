"""Outbound channels between services: message limits, and retries on UNAVAILABLE for idempotent methods only.

Retries are declared in the channel's service config (gRPC's own retry machinery), never hand-rolled, and only
for methods listed as idempotent: a Think or a PredictChunk that reached the peer must not run twice.

Security (the server side is services/common/security.py): ``tls_ca`` (the CA that signed the server's
certificate) makes the channel TLS, ``tls_cert`` / ``tls_key`` add the client certificate mutual TLS asks for, and
``token`` is sent on every call as ``authorization: Bearer <token>``: as call credentials over TLS, and by a
client interceptor over a plaintext channel (gRPC refuses call credentials there), meant for loopback.
"""

from __future__ import annotations

import ipaddress
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypedDict

import grpc

logger = logging.getLogger(__name__)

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
    # round_robin: a target naming several addresses (a dns:/// name of a headless Service, an address list) gets
    # every call spread over all of them; gRPC's default, pick_first, would pin one HTTP/2 connection to one
    config: dict = {"loadBalancingConfig": [{"round_robin": {}}], "methodConfig": []}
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


class ChannelSecurity(TypedDict, total=False):
    """The security options of create_channel and of every client: ``tls_ca`` makes the channel TLS,
    ``tls_cert`` / ``tls_key`` add a client certificate (mutual TLS), ``token`` is sent on every call."""

    tls_ca: str | Path | None
    tls_cert: str | Path | None
    tls_key: str | Path | None
    token: str | None


class _CallDetails(NamedTuple):
    method: str
    timeout: float | None
    metadata: Any
    credentials: Any
    wait_for_ready: bool | None
    compression: Any


class _BearerToken(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds ``authorization: Bearer <token>`` to every call of a plaintext channel."""

    def __init__(self, token: str):
        self._entry = ("authorization", f"Bearer {token}")

    def _details(self, details: grpc.ClientCallDetails) -> grpc.ClientCallDetails:
        metadata = [*(details.metadata or ()), self._entry]
        return _CallDetails(  # type: ignore[return-value]
            details.method,
            details.timeout,
            metadata,
            details.credentials,
            getattr(details, "wait_for_ready", None),
            getattr(details, "compression", None),
        )

    def _call(self, continuation: Callable[..., Any], details: grpc.ClientCallDetails, request: Any) -> Any:
        return continuation(self._details(details), request)

    intercept_unary_unary = _call
    intercept_unary_stream = _call
    intercept_stream_unary = _call
    intercept_stream_stream = _call


def check_token(token: str) -> str:
    """A token that can travel as metadata: printable ASCII, no spaces (``att tokens add`` makes such tokens)."""
    if not token or not all(33 <= ord(c) <= 126 for c in token):
        raise ValueError("token: must be a non-empty string of printable ASCII characters without spaces")
    return token


def _read_pem(name: str, path: str | Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"{name}: cannot read {path}: {exc.strerror or exc}") from None


def balanced_target(target: str) -> str:
    """``target`` as gRPC resolves it: a comma-separated list of IP:port becomes the ``ipv4:`` / ``ipv6:`` address
    list the round_robin policy spreads calls over; anything else (host:port, ``dns:///name:port``) is unchanged.
    A list of names is refused: a name that stands for several replicas is a ``dns:///`` name."""
    parts = [p.strip() for p in target.split(",")]
    if len(parts) == 1:
        return target
    families = set()
    for part in parts:
        host, sep, port = part.rpartition(":")
        if not sep or not port.isdigit() or host.endswith(":") and not host.startswith("["):
            raise ValueError(f"target {target!r}: {part!r} has no port")
        try:
            address = ipaddress.ip_address(host.strip("[]"))
        except ValueError:
            raise ValueError(
                f"target {target!r}: a list takes IP:port entries only, got {part!r} (for a name that resolves to "
                "several replicas use dns:///name:port)"
            ) from None
        families.add(address.version)
    if len(families) > 1:
        raise ValueError(f"target {target!r}: mixes IPv4 and IPv6 addresses")
    return ("ipv4:" if families == {4} else "ipv6:") + ",".join(parts)


def _is_loopback_target(target: str) -> bool:
    if target.startswith(("ipv4:", "ipv6:")) and "," in target:
        return all(_is_loopback_target(part) for part in target.split(":", 1)[1].split(","))
    host = target.rpartition(":")[0] if ":" in target else target
    host = host.removeprefix("dns:///").removeprefix("ipv4:").removeprefix("ipv6:").strip("[]")
    if host.lower() == "localhost" or target.startswith("unix:"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def channel_credentials(
    tls_ca: str | Path | None = None, tls_cert: str | Path | None = None, tls_key: str | Path | None = None
) -> grpc.ChannelCredentials:
    """TLS credentials from PEM files: ``tls_ca`` verifies the server (None: the system's roots), ``tls_cert``
    and ``tls_key`` (both or neither) are presented for mutual TLS."""
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("tls_cert, tls_key: give both (mutual TLS) or neither")
    return grpc.ssl_channel_credentials(
        root_certificates=None if tls_ca is None else _read_pem("tls_ca", tls_ca),
        private_key=None if tls_key is None else _read_pem("tls_key", tls_key),
        certificate_chain=None if tls_cert is None else _read_pem("tls_cert", tls_cert),
    )


def create_channel(
    target: str,
    *,
    idempotent: Sequence[tuple[str, str]] = (),
    max_attempts: int = 3,
    max_message_bytes: int = 16 * MiB,
    tls_ca: str | Path | None = None,
    tls_cert: str | Path | None = None,
    tls_key: str | Path | None = None,
    token: str | None = None,
    tls_server_name: str | None = None,
) -> grpc.Channel:
    """A channel to ``target`` with message limits and the retry policy of ``retry_service_config``: TLS when
    any of ``tls_ca`` / ``tls_cert`` / ``tls_key`` is given, plaintext otherwise; ``token`` on every call.
    ``target`` may be an IP:port list or a ``dns:///`` name: calls are spread round-robin (``balanced_target``).
    ``tls_server_name``: the name the server's certificate must carry when ``target`` is an address that is not
    in it (one replica's resolved address: the certificate names the Service)."""
    target = balanced_target(target)
    options = [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.enable_retries", 1),
        ("grpc.service_config", retry_service_config(idempotent, max_attempts=max_attempts)),
        # Fail fast after a peer goes away instead of waiting for the reconnect backoff to grow.
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
    ]
    if tls_server_name is not None:
        options.append(("grpc.ssl_target_name_override", tls_server_name))
    if token is not None:
        check_token(token)
    if tls_ca is None and tls_cert is None and tls_key is None:
        channel = grpc.insecure_channel(target, options=options)
        if token is None:
            return channel
        if not _is_loopback_target(target):
            logger.warning("sending a token to %s over plaintext: anyone on the path can read it", target)
        return grpc.intercept_channel(channel, _BearerToken(token))
    credentials = channel_credentials(tls_ca, tls_cert, tls_key)
    if token is not None:
        credentials = grpc.composite_channel_credentials(
            credentials, grpc.access_token_call_credentials(token)
        )
    return grpc.secure_channel(target, credentials, options=options)
