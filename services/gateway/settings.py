"""The gateway core's settings: the deadlines of its calls, the episode table, the fail-safe, the first chunk and
the run-time monitor's alarm (flags of ``python -m services.gateway``, through GatewayServiceConfig.settings)."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.gateway.monitoring import ON_ALARM


@dataclass(frozen=True)
class GatewaySettings:
    embed_timeout_s: float = field(default=30.0, metadata={"help": "deadline of an Embed call, seconds"})
    route_timeout_s: float = field(
        default=180.0, metadata={"help": "deadline of a Route call (scoring, MLP and any Think), seconds"}
    )
    policy_timeout_s: float = field(
        default=60.0, metadata={"help": "deadline of a PredictChunk call, seconds"}
    )
    reset_timeout_s: float = field(default=5.0, metadata={"help": "deadline of a policy Reset call, seconds"})
    on_downstream_failure: str = field(
        default="abstain",
        metadata={
            "help": "at StartEpisode: 'abstain' (answer Abstain with the reason) or 'error' (fail the RPC)"
        },
    )
    episode_ttl_s: float = field(default=600.0, metadata={"help": "an episode idle this long expires"})
    ended_ttl_s: float = field(
        default=600.0, metadata={"help": "ended episodes are remembered this long (then NOT_FOUND)"}
    )
    max_episodes: int = field(default=10_000, metadata={"help": "open episodes at most"})
    max_open_episodes_per_token: int | None = field(
        default=None,
        metadata={
            "help": "open episodes at most per caller (its token's name, or without tokens its host); beyond "
            "it StartEpisode answers RESOURCE_EXHAUSTED until one ends or expires. Unset = no cap"
        },
    )
    chunk_length: int = field(
        default=0, metadata={"help": "actions per chunk asked of the policy; 0 = its own"}
    )
    act_with_enriched_instruction: bool = field(
        default=True,
        metadata={"help": "after Think resolves to Act, run the policy on the enriched instruction"},
    )
    answer_margin_s: float = field(
        default=0.1,
        metadata={"help": "seconds kept from the caller's deadline to answer Abstain if a peer hangs"},
    )
    on_alarm: str = field(
        default="stop",
        metadata={
            "help": "what a run-time monitor alarm does (a bundle with a monitor given): 'stop' (end the episode "
            "with Abstain, reason monitor), 'think' (the episode's one Think, re-score, go on or stop), 'log'"
        },
    )
    actions_per_chunk: int = field(
        default=0,
        metadata={
            "help": "actions the robot executes of each chunk before it asks for the next (att sim / att robot "
            "--actions-per-chunk), for the monitor's env-step count and chunk disagreement; 0 = the whole chunk",
            "aliases": ("monitor-actions-per-chunk",),
        },
    )
    speculative_first_chunk: bool = field(
        default=False,
        metadata={
            "help": "start the first PredictChunk together with Embed (its chunk is returned only on Act; on "
            "Abstain it is dropped and the policy's episode Reset); off by itself when the policy is served by "
            "the embedding service (its first chunk reuses Embed's vision pass, so it must come after Embed)"
        },
    )
    replica_name: str = field(
        default="",
        metadata={
            "help": "this gateway's name among replicas (the pod name on Kubernetes): named in NOT_FOUND for an "
            "episode this replica does not hold, which tells the client to retry against the same address"
        },
    )

    def __post_init__(self) -> None:
        for name in (
            "embed_timeout_s",
            "route_timeout_s",
            "policy_timeout_s",
            "reset_timeout_s",
            "episode_ttl_s",
            "ended_ttl_s",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.on_downstream_failure not in ("abstain", "error"):
            raise ValueError(
                f"on_downstream_failure: must be 'abstain' or 'error', got {self.on_downstream_failure!r}"
            )
        if self.max_episodes < 1:
            raise ValueError(f"max_episodes: must be >= 1, got {self.max_episodes}")
        if self.max_open_episodes_per_token is not None and self.max_open_episodes_per_token < 1:
            raise ValueError(
                f"max_open_episodes_per_token: must be >= 1 or unset, got {self.max_open_episodes_per_token}"
            )
        if self.chunk_length < 0:
            raise ValueError(f"chunk_length: must be >= 0, got {self.chunk_length}")
        if self.on_alarm not in ON_ALARM:
            raise ValueError(f"on_alarm: must be one of {', '.join(ON_ALARM)}, got {self.on_alarm!r}")
        if self.actions_per_chunk < 0:
            raise ValueError(f"actions_per_chunk: must be >= 0, got {self.actions_per_chunk}")
        if not 0 <= self.answer_margin_s < self.embed_timeout_s:
            raise ValueError(f"answer_margin_s: must be in [0, embed_timeout_s), got {self.answer_margin_s}")

    @property
    def fail_with_error(self) -> bool:
        """A failing peer fails StartEpisode instead of making it Abstain."""
        return self.on_downstream_failure == "error"
