"""The text of an in-process server's Prometheus endpoint, for tests that check its metrics."""

from __future__ import annotations

import urllib.request


def metrics_text(port: int | None) -> str:
    assert port is not None, "the server was started without a metrics port"
    return urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
