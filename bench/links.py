"""Links like a lab's on loopback: toxiproxy (``make test`` builds it into .tools/bin) between a client and a server,
shaping each direction's bandwidth and latency.

    with Toxiproxy() as proxy:
        target = proxy.route("127.0.0.1:50051", LINKS["100mbit"])  # the client dials ``target``

Each shaped route is a proxy of its own, made through toxiproxy's HTTP API: a ``bandwidth`` toxic (KB/s, 1 KB =
1000 bytes) and a ``latency`` toxic (whole milliseconds) on each stream, upstream and downstream. ``loopback`` is no
proxy at all: the server's own address.
"""

from __future__ import annotations

import json
import subprocess
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tools.stack.config import free_port

ROOT = Path(__file__).resolve().parent.parent
TOXIPROXY_SERVER = ROOT / ".tools" / "bin" / "toxiproxy-server"


@dataclass(frozen=True)
class Link:
    """A network link, the same each way: ``rate_kb_s`` (0: not shaped) and ``latency_ms`` one way."""

    name: str
    rate_kb_s: int = 0
    latency_ms: int = 0

    @property
    def shaped(self) -> bool:
        return self.rate_kb_s > 0 or self.latency_ms > 0


LINKS = {
    "loopback": Link("loopback"),
    # A switched gigabit LAN: its ~0.1 ms is below toxiproxy's whole milliseconds, so bandwidth only.
    "1gbit": Link("1gbit", rate_kb_s=125_000),
    # 100 Mbit/s with 2 ms each way: a robot on a slower wired segment or a good Wi-Fi link.
    "100mbit": Link("100mbit", rate_kb_s=12_500, latency_ms=2),
}


def links_from(names: str) -> list[Link]:
    """``loopback,100mbit`` -> the Links; ValueError naming an unknown one."""
    out = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        if name not in LINKS:
            raise ValueError(f"--links: unknown link {name!r} (known: {', '.join(LINKS)})")
        out.append(LINKS[name])
    return out


class Toxiproxy:
    """A toxiproxy server of our own on a free loopback port, stopped by ``close`` (by its own pid)."""

    def __init__(self, binary: Path = TOXIPROXY_SERVER, start_timeout_s: float = 10.0) -> None:
        if not binary.is_file():
            raise FileNotFoundError(f"{binary} is missing: `make test` builds it ($(STAMPS)/toxiproxy)")
        self.port = free_port()  # toxiproxy takes no port 0
        self.api = f"http://127.0.0.1:{self.port}"
        self.process = subprocess.Popen(  # noqa: S603  our own build, fixed argv
            [str(binary), "-host", "127.0.0.1", "-port", str(self.port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self.routes = 0
        deadline = time.monotonic() + start_timeout_s
        while True:  # polled until its API answers, within the deadline
            try:
                self._call("GET", "/version")
                return
            except OSError:
                if self.process.poll() is not None or time.monotonic() > deadline:
                    self.close()
                    raise RuntimeError(
                        f"toxiproxy did not answer on {self.api} within {start_timeout_s} s"
                    ) from None
                time.sleep(0.02)

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        data = json.dumps(body).encode() if body is not None else None
        request = urllib.request.Request(  # noqa: S310  our own server on loopback
            self.api + path, data=data, method=method, headers={"Content-Type": "application/json"}
        )
        try:
            with urllib.request.urlopen(request, timeout=10) as answer:  # noqa: S310
                text = answer.read()
        except urllib.error.HTTPError as exc:
            raise RuntimeError(f"toxiproxy {method} {path}: {exc.code} {exc.read().decode()}") from None
        return json.loads(text) if text else None

    def route(self, upstream: str, link: Link) -> str:
        """The address a client dials to reach ``upstream`` over ``link`` (``upstream`` itself for loopback)."""
        if not link.shaped:
            return upstream
        self.routes += 1
        name = f"{link.name}-{self.routes}"
        listen = f"127.0.0.1:{free_port()}"
        self._call(
            "POST", "/proxies", {"name": name, "listen": listen, "upstream": upstream, "enabled": True}
        )
        for stream in ("upstream", "downstream"):
            if link.rate_kb_s:
                self._toxic(name, stream, "bandwidth", {"rate": link.rate_kb_s})
            if link.latency_ms:
                self._toxic(name, stream, "latency", {"latency": link.latency_ms, "jitter": 0})
        return listen

    def _toxic(self, proxy: str, stream: str, kind: str, attributes: dict[str, int]) -> None:
        body = {
            "name": f"{kind}-{stream}",
            "type": kind,
            "stream": stream,
            "toxicity": 1.0,
            "attributes": attributes,
        }
        self._call("POST", f"/proxies/{proxy}/toxics", body)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> Toxiproxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
