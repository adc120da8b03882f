"""The stack's TLS and tokens (`att stack up --server-tls-dir DIR --server-auth-tokens FILE`).

With a certificates folder every service serves TLS from it (mutual TLS: ca.pem is there) and its outbound hops
speak TLS with its ca.pem and client pair; the stack's health probes do the same (health needs no token). With a
token file the stack makes a ``service`` token of its own for the internal hops: the run dir's token file holds
the user's entries and that token's hash (owner-only), the raw token goes only into the children's environment
as ``ATT_SERVICE_TOKEN``, never on a command line or to disk, and the file is removed with the stack.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from att_wire.channel import ChannelSecurity
from services.common.security import (
    SERVICE_TOKEN_ENV,
    SecurityConfigError,
    TokenEntry,
    hash_token,
    load_server_tls,
    new_token,
    peer_channel_security,
    read_token_file,
    write_token_file,
)
from tools.stack.config import StackConfig, StackError

# The name of the token the stack makes for its services' internal hops (role service).
SERVICE_TOKEN_NAME = "att-stack-service"  # noqa: S105  the token's name, not its value


def probe_security(tls_dir: str | Path | None) -> ChannelSecurity:
    """The TLS options of a health probe of services serving with ``tls_dir`` (health needs no token)."""
    try:
        return peer_channel_security(tls_dir, environ={}) if tls_dir else {}
    except SecurityConfigError as exc:
        raise StackError(str(exc)) from None


def check_tls_dir(tls_dir: str) -> ChannelSecurity:
    """Refuses a certificates folder no service could serve (or probe) with; returns the probes' TLS options."""
    if not tls_dir:
        return {}
    try:
        load_server_tls(tls_dir)
    except SecurityConfigError as exc:
        raise StackError(str(exc)) from None
    return probe_security(tls_dir)


def write_stack_tokens(config: StackConfig) -> dict[str, str]:
    """With ``config.auth_tokens``: writes the run dir's token file (the user's entries and a new service token's
    hash, owner-only) and returns the children's environment holding the raw token; without, nothing."""
    path = config.stack_tokens_path
    if path is None:
        return {}
    try:
        entries = read_token_file(config.auth_tokens)
    except SecurityConfigError as exc:
        raise StackError(str(exc)) from None
    if any(e.name == SERVICE_TOKEN_NAME for e in entries):
        raise StackError(
            f"auth_tokens: {config.auth_tokens} has a token named {SERVICE_TOKEN_NAME!r}, the name of the one "
            "the stack makes for its internal hops; remove it (`att tokens remove`)"
        )
    token = new_token()
    write_token_file(path, [*entries, TokenEntry(SERVICE_TOKEN_NAME, "service", hash_token(token))])
    return {SERVICE_TOKEN_ENV: token}


def inherited_service_env(pids: Sequence[int]) -> dict[str, str]:
    """The service token's environment, taken from a running service of the stack (``pids``): what a service
    restarted into a running stack with tokens needs, as the token is kept nowhere else. Empty if none has one."""
    prefix = f"{SERVICE_TOKEN_ENV}=".encode()
    for pid in pids:
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        for entry in environ:
            if entry.startswith(prefix):
                return {SERVICE_TOKEN_ENV: entry[len(prefix) :].decode()}
    return {}
