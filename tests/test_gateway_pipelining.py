# ruff: noqa: F811  (the world fixture imported from test_gateway)
"""Pipelined Step on the gateway: timesteps on the wire, one Step in flight per episode, chunks of
different episodes never mixed. Real gateway, scoring and router servers on loopback, synthetic peers."""

from __future__ import annotations

import threading

import grpc
import numpy as np
import pytest
from test_gateway import _start_stack, _stop_stack, world  # noqa: F401  (world is a fixture)

from att_wire.observation import observation_dict_to_proto
from att_wire.pb import gateway_pb2, gateway_pb2_grpc
from services.gateway.timesteps import committed_leftover


@pytest.fixture
def stack(world, tmp_path):
    stack, client = _start_stack(world, tmp_path)
    yield stack, client
    _stop_stack(stack, client)


def _step_request(episode_id: str, observation: dict, timestep: int | None) -> gateway_pb2.StepRequest:
    request = gateway_pb2.StepRequest(
        episode_id=episode_id, observation=observation_dict_to_proto(observation)
    )
    if timestep is not None:
        request.timestep = timestep
    return request


def test_step_says_from_which_timestep_its_actions_apply(stack, world):
    stack, client = stack
    obs = world["backbone"].observation("act task")
    episode = client.start_episode(obs).episode_id
    chunk = client.step_at(episode, obs, 5)
    assert chunk.from_timestep == 5 and chunk.step_index == 1 and chunk.actions.shape == (10, 7)
    assert client.step_at(episode, obs, 5).from_timestep == 5  # the same timestep again: a retry, answered
    assert client.step_at(episode, obs, 12).from_timestep == 12
    stub = gateway_pb2_grpc.GatewayStub(client.channel)
    legacy = stub.Step(_step_request(episode, obs, None), timeout=5)  # the synchronous clients of before
    assert not legacy.HasField("actions_from_timestep") and legacy.step_index == 4
    with pytest.raises(grpc.RpcError) as err:
        client.step_at(episode, obs, 11)
    assert err.value.code() == grpc.StatusCode.OUT_OF_RANGE
    assert "timestep: 11 is before the episode's previous Step at timestep 12" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        stub.Step(_step_request(episode, obs, -1), timeout=5)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details() == "timestep: must be >= 0, got -1"
    assert client.step_at(episode, obs, 12).step_index == 5  # the refused ones changed nothing
    assert client.end_episode(episode, success=True).steps == 5


def test_a_second_step_in_flight_is_refused_and_the_first_still_answers(stack, world):
    stack, client = stack
    policy = stack["policy"].controls
    obs = world["backbone"].observation("act task")
    episode = client.start_episode(obs).episode_id
    other = client.start_episode(obs).episode_id
    stub = gateway_pb2_grpc.GatewayStub(client.channel)
    called = policy.calls.get("PredictChunk", 0)
    policy.release.clear()  # the policy hangs: the first Step stays in flight
    try:
        first = stub.Step.future(_step_request(episode, obs, 20), timeout=10)
        assert policy.wait_called("PredictChunk", called + 1, timeout_s=10)
        with pytest.raises(grpc.RpcError) as err:
            client.step_at(episode, obs, 25)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert f"episode {episode} already has a Step in flight" in err.value.details()
        # Another episode is not held up by this one's Step: its own reaches the policy too.
        second = stub.Step.future(_step_request(other, obs, 20), timeout=10)
        assert policy.wait_called("PredictChunk", called + 2, timeout_s=10)
    finally:
        policy.release.set()
    assert first.result().actions_from_timestep == 20 and first.result().step_index == 1
    assert second.result().step_index == 1
    assert client.step_at(episode, obs, 25).step_index == 2  # once the first answered, the next is taken


