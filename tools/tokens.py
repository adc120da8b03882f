"""`att tokens add|list|remove --file FILE`: the token file every service's ``--server-auth-tokens`` reads.

``add`` prints the new token once, alone on its line, and nothing else on stdout (so ``TOKEN=$(att tokens add
...)`` works); the file keeps only its sha256. The file is created readable by its owner only. Roles: robot
(drives episodes on the gateway), service (the hops between services), admin (bundles).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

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


def main(args: argparse.Namespace) -> int:
    try:
        if args.action == "add":
            token = add_token(args.file, args.name, args.role)
            print(token)
            print(
                f"added {args.name!r} ({args.role}) to {args.file}; the token is shown only now",
                file=sys.stderr,
            )
        elif args.action == "remove":
            remove_token(args.file, args.name)
            print(f"removed {args.name!r} from {args.file}", file=sys.stderr)
        else:
            for entry in read_token_file(args.file):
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
    add = actions.add_parser("add", help="make a token: prints it once on stdout")
    add.add_argument("--file", required=True, help="token file (created if missing)")
    add.add_argument("--name", required=True, help="the token's name (who holds it: arm-1, gateway, ...)")
    add.add_argument("--role", required=True, choices=ROLES, help="what it may call")
    listing = actions.add_parser("list", help="names and roles (never the tokens: the file has only hashes)")
    listing.add_argument("--file", required=True, help="token file")
    remove = actions.add_parser("remove", help="revoke a token by name (servers read the file at startup)")
    remove.add_argument("--file", required=True, help="token file")
    remove.add_argument("--name", required=True, help="the token's name")
    parser.set_defaults(func=main)
