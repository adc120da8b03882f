"""The gateway service's configuration: its peers, the episode store, where to listen, and the core's settings."""

from __future__ import annotations

from dataclasses import dataclass, field

from att_wire.observation import DEFAULT_MAX_INSTRUCTION_CHARS
from services.common.server import ServerConfig
from services.gateway.settings import GatewaySettings


@dataclass
class GatewayServiceConfig:
    """The gateway: its four peers, their deadlines, the episode table, the episode store, where to listen."""

    embedding_target: str = field(
        default="127.0.0.1:50052",
        metadata={
            "help": "embedding service host:port, or its replicas: host:port,host:port or dns:///name:port "
            "(resolved every 10 s, a replica per address); Embed goes to each in turn"
        },
    )
    router_target: str = field(
        default="127.0.0.1:50054",
        metadata={"help": "router service host:port (unused with route_in_process)"},
    )
    route_in_process: bool = field(
        default=False,
        metadata={
            "help": "route with a router core in this process, on --bundle (scoring, MLP; Think still calls the "
            "embedding service), instead of calling the router service: the gateway->router and router->scoring "
            "hops go. The gateway then also serves att.v1.Router (ReloadBundle, GetBundleInfo) and exports the "
            "router's and the score metrics"
        },
    )
    bundle: str = field(
        default="",
        metadata={
            "help": "calibration bundle path, for route_in_process; empty: collection mode (StartEpisode refused "
            "until a ReloadBundle)"
        },
    )
    bundle_root: str = field(
        default="",
        metadata={
            "help": "the folder whose bundles ReloadBundle (with route_in_process) and ShadowBundle load, by "
            "name; empty: $ATT_CACHE_DIR/bundles"
        },
    )
    monitor_bundle: str = field(
        default="",
        metadata={
            "help": "a calibration bundle with a run-time monitor (att calibrate --monitor): every Step of an "
            "acting episode is scored and an alarm acts by --on-alarm; empty: no monitor"
        },
    )
    think_timeout_s: float = field(
        default=120.0, metadata={"help": "deadline of a Think call with route_in_process, seconds"}
    )
    think_max_new_tokens: int = field(
        default=0, metadata={"help": "Think generation cap with route_in_process; 0 = the server's default"}
    )
    policy_target: str = field(
        default="127.0.0.1:50055",
        metadata={
            "help": "policy service host:port, or its replicas as for embedding_target: an episode stays on the "
            "replica of its first chunk while it is alive and moves to a live one otherwise"
        },
    )
    scoring_target: str = field(
        default="", metadata={"help": "scoring service host:port; only to wait for it at startup (optional)"}
    )
    settings: GatewaySettings = field(
        default_factory=GatewaySettings,
        metadata={"flatten": True, "help": "the gateway core's deadlines, episode table and fail-safe"},
    )
    episode_store: str = field(
        default="", metadata={"help": "directory of the append-only episode store; empty = do not record"}
    )
    max_instruction_chars: int = field(
        default=DEFAULT_MAX_INSTRUCTION_CHARS, metadata={"help": "longest instruction accepted"}
    )
    startup_timeout_s: float = field(
        default=900.0, metadata={"help": "how long to wait for the peers to be SERVING at startup, seconds"}
    )
    # Each request waits on its peers (a Think may take seconds), so more threads than ServerConfig's default.
    server: ServerConfig = field(
        default_factory=lambda: ServerConfig(max_workers=64), metadata={"help": "gRPC server"}
    )

    def __post_init__(self) -> None:
        required = ("embedding_target", "policy_target") + (
            () if self.route_in_process else ("router_target",)
        )
        for name in required:
            if not getattr(self, name):
                raise ValueError(f"{name}: must not be empty")
        if self.think_max_new_tokens < 0:
            raise ValueError(f"think_max_new_tokens: must be >= 0, got {self.think_max_new_tokens}")
        for name in ("startup_timeout_s", "think_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.max_instruction_chars < 1:
            raise ValueError(f"max_instruction_chars: must be >= 1, got {self.max_instruction_chars}")
