"""How a client program reaches a secured stack: TLS files and a bearer token (:class:`Connection`, whose fields
are the options ``--tls-ca``, ``--tls-cert``, ``--tls-key``, ``--token`` / env ``ATT_TOKEN`` of `att sim` and
`att robot`), and where a local stack's services listen (its ``stack.json``).

The token is a secret: it is never printed, logged or written into a report (``repr`` hides it and
:meth:`Connection.describe` says only whether one is set).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from att_wire.channel import ChannelSecurity, check_token
from att_wire.options import dataclass_from_args

TOKEN_ENV = "ATT_TOKEN"  # noqa: S105  the variable's name, not a token


SECURITY_GROUP = "security (a stack started with --server-tls-dir / --server-auth-tokens)"
_PEM = {"metavar": "PEM", "default_text": None}


def _token(text: str) -> str | None:
    return text.strip() or None


@dataclass(frozen=True)
class Connection:
    """The security options of every client a program builds (att_wire's ``tls_ca`` / ``tls_cert`` /
    ``tls_key`` / ``token``)."""

    tls_ca: str | None = field(
        default=None,
        metadata={"help": "CA certificate (PEM) that signed the servers' certificates: speak TLS", **_PEM},
    )
    tls_cert: str | None = field(
        default=None, metadata={"help": "client certificate (PEM) for mutual TLS (with --tls-key)", **_PEM}
    )
    tls_key: str | None = field(default=None, metadata={"help": "the client certificate's key (PEM)", **_PEM})
    token: str | None = field(
        default=None,
        repr=False,
        metadata={
            "help": "bearer token (`att tokens add`), never printed. Prefer the variable: a flag is visible to "
            "other users of this machine in the process list",
            "env": TOKEN_ENV,
            "parse": _token,
            "default_text": f"env {TOKEN_ENV}",
        },
    )

    def __post_init__(self) -> None:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert, tls_key: give both (mutual TLS) or neither")
        if self.tls_cert is not None and self.tls_ca is None:
            raise ValueError("tls_ca: a client certificate needs the CA that verifies the server (--tls-ca)")
        for name in ("tls_ca", "tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: {path} is not a file")
        if self.token is not None:
            check_token(self.token)

    @property
    def security(self) -> ChannelSecurity:
        """Keyword arguments for att_wire's clients and create_channel."""
        return {
            "tls_ca": self.tls_ca,
            "tls_cert": self.tls_cert,
            "tls_key": self.tls_key,
            "token": self.token,
        }

    def describe(self) -> str:
        """What the connection uses, for logs and reports: never the token itself."""
        transport = "plaintext" if self.tls_ca is None else "mutual TLS" if self.tls_cert else "TLS"
        return f"{transport}, {'a token' if self.token else 'no token'}"


def connection_from_args(args: argparse.Namespace) -> Connection:
    """The connection the options ask for (the token from --token, else ATT_TOKEN); ValueError naming the field."""
    return dataclass_from_args(Connection, args)


STACK_NAMES = ("gateway", "embedding", "policy")


def default_stack_dir() -> Path:
    """Where `att stack up` records a running stack by default ($ATT_CACHE_DIR/stack, as tools.stack)."""
    return Path(os.environ.get("ATT_CACHE_DIR") or ".cache").resolve() / "stack"


def stack_targets(run_dir: Path | None = None) -> tuple[dict[str, str], str | None]:
    """(service -> host:port, TLS folder) of the stack `att stack up` recorded in ``run_dir``'s stack.json;
    ({}, None) when none is recorded there. A stack.json that cannot be read is a ValueError naming it."""
    path = (run_dir or default_stack_dir()) / "stack.json"
    if not path.is_file():
        return {}, None
    try:
        state = json.loads(path.read_text())
        host = str(state.get("host", "127.0.0.1"))
        targets = {str(s["name"]): f"{host}:{int(s['port'])}" for s in state["services"]}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"stack: {path} cannot be read ({exc})") from None
    if state.get("topology", "shared") == "shared" and "policy" not in targets and "embedding" in targets:
        targets["policy"] = targets["embedding"]  # the shared topology: the embedding process serves Policy
    tls_dir = state.get("tls_dir")
    return {n: t for n, t in targets.items() if n in STACK_NAMES}, str(tls_dir) if tls_dir else None
