"""The robot client's Prometheus metrics of pipelined execution (``att robot --metrics-port``)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server

from clients.pipelining import PipelineStats

QUEUE_BUCKETS = (0, 1, 2, 4, 8, 16, 25, 50, 100)
AGE_BUCKETS_S = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class PipelineMetrics:
    """Queue length at each chunk request, ticks without an action, chunk age on arrival."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry()
        self.queue_at_request = Histogram(
            "att_robot_action_queue_length_at_request",
            "Actions still queued when the next chunk was asked for.",
            buckets=QUEUE_BUCKETS,
            registry=self.registry,
        )
        self.ticks = Counter("att_robot_control_ticks_total", "Control ticks.", registry=self.registry)
        self.ticks_without_action = Counter(
            "att_robot_ticks_without_action_total",
            "Control ticks with no action ready (the queue ran dry: the arm held).",
            registry=self.registry,
        )
        self.chunk_age = Histogram(
            "att_robot_chunk_age_on_arrival_seconds",
            "From the observation a chunk was asked with to the chunk's arrival.",
            buckets=AGE_BUCKETS_S,
            registry=self.registry,
        )
        self._seen: tuple[int, int, int, int] = (0, 0, 0, 0)

    def begin_episode(self) -> None:
        self._seen = (0, 0, 0, 0)

    def observe(self, stats: PipelineStats) -> None:
        """Adds what ``stats`` gained since the last call (called once per tick)."""
        asked, aged, ticks, dry = self._seen
        for q in stats.queue_at_request[asked:]:
            self.queue_at_request.observe(q)
        for age in stats.chunk_ages_s[aged:]:
            self.chunk_age.observe(age)
        self.ticks.inc(stats.ticks - ticks)
        self.ticks_without_action.inc(stats.ticks_without_action - dry)
        self._seen = (
            len(stats.queue_at_request),
            len(stats.chunk_ages_s),
            stats.ticks,
            stats.ticks_without_action,
        )

    def serve(self, port: int, host: str = "127.0.0.1") -> int:
        """Serves /metrics on ``port`` (0 = any free one); returns the port."""
        server, _ = start_http_server(port, addr=host, registry=self.registry)
        return int(server.server_port)
