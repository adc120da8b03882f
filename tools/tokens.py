"""`att tokens add|list|remove --file FILE`: the token file every service's ``--server-auth-tokens`` reads.

``add`` prints the new token once, alone on its line, and nothing else on stdout (so ``TOKEN=$(att tokens add
...)`` works); the file keeps only its sha256. The file is created readable by its owner only. Roles: robot
(drives episodes on the gateway), service (the hops between services), admin (bundles).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from att_wire.options import add_dataclass_arguments, dataclass_from_args
from services.common.security import (
    ROLES,
    TokenEntry,
    check_role,
    check_token_name,
    hash_token,
    new_token,
    read_token_file,
    write_token_file,
)


def add_token(path: str | Path, name: str, role: str) -> str:
    """Adds a token named ``name`` with ``role`` to the file (created if missing); returns the token itself."""
    path = Path(path)
    check_token_name(name)
    check_role(role)
    entries = read_token_file(path) if path.exists() else []
    if any(e.name == name for e in entries):
        raise ValueError(f"name: {path} already has a token named {name!r}; remove it first")
    token = new_token()
    write_token_file(path, [*entries, TokenEntry(name, role, hash_token(token))])
    return token


def remove_token(path: str | Path, name: str) -> None:
    entries = read_token_file(path)
    kept = [e for e in entries if e.name != name]
    if len(kept) == len(entries):
        raise ValueError(f"name: {path} has no token named {name!r}")
    write_token_file(path, kept)


@dataclass(frozen=True)
class TokenFile:
    """`att tokens list`: the file."""

    file: str = field(metadata={"help": "token file"})


@dataclass(frozen=True)
class TokenName:
    """`att tokens remove`: the file and the token's name."""

    file: str = field(metadata={"help": "token file"})
    name: str = field(metadata={"help": "the token's name"})


@dataclass(frozen=True)
class NewToken:
    """`att tokens add`: the file, the new token's name and its role."""

    file: str = field(metadata={"help": "token file (created if missing)"})
    name: str = field(metadata={"help": "the token's name (who holds it: arm-1, gateway, ...)"})
    role: str = field(metadata={"help": "what it may call", "choices": ROLES})


ACTIONS: dict[str, tuple[type, str]] = {
    "add": (NewToken, "make a token: prints it once on stdout"),
    "list": (TokenFile, "names and roles (never the tokens: the file has only hashes)"),
    "remove": (TokenName, "revoke a token by name (servers read the file at startup)"),
}


def main(args: argparse.Namespace) -> int:
    try:
        options = dataclass_from_args(ACTIONS[args.action][0], args)
        if isinstance(options, NewToken):
            token = add_token(options.file, options.name, options.role)
            print(token)
            print(
                f"added {options.name!r} ({options.role}) to {options.file}; the token is shown only now",
                file=sys.stderr,
            )
        elif isinstance(options, TokenName):
            remove_token(options.file, options.name)
            print(f"removed {options.name!r} from {options.file}", file=sys.stderr)
        else:
            for entry in read_token_file(options.file):
                print(f"{entry.name}\t{entry.role}")
    except (ValueError, OSError) as exc:  # SecurityConfigError is a ValueError
        print(f"att tokens {args.action}: {exc}", file=sys.stderr)
        return 2
    return 0


def register(subparsers: Any) -> None:
    """Adds `att tokens`."""
    parser = subparsers.add_parser(
        "tokens",
        help="add / list / remove the named tokens of a --server-auth-tokens file",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    for action, (cls, help_text) in ACTIONS.items():
        add_dataclass_arguments(actions.add_parser(action, help=help_text), cls)
    parser.set_defaults(func=main)
