"""Where the services' caches live. Their command lines come from their configuration dataclasses through
:mod:`att_wire.options`, the one module every program's options come from."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """Where caches live (tiny checkpoints, bundles, demonstrations, the stack's run folder): ``$ATT_CACHE_DIR``,
    else ``./.cache``, as an absolute path."""
    return Path(os.environ.get("ATT_CACHE_DIR") or ".cache").resolve()
