"""The network boundary of every server: TLS (mutual with a CA), bearer tokens with roles, per-client quotas.

- TLS: ``--server-tls-dir DIR`` holds server.pem and server.key; with ca.pem there too, clients must present a
  certificate signed by it (mutual TLS). The same folder serves a service's outbound hops: ca.pem verifies the
  peer, client.pem / client.key are presented, with the token of ``ATT_SERVICE_TOKEN`` (:func:`peer_channel_security`).
- Tokens: ``--server-auth-tokens FILE``, JSON ``{"version": 1, "tokens": [{"name", "role", "sha256"}]}``. Only the
  sha256 of each token is stored; a presented token (metadata ``authorization: Bearer <token>``) is hashed and
  compared with every entry in constant time. Each full method name has the roles allowed to call it
  (:data:`METHOD_ROLES`); a method without an entry is denied. grpc.health.v1 and server reflection stay open.
- Quotas: ``--server-max-concurrent-calls-per-client N``; the client is the token's name when tokens are on,
  else the peer's host. The interceptor also makes the caller known to servicers (:func:`client_of`), for quotas
  of their own (the gateway's open episodes per token).
- Safe by default: a server bound to a non-loopback address without both TLS and tokens refuses to start
  (:func:`check_exposure`) unless ``--server-allow-insecure-network``.
"""

from __future__ import annotations

import contextvars
import hashlib
import hmac
import ipaddress
import json
import logging
import os
import re
import secrets
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from att_wire.channel import ChannelSecurity
from att_wire.services import (
    EMBEDDING_SERVICE,
    GATEWAY_SERVICE,
    POLICY_SERVICE,
    ROUTER_SERVICE,
    SCORING_SERVICE,
)

logger = logging.getLogger(__name__)

ROLES = ("robot", "service", "admin")
TOKEN_FILE_VERSION = 1
SERVICE_TOKEN_ENV = "ATT_SERVICE_TOKEN"  # noqa: S105  a variable name, not a secret; deploy wiring: the token a service presents on its outbound hops

# The flags as a server's command line spells them (ServerConfig is the nested ``server`` field of each service).
TLS_DIR_FLAG = "--server-tls-dir"
AUTH_TOKENS_FLAG = "--server-auth-tokens"

# Services every caller may use without a token: load balancers and `att stack` probe health, grpcurl reflects.
OPEN_SERVICE_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


def _methods(service: str, *names: str) -> list[str]:
    return [f"/{service}/{name}" for name in names]


ROBOT, SERVICE, ADMIN = (frozenset({r}) for r in ROLES)

# Full method name -> the roles allowed to call it. The robot drives episodes; the services call one another
# (including what the gateway asks its peers at startup: both GetBackboneInfo and the router's GetBundleInfo);
# the admin swaps and inspects bundles. The admin does not hold the robot's methods: a token that can swap the
# detector's bundle should not also drive an arm, and a leaked robot token cannot touch the bundle.
METHOD_ROLES: dict[str, frozenset[str]] = {
    **dict.fromkeys(
        _methods(GATEWAY_SERVICE, "StartEpisode", "Step", "EndEpisode", "GetBackboneInfo"), ROBOT
    ),
    **dict.fromkeys(_methods(EMBEDDING_SERVICE, "Embed", "EmbedText", "Think", "GetBackboneInfo"), SERVICE),
    **dict.fromkeys(_methods(POLICY_SERVICE, "Reset", "PredictChunk", "GetBackboneInfo"), SERVICE),
    **dict.fromkeys(_methods(SCORING_SERVICE, "Score"), SERVICE),
    **dict.fromkeys(_methods(ROUTER_SERVICE, "Classify", "Route", "ContinueRoute"), SERVICE),
    **dict.fromkeys(_methods(ROUTER_SERVICE, "GetBundleInfo"), SERVICE | ADMIN),
    **dict.fromkeys(_methods(SCORING_SERVICE, "GetBundleInfo"), ADMIN),
    **dict.fromkeys(
        _methods(SCORING_SERVICE, "ReloadBundle") + _methods(ROUTER_SERVICE, "ReloadBundle"), ADMIN
    ),
    **dict.fromkeys(_methods(GATEWAY_SERVICE, "ShadowBundle"), ADMIN),
}

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_SHA256_HEX = re.compile(r"[0-9a-f]{64}")


class SecurityConfigError(ValueError):
    """TLS files or a token file that make no secure server; the message names the flag and the file."""


