"""What the gateway's calls raise besides ValueError (bad input, INVALID_ARGUMENT); the servicer maps each to its
status code (services/gateway/servicer.py: ERRORS)."""

from __future__ import annotations

from services.common.peers import PeerError


class EpisodeNotFound(LookupError):
    """No such episode (never started, or expired)."""


class EpisodeStateError(RuntimeError):
    """The episode exists but cannot do this (abstained, ended, failed)."""


class StepInFlight(EpisodeStateError):
    """A Step of this episode is still in flight: a pipelined client asks for one chunk at a time, and the
    policy's per-episode state is sequential."""


class RTCUnavailable(EpisodeStateError):
    """A Step asked for real-time chunking and the policy cannot do it (its backbone has none)."""


class TimestepOutOfOrder(RuntimeError):
    """A Step's observation timestep lies before the episode's previous one (a stale or replayed request)."""


class TooManyEpisodes(RuntimeError):
    """The episode table is full."""


class DownstreamFailure(RuntimeError):
    """A peer failed and the gateway is configured to fail the call instead of abstaining."""

    def __init__(self, error: PeerError):
        super().__init__(str(error))
        self.error = error


class PolicyFailure(RuntimeError):
    """The policy failed during Step; the episode has been ended."""

    def __init__(self, episode_id: str, error: PeerError):
        super().__init__(f"{error}; episode {episode_id} is ended (start a new one)")
        self.episode_id = episode_id
        self.error = error
