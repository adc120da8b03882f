"""The one place a string from a client becomes a file path: a name confined under a root folder (no gRPC here).

``resolve_under(root, name, field)`` accepts a relative name of plain components ("demo", "lab/2026-12-17") and
returns its resolved path inside ``root``. It refuses, with an ``UnsafeName`` (a ValueError, so INVALID_ARGUMENT
at the RPC edge) whose message starts with ``field``: an empty name, an absolute one, "." or ".." components,
empty components ("a//b"), backslashes, NUL and other control characters, names over ``MAX_NAME_CHARS`` or
components over ``MAX_COMPONENT_BYTES`` (what the file system takes), and names whose resolution (symlinks
followed) leaves ``root``. Whether the path exists is the caller's question; nothing here reveals anything about
the file system outside ``root`` (the messages quote the name, never a resolved path).
"""

from __future__ import annotations

import os
import unicodedata
from pathlib import Path

from services.common.config import cache_dir

MAX_NAME_CHARS = 1024
MAX_COMPONENT_BYTES = 255  # NAME_MAX of the usual Linux file systems


def bundle_root(configured: str = "") -> Path:
    """Where ReloadBundle finds bundles by name: ``--bundle-root`` if given, else $ATT_CACHE_DIR/bundles."""
    return Path(configured) if configured else cache_dir() / "bundles"


class UnsafeName(ValueError):
    """A client's name that must not become a path; the message starts with the field it came in."""


def check_name(name: str, field: str) -> tuple[str, ...]:
    """The components of ``name`` if it is a safe relative name, else UnsafeName naming ``field``."""
    if not isinstance(name, str):
        raise UnsafeName(f"{field}: must be a string, got {type(name).__name__}")
    if not name:
        raise UnsafeName(f"{field}: must not be empty")
    if len(name) > MAX_NAME_CHARS:
        raise UnsafeName(f"{field}: {len(name)} characters, more than the limit of {MAX_NAME_CHARS}")
    shown = _shown(name)
    if name.startswith("/"):
        raise UnsafeName(f"{field}: must be a name relative to the root, not an absolute path ({shown})")
    bad = next(
        (c for c in name if c == "\\" or unicodedata.category(c) in ("Cc", "Cs", "Cf", "Zl", "Zp")), None
    )
    if bad is not None:
        raise UnsafeName(f"{field}: character {bad!r} is not allowed in a name ({shown})")
    parts = tuple(name.split("/"))
    for part in parts:
        if part in ("", ".", ".."):
            raise UnsafeName(f"{field}: components must be plain names, not {part!r} ({shown})")
        if len(part.encode("utf-8")) > MAX_COMPONENT_BYTES:
            raise UnsafeName(f"{field}: a component is longer than {MAX_COMPONENT_BYTES} bytes ({shown})")
    return parts


def resolve_under(root: str | Path, name: str, field: str) -> Path:
    """``root / name`` resolved (symlinks followed), refused with UnsafeName unless it stays inside ``root``."""
    parts = check_name(name, field)
    base = Path(os.path.realpath(root))
    try:
        path = Path(os.path.realpath(base.joinpath(*parts)))
    except (OSError, RuntimeError, ValueError):  # a symlink loop, or a target the system cannot name
        raise UnsafeName(f"{field}: {_shown(name)} cannot be resolved") from None
    if path == base or not path.is_relative_to(base):
        raise UnsafeName(f"{field}: {_shown(name)} leads outside the root (a symlink)")
    return path


def _shown(name: str) -> str:
    """The name as quoted in messages: repr (escapes control characters), cut to keep messages short."""
    return repr(name) if len(name) <= 80 else repr(name[:77]) + "..."
