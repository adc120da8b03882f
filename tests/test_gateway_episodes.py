"""The gateway's episode table on its own (services/gateway/episodes.py): quotas, lookup, expiry, ended episodes
remembered. A hand-driven clock; no servers."""

from __future__ import annotations

import pytest

from detector.constants import Decision
from services.gateway.episodes import Episode, EpisodeState, EpisodeTable
from services.gateway.errors import EpisodeNotFound, TooManyEpisodes
from services.gateway.settings import GatewaySettings


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _episode(episode_id: str, owner: str = "", state: EpisodeState = EpisodeState.ACTING) -> Episode:
    return Episode(
        episode_id=episode_id,
        state=state,
        decision=Decision.ACT,
        initial_decision=Decision.ACT,
        reason="in distribution",
        instruction="pick",
        policy_instruction="pick",
        tags={},
        started_at=0.0,
        last_seen=100.0,
        bundle_id="b1",
        owner=owner,
    )


def _table(**settings) -> tuple[EpisodeTable, Clock, list[Episode]]:
    clock, expired = Clock(), []
    table = EpisodeTable(GatewaySettings(**settings), clock, on_expired=expired.append)
    return table, clock, expired


def _open(table: EpisodeTable, episode_id: str, owner: str = "") -> Episode:
    table.admit(owner)  # the tests name their episodes instead of taking the fresh id
    episode = _episode(episode_id, owner)
    table.add(episode)
    return episode


def test_every_admitted_start_gets_a_fresh_id():
    table, _, _ = _table()
    ids = {table.admit("") for _ in range(100)}
    assert len(ids) == 100 and all(len(i) == 32 and int(i, 16) >= 0 for i in ids)


def test_the_table_is_full_at_max_episodes():
    table, _, _ = _table(max_episodes=2)
    _open(table, "a")
    _open(table, "b")
    assert table.open_episodes() == 2
    with pytest.raises(TooManyEpisodes, match="^episodes: 2 episodes are open; end some first$"):
        table.admit("")
    table.end(table.lookup("a"))
    table.admit("")  # the ended one left room


def test_an_owner_is_held_to_its_quota_and_a_withdrawn_start_frees_it():
    table, _, _ = _table(max_open_episodes_per_token=2)
    _open(table, "a", "robot-1")
    table.admit("robot-1")  # a StartEpisode under way counts
    assert table.open_episodes_of("robot-1") == 2 and table.open_episodes() == 1
    with pytest.raises(TooManyEpisodes) as err:
        table.admit("robot-1")
    assert str(err.value) == (
        "episodes: at most 2 open episodes per token (--max-open-episodes-per-token); robot-1 has 2: end one first"
    )
    table.admit("robot-2")  # another owner has its own
    table.withdraw("robot-1")  # the start under way opened nothing
    assert table.open_episodes_of("robot-1") == 1 and table.open_episodes_of("robot-2") == 1


def test_without_a_quota_nobody_is_counted():
    table, _, _ = _table()
    _open(table, "a", "robot-1")
    assert table.open_episodes_of("robot-1") == 0 and table.open_episodes() == 1


def test_lookup_answers_only_the_owner_and_says_so_as_unknown():
    table, _, _ = _table()
    episode = _open(table, "a", "robot-1")
    assert table.lookup("a") is episode and table.lookup("a", "robot-1") is episode
    with pytest.raises(EpisodeNotFound) as other:
        table.lookup("a", "robot-2")
    with pytest.raises(EpisodeNotFound) as unknown:
        table.lookup("zz")
    assert str(other.value) == "episode_id: no episode 'a' (never started, or expired)"
    assert str(unknown.value) == "episode_id: no episode 'zz' (never started, or expired)"
    with pytest.raises(ValueError, match="^episode_id: must not be empty$"):
        table.lookup("")


def test_a_replica_names_itself_in_not_found():
    table, _, _ = _table(replica_name="gateway-1")
    with pytest.raises(EpisodeNotFound) as err:
        table.lookup("zz")
    assert str(err.value).startswith(
        "episode_id: no episode 'zz' on gateway replica 'gateway-1' (never started, expired, or started on "
        "another replica): retry against the same address"
    )


def test_idle_episodes_expire_and_ended_ones_are_forgotten_later():
    table, clock, expired = _table(episode_ttl_s=10.0, ended_ttl_s=30.0, max_open_episodes_per_token=5)
    idle = _open(table, "idle", "robot-1")
    ended = _open(table, "ended", "robot-1")
    busy = _open(table, "busy", "robot-1")
    table.end(ended)
    clock.now += 11.0
    busy.last_seen = clock.now
    table.sweep()
    assert expired == [idle] and table.get("idle") is None
    assert table.open_episodes() == 1 and table.open_episodes_of("robot-1") == 1  # busy only
    assert table.lookup("ended").state is EpisodeState.ENDED  # remembered: a late call is answered precisely
    clock.now += 25.0  # ended 36 s ago
    busy.last_seen = clock.now
    table.sweep()
    assert table.get("ended") is None and table.get("busy") is busy and expired == [idle]


def test_the_sweep_runs_at_most_once_a_second_unless_forced():
    table, clock, expired = _table(episode_ttl_s=10.0)
    episode = _open(table, "a")
    clock.now += 9.8
    table.sweep()  # not idle long enough yet
    clock.now += 0.7  # idle past the TTL now, but 0.7 s after that sweep
    table.sweep()
    assert expired == []
    table.sweep(force=True)
    assert expired == [episode]


def test_ending_an_expired_episode_counts_it_out_once():
    table, clock, _ = _table(episode_ttl_s=10.0, max_open_episodes_per_token=3)
    episode = _open(table, "a", "robot-1")
    clock.now += 11.0
    table.sweep(force=True)  # expired while its EndEpisode was on the way
    table.end(episode)
    assert episode.state is EpisodeState.ENDED
    assert table.open_episodes() == 0 and table.open_episodes_of("robot-1") == 0
    assert table.episodes() == []
