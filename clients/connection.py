"""How a client program reaches a secured stack: TLS files and a bearer token, as flags shared by `att sim` and
`att robot` (``--tls-ca``, ``--tls-cert``, ``--tls-key``, ``--token``, env ``ATT_TOKEN``).

The token is a secret: it is never printed, logged or written into a report (``repr`` hides it and
:meth:`Connection.describe` says only whether one is set).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path

from att_wire.channel import ChannelSecurity, check_token

TOKEN_ENV = "ATT_TOKEN"  # noqa: S105  the variable's name, not a token


@dataclass(frozen=True)
class Connection:
    """The security options of every client a program builds (att_wire's ``tls_ca`` / ``tls_cert`` /
    ``tls_key`` / ``token``)."""

    tls_ca: str | None = field(
        default=None,
        metadata={"help": "CA certificate (PEM) that signed the servers' certificates: speak TLS"},
    )
    tls_cert: str | None = field(
        default=None, metadata={"help": "client certificate (PEM) for mutual TLS (with --tls-key)"}
    )
    tls_key: str | None = field(default=None, metadata={"help": "the client certificate's key (PEM)"})
    token: str | None = field(
        default=None,
        repr=False,
        metadata={"help": f"bearer token (`att tokens add`); default: env {TOKEN_ENV}; never printed"},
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


def add_connection_arguments(parser: argparse.ArgumentParser) -> None:
    """``--tls-ca``, ``--tls-cert``, ``--tls-key``, ``--token`` (default env ATT_TOKEN)."""
    helps = {
        f: Connection.__dataclass_fields__[f].metadata["help"] for f in ("tls_ca", "tls_cert", "tls_key")
    }
    group = parser.add_argument_group("security (a stack started with --tls-dir / --auth-tokens)")
    group.add_argument("--tls-ca", default=None, metavar="PEM", help=helps["tls_ca"])
    group.add_argument("--tls-cert", default=None, metavar="PEM", help=helps["tls_cert"])
    group.add_argument("--tls-key", default=None, metavar="PEM", help=helps["tls_key"])
    group.add_argument(
        "--token",
        default=None,
        help=f"bearer token (`att tokens add`); default: env {TOKEN_ENV}. Prefer the variable: a flag is "
        "visible to other users of this machine in the process list",
    )


def connection_from_args(args: argparse.Namespace) -> Connection:
    """The connection the flags ask for (the token from --token, else ATT_TOKEN); ValueError naming the field."""
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV, "")
    return Connection(args.tls_ca, args.tls_cert, args.tls_key, token.strip() or None)