def test_chunks_of_concurrent_episodes_never_mix(stack, world):
    stack, client = stack
    stack["policy"].servicer.echo_state = True  # each chunk carries its observation's state[0]
    backbone = world["backbone"]
    errors: list[BaseException] = []
    barrier = threading.Barrier(4)

    def episode(i: int) -> None:
        try:
            first = backbone.observation("act task", seed=100 + i)
            eid = client.start_episode(first).episode_id
            barrier.wait(timeout=10)  # every episode steps at once
            for t in range(1, 6):
                obs = backbone.observation("act task", seed=1000 * i + t)
                chunk = client.step_at(eid, obs, 10 * t)
                assert chunk.from_timestep == 10 * t
                np.testing.assert_array_equal(chunk.actions[:, 0], np.float32(obs["state"][0]))
            client.end_episode(eid, success=True)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=episode, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors[:2]


def test_rtc_forwards_the_committed_leftover_of_the_chunk_handed_out(stack, world):
    """A hand-made timeline: the gateway sends the policy the actions of the chunk it handed out last that the
    robot has not executed at the Step's timestep, with the delay cut to their number."""
    stack, client = stack
    policy = stack["policy"].servicer
    policy.echo_state = True  # actions[:, 0] = the observation's state[0], actions[i, 1] = i
    backbone = world["backbone"]
    first_obs = backbone.observation("act task", seed=1)
    started = client.start_episode(first_obs)
    episode, first = started.episode_id, np.asarray(started.first_chunk)

    def sent() -> tuple[np.ndarray | None, int]:
        return policy.rtc_requests[-1]

    obs = backbone.observation("act task", seed=2)
    chunk4 = client.step_at(episode, obs, 4, rtc=True, inference_delay_steps=2).actions  # 4 of 10 executed
    prefix, delay = sent()
    np.testing.assert_array_equal(prefix, first[4:])
    assert delay == 2
    client.step_at(episode, backbone.observation("act task", seed=3), 7, rtc=True, inference_delay_steps=9)
    prefix, delay = sent()
    np.testing.assert_array_equal(prefix, chunk4[3:])  # the Step at 4's chunk, 3 of it executed
    assert delay == 7  # at most the 7 left
    client.step_at(episode, backbone.observation("act task", seed=3), 7, rtc=True)  # a retry of the Step at 7
    np.testing.assert_array_equal(sent()[0], chunk4[3:])  # still the chunk before its first try
    client.step_at(episode, obs, 30, rtc=True)  # the chunk ran out: nothing committed, a plain chunk
    assert sent() == (None, 0)
    client.step_at(episode, obs, 31)  # without rtc nothing is sent
    assert sent() == (None, 0)

    stub = gateway_pb2_grpc.GatewayStub(client.channel)
    bad = [
        (_step_request(episode, obs, None), {"rtc": True}, "timestep: is required with rtc"),
        (
            _step_request(episode, obs, 32),
            {"rtc": True, "inference_delay_steps": -1},
            "inference_delay_steps: must be >= 0, got -1",
        ),
        (
            _step_request(episode, obs, 32),
            {"inference_delay_steps": 2},
            "inference_delay_steps: only with rtc",
        ),
    ]
    for request, fields, message in bad:
        for name, value in fields.items():
            setattr(request, name, value)
        with pytest.raises(grpc.RpcError) as err:
            stub.Step(request, timeout=5)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.details().startswith(message)

    policy.rtc_supported = False  # a backbone without RTC: refused with the reason, the episode goes on
    with pytest.raises(grpc.RpcError) as err:
        client.step_at(episode, obs, 33, rtc=True)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert err.value.details() == "rtc: the policy cannot: synthetic backbone has no real-time chunking"
    assert client.step_at(episode, obs, 34).from_timestep == 34
    assert client.end_episode(episode, success=True).steps == 6


def test_committed_leftover():
    chunk = np.arange(10, dtype=np.float32).reshape(5, 2)
    np.testing.assert_array_equal(committed_leftover((chunk, 3), 5), chunk[2:])
    np.testing.assert_array_equal(committed_leftover((chunk, 3), 3), chunk)
    assert committed_leftover((chunk, 3), 8) is None  # all executed
    assert committed_leftover((chunk, 3), 2) is None  # the chunk starts later
    assert committed_leftover(None, 2) is None