# ---- TLS -----------------------------------------------------------------------------------------------------
def _read(flag: str, path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise SecurityConfigError(f"{flag}: cannot read {path}: {exc.strerror or exc}") from None


def _certificate(flag: str, path: Path) -> x509.Certificate:
    data = _read(flag, path)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError as exc:
        raise SecurityConfigError(f"{flag}: {path} is not a PEM certificate ({exc})") from None


def _key_matches(flag: str, cert_path: Path, key_path: Path) -> None:
    cert = _certificate(flag, cert_path)
    try:
        key = serialization.load_pem_private_key(_read(flag, key_path), password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityConfigError(
            f"{flag}: {key_path} is not an unencrypted PEM private key ({exc})"
        ) from None
    public = serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(serialization.Encoding.PEM, public) != cert.public_key().public_bytes(
        serialization.Encoding.PEM, public
    ):
        raise SecurityConfigError(f"{flag}: {key_path} is not the key of {cert_path}")


@dataclass(frozen=True)
class ServerTls:
    """What ``grpc.ssl_server_credentials`` needs; ``ca`` set = clients must present a certificate it signed."""

    certificate: bytes
    key: bytes
    ca: bytes | None

    def credentials(self) -> grpc.ServerCredentials:
        return grpc.ssl_server_credentials(
            [(self.key, self.certificate)], root_certificates=self.ca, require_client_auth=self.ca is not None
        )


def load_server_tls(tls_dir: str | Path) -> ServerTls:
    """server.pem + server.key (a matching pair) and, when present, ca.pem; SecurityConfigError otherwise."""
    folder = Path(tls_dir)
    if not folder.is_dir():
        raise SecurityConfigError(f"{TLS_DIR_FLAG}: {folder} is not a directory")
    cert, key, ca = folder / "server.pem", folder / "server.key", folder / "ca.pem"
    _key_matches(TLS_DIR_FLAG, cert, key)
    ca_bytes = None
    if ca.exists():
        _certificate(TLS_DIR_FLAG, ca)
        ca_bytes = _read(TLS_DIR_FLAG, ca)
    return ServerTls(_read(TLS_DIR_FLAG, cert), _read(TLS_DIR_FLAG, key), ca_bytes)


def peer_channel_security(
    tls_dir: str | Path | None, environ: Mapping[str, str] = os.environ
) -> ChannelSecurity:
    """create_channel's ``tls_ca`` / ``tls_cert`` / ``tls_key`` / ``token`` for a service's outbound hops: from
    its own ``tls_dir`` (ca.pem, required, verifies the peers; client.pem / client.key, both or neither, are
    presented) and the token in ``ATT_SERVICE_TOKEN`` (deploy wiring). Empty when neither is set."""
    security: ChannelSecurity = {}
    if tls_dir is not None:
        folder = Path(tls_dir)
        ca, cert, key = folder / "ca.pem", folder / "client.pem", folder / "client.key"
        if not ca.exists():
            raise SecurityConfigError(
                f"{TLS_DIR_FLAG}: {folder} has no ca.pem, which verifies this service's peers"
            )
        _certificate(TLS_DIR_FLAG, ca)
        security["tls_ca"] = str(ca)
        if cert.exists() != key.exists():
            raise SecurityConfigError(f"{TLS_DIR_FLAG}: {folder} has only one of client.pem and client.key")
        if cert.exists():
            _key_matches(TLS_DIR_FLAG, cert, key)
            security["tls_cert"], security["tls_key"] = str(cert), str(key)
    token = environ.get(SERVICE_TOKEN_ENV, "").strip()
    if token:
        security["token"] = token
    return security


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` exposes nothing beyond this machine ('localhost', 127.0.0.0/8, ::1)."""
    host = host.strip().removeprefix("[").removesuffix("]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost may resolve to anything
        return False


def check_exposure(host: str, tls: bool, tokens: bool, allow_insecure_network: bool) -> None:
    """Refuses a server on a non-loopback address without both TLS and tokens (unless explicitly allowed)."""
    if is_loopback(host) or (tls and tokens):
        return
    missing = " and ".join(
        flag for flag, present in ((TLS_DIR_FLAG, tls), (AUTH_TOKENS_FLAG, tokens)) if not present
    )
    if not allow_insecure_network:
        raise SecurityConfigError(
            f"server.host: {host} is not a loopback address, and without {missing} anyone who reaches it could "
            f"drive the service; give {missing} (see `att certs`, `att tokens`), bind 127.0.0.1, or pass "
            "--server-allow-insecure-network on a network you trust"
        )
    logger.warning("listening on %s without %s (--server-allow-insecure-network)", host, missing)


# ---- tokens --------------------------------------------------------------------------------------------------
def new_token() -> str:
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class TokenEntry:
    name: str
    role: str
    sha256: str

    def as_json(self) -> dict[str, str]:
        return {"name": self.name, "role": self.role, "sha256": self.sha256}


def check_token_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(
            f"name: {name!r} must be 1-64 characters of letters, digits, '.', '_' or '-', starting with a letter "
            "or digit"
        )
    return name


def check_role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"role: {role!r} must be one of {', '.join(ROLES)}")
    return role


def parse_token_file(data: Any, source: str) -> list[TokenEntry]:
    """The entries of a decoded token file; SecurityConfigError naming ``source`` and the entry otherwise."""
    where = f"{AUTH_TOKENS_FLAG}: {source}"
    if not isinstance(data, dict) or set(data) != {"version", "tokens"}:
        raise SecurityConfigError(f'{where}: must be an object {{"version": 1, "tokens": [...]}}')
    if data["version"] != TOKEN_FILE_VERSION:
        raise SecurityConfigError(f"{where}: version {data['version']!r} is not {TOKEN_FILE_VERSION}")
    if not isinstance(data["tokens"], list):
        raise SecurityConfigError(f"{where}: tokens must be a list")
    entries: list[TokenEntry] = []
    for i, item in enumerate(data["tokens"]):
        label = f"{where}: tokens[{i}]"
        if not isinstance(item, dict) or set(item) != {"name", "role", "sha256"}:
            raise SecurityConfigError(f"{label}: must be an object with exactly name, role and sha256")
        try:
            name, role = check_token_name(item["name"]), check_role(item["role"])
        except ValueError as exc:
            raise SecurityConfigError(f"{label}: {exc}") from None
        if not isinstance(item["sha256"], str) or not _SHA256_HEX.fullmatch(item["sha256"]):
            raise SecurityConfigError(f"{label} ({name}): sha256 must be 64 lowercase hex digits")
        if any(e.name == name for e in entries):
            raise SecurityConfigError(f"{label}: the name {name!r} appears twice")
        if any(e.sha256 == item["sha256"] for e in entries):
            raise SecurityConfigError(f"{label} ({name}): the same token as another entry")
        entries.append(TokenEntry(name, role, item["sha256"]))
    return entries


def read_token_file(path: str | Path) -> list[TokenEntry]:
    """The entries of the token file at ``path`` (SecurityConfigError for an unreadable or invalid file)."""
    data = _read(AUTH_TOKENS_FLAG, Path(path))
    try:
        decoded = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise SecurityConfigError(f"{AUTH_TOKENS_FLAG}: {path} is not JSON ({exc})") from None
    return parse_token_file(decoded, str(path))


def write_token_file(path: str | Path, entries: Sequence[TokenEntry]) -> None:
    """Replaces the token file atomically (a temporary file beside it, then rename), readable by its owner only."""
    path = Path(path)
    text = json.dumps({"version": TOKEN_FILE_VERSION, "tokens": [e.as_json() for e in entries]}, indent=2)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)  # mkstemp's file is 0600
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class TokenTable:
    """Presented token -> its entry. Every lookup hashes the token and compares it with every entry's hash by
    hmac.compare_digest, so the time taken says nothing about which entry, or how much of one, matched."""

    def __init__(self, entries: Sequence[TokenEntry]):
        self.entries = tuple(entries)
        self._digests = tuple((bytes.fromhex(e.sha256), e) for e in self.entries)

    @classmethod
    def load(cls, path: str | Path) -> TokenTable:
        table = cls(read_token_file(path))
        logger.info("%d token(s) from %s", len(table.entries), path)
        return table

    def lookup(self, token: str) -> TokenEntry | None:
        digest = hashlib.sha256(token.encode("utf-8", "surrogatepass")).digest()
        found = None
        for stored, entry in self._digests:
            if hmac.compare_digest(digest, stored):
                found = entry
        return found


# ---- the caller, as servicers see it -------------------------------------------------------------------------
@dataclass(frozen=True)
class Caller:
    """Who makes the current call: the token's name and role, or (tokens off) the peer's host and no role."""

    client: str
    role: str | None


_CALLER: contextvars.ContextVar[Caller | None] = contextvars.ContextVar("att_caller", default=None)


def peer_host(peer: str) -> str:
    """'ipv4:10.0.0.7:51234' -> '10.0.0.7', 'ipv6:[::1]:5' -> '[::1]'; anything else as it is."""
    kind, _, address = peer.partition(":")
    if kind in ("ipv4", "ipv6") and ":" in address:
        return address.rpartition(":")[0]
    return peer


def current_caller() -> Caller | None:
    """The caller of the RPC this thread serves, when the server has a SecurityInterceptor; else None."""
    return _CALLER.get()


def client_of(context: grpc.ServicerContext) -> str:
    """The quota key of the current call: the token's name, else the peer's host."""
    caller = _CALLER.get()
    return caller.client if caller is not None else peer_host(context.peer())


# ---- the interceptor -----------------------------------------------------------------------------------------
def bearer_token(metadata: Sequence[tuple[str, Any]] | None) -> str | None:
    """The token of the one ``authorization: Bearer <token>`` entry; None when absent, repeated or malformed."""
    values = [v for k, v in (metadata or ()) if k == "authorization"]
    if len(values) != 1 or not isinstance(values[0], str):
        return None
    scheme, _, token = values[0].partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


class SecurityInterceptor(grpc.ServerInterceptor):
    """Authenticates (``tokens``), authorises by :data:`METHOD_ROLES`, caps concurrent calls per client, and sets
    the :class:`Caller` for the servicer. The health and reflection services pass untouched."""

    def __init__(
        self,
        tokens: TokenTable | None,
        max_concurrent_calls_per_client: int | None = None,
        method_roles: dict[str, frozenset[str]] = METHOD_ROLES,
    ):
        self.tokens = tokens
        self.max_calls = max_concurrent_calls_per_client
        self.method_roles = method_roles
        self._in_flight: dict[
            str, int
        ] = {}  # only clients with calls in flight: bounded by the calls themselves
        self._lock = threading.Lock()
        self._wrapped: dict[str, grpc.RpcMethodHandler] = {}

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        method = handler_call_details.method
        if method.startswith(OPEN_SERVICE_PREFIXES):
            return continuation(handler_call_details)
        wrapped = self._wrapped.get(method)
        if wrapped is not None:
            return wrapped
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        wrapped = self._wrap(method, handler)
        self._wrapped[method] = wrapped  # only methods with a handler: client-chosen names cannot grow this
        return wrapped

    def _admit(self, method: str, context: grpc.ServicerContext) -> Caller:
        """The caller, or the call aborted: UNAUTHENTICATED, PERMISSION_DENIED or RESOURCE_EXHAUSTED."""
        if self.tokens is None:
            caller = Caller(peer_host(context.peer()), None)
        else:
            caller_or_refusal = self._authorise(
                self.tokens, method, bearer_token(context.invocation_metadata())
            )
            if not isinstance(caller_or_refusal, Caller):
                context.abort(*caller_or_refusal)
                raise AssertionError("unreachable: context.abort raises")
            caller = caller_or_refusal
        if self.max_calls is not None:
            with self._lock:
                n = self._in_flight.get(caller.client, 0)
                if n < self.max_calls:
                    self._in_flight[caller.client] = n + 1
            if n >= self.max_calls:
                context.abort(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"calls: at most {self.max_calls} concurrent calls per client "
                    f"(--server-max-concurrent-calls-per-client); {caller.client} has {n} in flight",
                )
        return caller

    def _authorise(
        self, tokens: TokenTable, method: str, token: str | None
    ) -> Caller | tuple[grpc.StatusCode, str]:
        """The caller of a presented token, or the status and message that refuse it."""
        if token is None:
            return (
                grpc.StatusCode.UNAUTHENTICATED,
                "authorization: this server needs a token (metadata 'authorization: Bearer <token>')",
            )
        entry = tokens.lookup(token)
        if entry is None:
            return grpc.StatusCode.UNAUTHENTICATED, "authorization: unknown token"
        allowed = self.method_roles.get(method, frozenset())  # no entry: no role may call it
        if entry.role not in allowed:
            needs = " or ".join(sorted(allowed)) if allowed else "a role no token has"
            return (
                grpc.StatusCode.PERMISSION_DENIED,
                f"authorization: token {entry.name!r} has role {entry.role!r}; {method} needs {needs}",
            )
        return Caller(entry.name, entry.role)

    def _release(self, caller: Caller) -> None:
        if self.max_calls is None:
            return
        with self._lock:
            n = self._in_flight.get(caller.client, 0) - 1
            if n > 0:
                self._in_flight[caller.client] = n
            else:
                self._in_flight.pop(caller.client, None)

    def _wrap(self, method: str, handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
        if handler.request_streaming and handler.response_streaming:
            wrap, make = handler.stream_stream, grpc.stream_stream_rpc_method_handler
        elif handler.request_streaming:
            wrap, make = handler.stream_unary, grpc.stream_unary_rpc_method_handler
        elif handler.response_streaming:
            wrap, make = handler.unary_stream, grpc.unary_stream_rpc_method_handler
        else:
            wrap, make = handler.unary_unary, grpc.unary_unary_rpc_method_handler

        if handler.response_streaming:

            def behaviour(request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
                caller = self._admit(method, context)
                previous = _CALLER.set(caller)
                try:
                    yield from wrap(request, context)
                finally:
                    _CALLER.reset(previous)
                    self._release(caller)

        else:

            def behaviour(request: Any, context: grpc.ServicerContext) -> Any:  # type: ignore[misc]
                caller = self._admit(method, context)
                previous = _CALLER.set(caller)
                try:
                    return wrap(request, context)
                finally:
                    _CALLER.reset(previous)
                    self._release(caller)

        return make(
            behaviour,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )
