"""Building a gRPC server the same way for every service.

Every server gets grpc.health.v1 (each service NOT_SERVING until ``handle.mark_serving()``, i.e. until its
model or bundle is loaded), server reflection, message size limits, a metrics interceptor with the
go-grpc-prometheus names and, optionally, a Prometheus HTTP endpoint backed by a per-server registry (so several
servers in one process, as in tests, never share or clash on metrics). The boundary (TLS, tokens and roles,
the concurrent-call cap, the refusal of an exposed plaintext server) is services/common/security.py's.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server

from att_wire.channel import MiB
from services.common.security import SecurityInterceptor, TokenTable, check_exposure, load_server_tls

logger = logging.getLogger(__name__)


# Latency buckets in seconds, from sub-millisecond hops up to model calls of tens of seconds.
LATENCY_BUCKETS_S = (
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
    60.0,
)

HEALTH_SERVICE_NAME = health_pb2.DESCRIPTOR.services_by_name["Health"].full_name


@dataclass
class ServerConfig:
    """Where and how a gRPC server listens."""

    host: str = field(default="127.0.0.1", metadata={"help": "address to bind (0.0.0.0 for all interfaces)"})
    port: int = field(default=0, metadata={"help": "gRPC port; 0 picks a free one"})
    metrics_port: int | None = field(
        default=None,
        metadata={"help": "Prometheus HTTP port; unset = no metrics endpoint, 0 = any free port"},
    )
    max_workers: int = field(default=8, metadata={"help": "threads serving requests concurrently"})
    max_message_bytes: int = field(
        default=16 * MiB, metadata={"help": "largest request or response message, in bytes"}
    )
    shutdown_grace_s: float = field(
        default=5.0, metadata={"help": "seconds in-flight requests get to finish on SIGTERM"}
    )
    tls_dir: str | None = field(
        default=None,
        metadata={
            "help": "folder of server.pem and server.key (`att certs`): serve TLS; with ca.pem there too, clients "
            "must present a certificate it signed (mutual TLS). Outbound hops use its ca.pem, client.pem and "
            "client.key. Unset = plaintext"
        },
    )
    auth_tokens: str | None = field(
        default=None,
        metadata={
            "help": "token file (`att tokens add`): every call but health and reflection needs 'authorization: "
            "Bearer <token>' of a role allowed to make it. Unset = no authentication"
        },
    )
    allow_insecure_network: bool = field(
        default=False,
        metadata={
            "help": "let a non-loopback host serve without both TLS and tokens (refused otherwise: anyone who "
            "reaches the port could drive the service)"
        },
    )
    max_concurrent_calls_per_client: int | None = field(
        default=None,
        metadata={
            "help": "calls in flight per client (its token's name, or without tokens its host) beyond which "
            "calls are refused with RESOURCE_EXHAUSTED; unset = no cap"
        },
    )
    max_connection_age_s: float | None = field(
        default=300.0,
        metadata={
            "help": "seconds after which the server asks a client to reconnect (GOAWAY; calls in flight get "
            "max_connection_age_grace_s), so clients re-resolve a dns:/// name and spread over new replicas; "
            "unset = connections live forever"
        },
    )
    max_connection_age_grace_s: float = field(
        default=30.0, metadata={"help": "seconds calls in flight get to finish on a connection past its age"}
    )
    health_port: int | None = field(
        default=None,
        metadata={
            "help": "a second, plaintext port that serves grpc.health.v1 only (no API, no reflection), for "
            "probes that speak no TLS (the kubelet's gRPC probes); unset = none, 0 = any free port"
        },
    )

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("server.host: must not be empty")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"server.port: must be in [0, 65535], got {self.port}")
        if self.metrics_port is not None and not 0 <= self.metrics_port <= 65535:
            raise ValueError(f"server.metrics_port: must be in [0, 65535] or unset, got {self.metrics_port}")
        if self.max_workers < 1:
            raise ValueError(f"server.max_workers: must be >= 1, got {self.max_workers}")
        if self.max_message_bytes < 1024:
            raise ValueError(f"server.max_message_bytes: must be >= 1024, got {self.max_message_bytes}")
        if self.shutdown_grace_s < 0:
            raise ValueError(f"server.shutdown_grace_s: must be >= 0, got {self.shutdown_grace_s}")
        for name in ("tls_dir", "auth_tokens"):
            if getattr(self, name) == "":
                raise ValueError(f"server.{name}: must be a path or unset, not empty")
        if self.max_connection_age_s is not None and self.max_connection_age_s <= 0:
            raise ValueError(
                f"server.max_connection_age_s: must be > 0 or unset, got {self.max_connection_age_s}"
            )
        if self.max_connection_age_grace_s < 0:
            raise ValueError(
                f"server.max_connection_age_grace_s: must be >= 0, got {self.max_connection_age_grace_s}"
            )
        if self.health_port is not None and not 0 <= self.health_port <= 65535:
            raise ValueError(f"server.health_port: must be in [0, 65535] or unset, got {self.health_port}")
        if self.max_concurrent_calls_per_client is not None and self.max_concurrent_calls_per_client < 1:
            raise ValueError(
                "server.max_concurrent_calls_per_client: must be >= 1 or unset, got "
                f"{self.max_concurrent_calls_per_client}"
            )


class MetricsInterceptor(grpc.ServerInterceptor):
    """Counts and times every RPC: grpc_server_started_total, grpc_server_handled_total{grpc_code},
    grpc_server_handling_seconds (the go-grpc-prometheus names, so standard dashboards work).

    The wrapped handler of each method, with its label children resolved, is built once and kept: a request then
    costs a dict lookup and three metric updates here, not a new handler and five label lookups."""

    def __init__(self, registry: CollectorRegistry):
        labels = ("grpc_type", "grpc_service", "grpc_method")
        self.started = Counter(
            "grpc_server_started_total", "RPCs started on the server.", labels, registry=registry
        )
        self.handled = Counter(
            "grpc_server_handled_total",
            "RPCs completed on the server, regardless of success or failure.",
            (*labels, "grpc_code"),
            registry=registry,
        )
        self.handling = Histogram(
            "grpc_server_handling_seconds",
            "Response latency of RPCs handled by the server, in seconds.",
            labels,
            buckets=LATENCY_BUCKETS_S,
            registry=registry,
        )
        # Only methods that have a handler are kept, so unknown method names sent by clients cannot grow this.
        self._wrapped: dict[str, grpc.RpcMethodHandler] = {}

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        wrapped = self._wrapped.get(handler_call_details.method)
        if wrapped is not None:
            return wrapped
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        wrapped = self._wrap(handler_call_details.method, handler)
        self._wrapped[handler_call_details.method] = wrapped  # a race only builds the same thing twice
        return wrapped

    def _wrap(self, full_method: str, handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
        service, _, method = full_method.lstrip("/").rpartition("/")
        if handler.request_streaming and handler.response_streaming:
            kind, wrap, make = "bidi_stream", handler.stream_stream, grpc.stream_stream_rpc_method_handler
        elif handler.request_streaming:
            kind, wrap, make = "client_stream", handler.stream_unary, grpc.stream_unary_rpc_method_handler
        elif handler.response_streaming:
            kind, wrap, make = "server_stream", handler.unary_stream, grpc.unary_stream_rpc_method_handler
        else:
            kind, wrap, make = "unary", handler.unary_unary, grpc.unary_unary_rpc_method_handler
        labels = (kind, service, method)
        started = self.started.labels(*labels)
        handling = self.handling.labels(*labels)
        handled: dict[grpc.StatusCode, Any] = {}

        def finish(context: grpc.ServicerContext, start: float, failed: bool) -> None:
            code = context.code()
            if code is None:
                code = grpc.StatusCode.UNKNOWN if failed else grpc.StatusCode.OK
            counter = handled.get(code)
            if counter is None:
                counter = handled[code] = self.handled.labels(*labels, code.name)
            counter.inc()
            handling.observe(time.perf_counter() - start)

        if handler.response_streaming:

            def behaviour(request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
                started.inc()
                start, failed = time.perf_counter(), True
                try:
                    yield from wrap(request, context)
                    failed = False
                finally:
                    finish(context, start, failed)

        else:

            def behaviour(request: Any, context: grpc.ServicerContext) -> Any:  # type: ignore[misc]
                started.inc()
                start, failed = time.perf_counter(), True
                try:
                    response = wrap(request, context)
                    failed = False
                    return response
                finally:
                    finish(context, start, failed)

        return make(
            behaviour,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )


class ServerHandle:
    """What a built server needs after construction: health state, metrics endpoint, shutdown."""

    def __init__(
        self,
        server: grpc.Server,
        health_servicer: health.HealthServicer,
        service_names: Sequence[str],
        registry: CollectorRegistry,
    ):
        self.server = server
        self.health = health_servicer
        self.service_names = tuple(service_names)
        self.registry = registry
        self.metrics_port: int | None = None
        self._metrics_http: Any = None
        self.health_server: grpc.Server | None = None
        self.health_port: int | None = None
        self._stopped = threading.Event()
        self._set_all(health_pb2.HealthCheckResponse.NOT_SERVING)

    def _set_all(self, status: int) -> None:
        for name in ("", *self.service_names):
            self.health.set(name, status)

    def mark_serving(self) -> None:
        """Call once the model or bundle is loaded: health checks then answer SERVING."""
        self._set_all(health_pb2.HealthCheckResponse.SERVING)
        logger.info("serving %s", ", ".join(self.service_names))

    def mark_not_serving(self) -> None:
        self._set_all(health_pb2.HealthCheckResponse.NOT_SERVING)

    def stop(self, grace_s: float | None = 0.0) -> None:
        """Health NOT_SERVING, stop accepting new RPCs, give in-flight ones ``grace_s``, close the metrics port."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.mark_not_serving()
        self.health.enter_graceful_shutdown()
        self.server.stop(grace_s).wait()
        if self.health_server is not None:
            self.health_server.stop(None).wait()
        if self._metrics_http is not None:
            self._metrics_http.shutdown()
            self._metrics_http.server_close()
            self._metrics_http = None

    @property
    def stopped(self) -> bool:
        return self._stopped.is_set()


def build_server(
    config: ServerConfig,
    register: Callable[[grpc.Server], None],
    service_names: Sequence[str],
    *,
    registry: CollectorRegistry | None = None,
    interceptors: Sequence[grpc.ServerInterceptor] = (),
) -> tuple[grpc.Server, int, ServerHandle]:
    """A started server with health (all NOT_SERVING), reflection, limits and metrics.

    ``register`` adds the servicers; ``service_names`` are their full names (e.g. 'att.v1.Scoring').
    Pass ``registry`` when the servicer has its own metrics, so they share the server's endpoint.
    Returns (server, bound port, handle); call ``handle.mark_serving()`` once ready.
    TLS, tokens and the concurrent-call cap come from ``config`` (services.common.security); a bad TLS folder or
    token file, or a non-loopback host without both, raises SecurityConfigError before anything binds.
    """
    # Everything about the boundary is checked before anything binds: a bad file fails the start, not a call.
    tls = load_server_tls(config.tls_dir) if config.tls_dir is not None else None
    tokens = TokenTable.load(config.auth_tokens) if config.auth_tokens is not None else None
    check_exposure(config.host, tls is not None, tokens is not None, config.allow_insecure_network)
    if tokens is not None or config.max_concurrent_calls_per_client is not None:
        # Inside the metrics interceptor, so refused calls are counted with their codes.
        interceptors = [SecurityInterceptor(tokens, config.max_concurrent_calls_per_client), *interceptors]
    registry = registry if registry is not None else CollectorRegistry()
    options = [
        ("grpc.max_receive_message_length", config.max_message_bytes),
        ("grpc.max_send_message_length", config.max_message_bytes),
        # Without this, a second server could bind the same port on Linux and steal half the connections.
        ("grpc.so_reuseport", 0),
    ]
    if config.max_connection_age_s is not None:
        options += [
            ("grpc.max_connection_age_ms", int(config.max_connection_age_s * 1000)),
            ("grpc.max_connection_age_grace_ms", int(config.max_connection_age_grace_s * 1000)),
        ]
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=config.max_workers, thread_name_prefix="grpc-worker"),
        interceptors=[MetricsInterceptor(registry), *interceptors],
        options=options,
        maximum_concurrent_rpcs=None,
    )
    register(server)
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (*service_names, HEALTH_SERVICE_NAME, reflection.SERVICE_NAME), server
    )
    address = f"{config.host}:{config.port}"
    if tls is None:
        port = server.add_insecure_port(address)
    else:
        port = server.add_secure_port(address, tls.credentials())
    if port == 0:
        raise OSError(f"server.port: could not bind {address}")
    handle = ServerHandle(server, health_servicer, service_names, registry)
    server.start()
    if config.health_port is not None:
        try:
            handle.health_server, handle.health_port = _health_only_server(config, health_servicer)
        except OSError:
            server.stop(None)
            raise
    if config.metrics_port is not None:
        try:
            http_server, _thread = start_http_server(config.metrics_port, addr=config.host, registry=registry)
        except OSError:
            server.stop(None)
            raise
        handle._metrics_http = http_server
        handle.metrics_port = int(http_server.server_port)
    logger.info(
        "gRPC %s on %s:%d (%s, %s; metrics %s)",
        ", ".join(service_names),
        config.host,
        port,
        "plaintext" if tls is None else "mutual TLS" if tls.ca is not None else "TLS",
        "no tokens" if tokens is None else f"{len(tokens.entries)} token(s)",
        f"{config.host}:{handle.metrics_port}" if handle.metrics_port is not None else "off",
    )
    return server, port, handle


def _health_only_server(
    config: ServerConfig, health_servicer: health.HealthServicer
) -> tuple[grpc.Server, int]:
    """The plaintext health port: the same health state as the API port (one servicer), nothing else, so a probe
    that cannot speak TLS learns SERVING / NOT_SERVING and no more (health needs no token on the API port either)."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="grpc-health"))
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    port = server.add_insecure_port(f"{config.host}:{config.health_port}")
    if port == 0:
        raise OSError(f"server.health_port: could not bind {config.host}:{config.health_port}")
    server.start()
    return server, port


def serve_forever(server: grpc.Server, handle: ServerHandle, grace_s: float) -> None:
    """Blocks until SIGTERM or SIGINT, then health NOT_SERVING and a graceful stop of ``grace_s`` seconds."""
    stop_requested = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        logger.info("received %s: shutting down within %.1f s", signal.Signals(signum).name, grace_s)
        stop_requested.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stop_requested.wait(timeout=1.0):
            if handle.stopped:
                return
        handle.stop(grace_s)
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
