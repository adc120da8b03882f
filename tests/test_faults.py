"""The fault campaign (bench/faults.py) on a real `att stack up`, and the episode store's durability on its own.

The stack's processes are killed and stopped by the pids the supervisor recorded, never by name. One stack
serves the whole module (starting one takes one to three minutes on 2 busy cores); each fault leaves it healthy
for the next (each restarts what it killed). bench/faults.py runs the whole campaign (all four downstream kills,
three hangs); here, to keep the file short: the policy (the Step path) and scoring kills (embedding and policy
take the longest to restart), the embedding hang, the gateway killed in EndEpisode, the store full (where a tmpfs
can be mounted: as root) and read-only, and the broken reloads.
"""

from __future__ import annotations

import errno
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from att_wire.channel import create_channel
from bench import faults
from services.common.grpc_peers import call_peer, call_reconnecting
from services.common.peers import PeerError
from services.gateway.store import TMP_PREFIX, EpisodeRecord, EpisodeStore, StoreWriteError


def _record(episode_id: str = "ep-1") -> EpisodeRecord:
    return EpisodeRecord(episode_id, np.arange(4, dtype=np.float32), np.ones(3, np.float32), True)


# ---- the store on its own ------------------------------------------------------------------------------------


def test_a_crash_leftover_temp_file_is_removed_when_the_store_opens(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "episodes")
    kept = store.append(_record("kept"))
    partial = tmp_path / "episodes" / f"{TMP_PREFIX}abc.npz"
    partial.write_bytes(b"PK\x03\x04 half a zip")  # what a writer killed before its rename leaves
    reopened = EpisodeStore(tmp_path / "episodes")
    assert not partial.exists()
    assert reopened.shards() == [kept]
    assert [r["episode_id"] for r in reopened.records()] == ["kept"]


def test_a_store_that_cannot_write_raises_and_leaves_nothing(tmp_path: Path) -> None:
    store = EpisodeStore(tmp_path / "episodes")
    store.append(_record("before"))
    # The shard's parent is no directory any more (root ignores chmod, so this is how a read-only store is
    # made here without mount rights).
    shutil.move(tmp_path / "episodes", tmp_path / "moved")
    (tmp_path / "episodes").write_text("not a directory")
    with pytest.raises(StoreWriteError) as err:
        store.append(_record("lost"))
    assert err.value.errno == errno.ENOTDIR and "shard not written" in str(err.value)
    assert [r["episode_id"] for r in EpisodeStore(tmp_path / "moved").records()] == ["before"]


def test_a_failing_fsync_leaves_no_shard_and_no_temp_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = EpisodeStore(tmp_path / "episodes")

    def full(fd: int) -> None:  # what a full disk answers when the data reaches it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(StoreWriteError) as err:
        store.append(_record())
    assert err.value.errno == errno.ENOSPC
    assert list((tmp_path / "episodes").iterdir()) == []


# ---- a peer that comes back ---------------------------------------------------------------------------------


def _health_server(port: int) -> tuple[grpc.Server, int]:
    from concurrent.futures import ThreadPoolExecutor

    from grpc_health.v1 import health, health_pb2_grpc

    server = grpc.server(ThreadPoolExecutor(2))
    health_pb2_grpc.add_HealthServicer_to_server(health.HealthServicer(), server)
    bound = server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    return server, bound


def test_a_call_to_a_restarted_peer_waits_for_the_reconnect_and_a_dead_one_fails_as_unavailable() -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    server, port = _health_server(0)
    channel = create_channel(f"127.0.0.1:{port}")
    stub = health_pb2_grpc.HealthStub(channel)

    def check(timeout: float) -> object:
        return stub.Check(health_pb2.HealthCheckRequest(), timeout=timeout)

    try:
        call_peer("peer", 10, check)
        server.stop(None).wait()
        with pytest.raises(PeerError) as err:  # down: its own failure, not the wait's deadline
            call_reconnecting(channel, "peer", 10, check)
        assert err.value.kind == "unavailable"
        server, _ = _health_server(port)  # back on the same port, the channel still in its reconnect backoff
        assert call_reconnecting(channel, "peer", 10, check).status == health_pb2.HealthCheckResponse.SERVING
    finally:
        server.stop(None)
        channel.close()


# ---- the campaign on a real stack -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    run = faults.start_campaign(tmp_path_factory.mktemp("faults"))
    try:
        yield run
    finally:
        faults.stop_campaign(run)


def _assert_ok(result: Any) -> None:
    assert result.ok, faults.table([result])
    assert result.lost == 0


@pytest.mark.slow
@pytest.mark.parametrize("how", ["truncated", "checksum", "truncated-rehashed"])
def test_a_broken_bundle_is_refused_and_the_old_one_keeps_serving(campaign: Any, how: str) -> None:
    result = faults.reload_broken(campaign, how)
    _assert_ok(result)
    assert "FAILED_PRECONDITION" in result.saw


@pytest.mark.slow
@pytest.mark.parametrize("name", ["embedding"])
def test_a_hung_downstream_keeps_the_deadlines_and_leaks_nothing(campaign: Any, name: str) -> None:
    _assert_ok(faults.stop_downstream(campaign, name))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["scoring", "policy"])
def test_a_killed_downstream_abstains_then_recovers_without_a_gateway_restart(
    campaign: Any, name: str
) -> None:
    gateway = campaign.pid("gateway")
    killed = campaign.pid(name)
    result = faults.kill_downstream(campaign, name)
    _assert_ok(result)
    assert campaign.pid("gateway") == gateway and campaign.pid(name) != killed


@pytest.mark.slow
def test_a_gateway_killed_in_end_episode_loses_no_acknowledged_outcome(campaign: Any) -> None:
    result = faults.kill_gateway_in_end(campaign)
    _assert_ok(result)
    store = EpisodeStore(campaign.fs.store)
    assert not list(campaign.fs.store.glob(f"{TMP_PREFIX}*"))
    assert campaign.acked <= {r["episode_id"] for r in store.records()}


@pytest.mark.slow
@pytest.mark.parametrize("how", ["full", "read-only"])
def test_an_unwritable_store_says_recorded_false_and_keeps_the_past(campaign: Any, how: str) -> None:
    if how == "full" and not campaign.fs.mounted:
        pytest.skip("a full disk needs a file system of its own: mounting a tmpfs needs root")
    if how == "read-only" and not campaign.fs.mounted and os.geteuid() == 0:
        pytest.skip("root ignores chmod and this process cannot mount: no read-only store to make")
    before = {r["episode_id"] for r in EpisodeStore(campaign.fs.store).records()}
    result = faults.store_unwritable(campaign, how)
    _assert_ok(result)
    assert before <= {r["episode_id"] for r in EpisodeStore(campaign.fs.store).records()}
