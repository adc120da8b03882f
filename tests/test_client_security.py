"""`att sim` and `att robot` against a secured gateway: --tls-ca / --tls-cert / --tls-key / --token (env ATT_TOKEN),
passed to the wire clients, and the token never printed or written into a report.

The secured chain is the synthetic one of testing.synthetic (real scoring, router and gateway servers) in this
process on port 0, every server with mutual TLS (certificates of tools.certs made here) and tokens (tools.tokens),
the gateway's hops with the service token of ATT_SERVICE_TOKEN.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from clients.connection import Connection, connection_from_args
from clients.robot import cli as robot_cli
from clients.sim import cli as sim_cli
from clients.sim.planning import RunConfig, preflight
from services.common.config import cache_dir
from services.common.security import SERVICE_TOKEN_ENV
from services.common.server import ServerConfig
from testing.synthetic import SyntheticBackbone, cached_synthetic_bundle, start_chain


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from tools.certs import make_certificates
    from tools.tokens import add_token

    folder = tmp_path_factory.mktemp("secrets")
    make_certificates(folder / "tls")
    tokens = folder / "tokens.json"
    return {
        "tls": folder / "tls",
        "tokens": tokens,
        "robot": add_token(tokens, "arm-1", "robot"),
        "service": add_token(tokens, "hops", "service"),
    }


def robot_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="att")
    robot_cli.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(
        [
            "robot",
            "--port",
            "/dev/null",
            "--instruction",
            "x",
            "--cameras",
            "front=0",
            "--robot-id",
            "arm",
            *argv,
        ]
    )


def sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="att")
    sim_cli.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["sim", "--suites", "libero_object", "--report", "out", *argv])


def tls_flags(tls: Path) -> list[str]:
    return [
        "--tls-ca",
        str(tls / "ca.pem"),
        "--tls-cert",
        str(tls / "client.pem"),
        "--tls-key",
        str(tls / "client.key"),
    ]


def test_both_clients_take_the_tls_files_and_the_token_from_the_flag_or_att_token(
    secrets: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    tls = secrets["tls"]
    monkeypatch.delenv("ATT_TOKEN", raising=False)
    for parse in (robot_args, sim_args):
        assert connection_from_args(parse()) == Connection()  # nothing given: plaintext, no token
        given = connection_from_args(parse(*tls_flags(tls), "--token", "from-the-flag"))
        assert given == Connection(
            str(tls / "ca.pem"), str(tls / "client.pem"), str(tls / "client.key"), "from-the-flag"
        )
    monkeypatch.setenv("ATT_TOKEN", "from-the-environment")
    assert connection_from_args(robot_args()).token == "from-the-environment"
    assert (
        connection_from_args(sim_args("--token", "from-the-flag")).token == "from-the-flag"
    )  # the flag wins
    config = robot_cli.config_from_args(robot_args("--tls-ca", str(tls / "ca.pem")))
    assert config.connection == Connection(str(tls / "ca.pem"), token="from-the-environment")


def test_the_token_is_never_shown(secrets: dict[str, Any]) -> None:
    token = secrets["robot"]
    connection = Connection(str(secrets["tls"] / "ca.pem"), token=token)
    assert token not in repr(connection) and connection.describe() == "TLS, a token"
    assert Connection().describe() == "plaintext, no token"
    config = robot_cli.config_from_args(robot_args("--token", token))
    assert token not in repr(config)
    run = RunConfig(**dataclasses.asdict(connection))
    assert token not in repr(run) and token not in json.dumps(run.to_dict())  # the report's copy
    assert run.connection.security["token"] == token
    # The worker processes get the token beside the configuration, through the pool's pipe.
    from clients.sim import pool

    pool._worker_init(json.dumps(run.to_dict()), None, token)
    try:
        assert pool._WORKER is not None and pool._WORKER.config.connection == connection
    finally:
        pool._WORKER = None
    # A bad token is refused without being echoed.
    with pytest.raises(ValueError) as err:
        Connection(token="two words secret")
    assert "secret" not in str(err.value)


def test_bad_tls_options_are_refused_naming_the_field(secrets: dict[str, Any], tmp_path: Path) -> None:
    tls = secrets["tls"]
    with pytest.raises(ValueError, match="tls_cert, tls_key: give both"):
        Connection(str(tls / "ca.pem"), tls_cert=str(tls / "client.pem"))
    with pytest.raises(ValueError, match="tls_ca: a client certificate needs the CA"):
        Connection(tls_cert=str(tls / "client.pem"), tls_key=str(tls / "client.key"))
    with pytest.raises(ValueError, match="tls_ca: .*missing.pem is not a file"):
        Connection(str(tmp_path / "missing.pem"))
    # att sim reports it as a run configuration error (exit 2), before any episode.
    assert sim_cli.main(sim_args("--tls-ca", str(tmp_path / "missing.pem"), "--report", str(tmp_path))) == 2


@pytest.fixture(scope="module")
def secured_chain(secrets: dict[str, Any]) -> Iterator[Any]:
    backbone = SyntheticBackbone()
    bundle = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    server = ServerConfig(
        port=0, tls_dir=str(secrets["tls"]), auth_tokens=str(secrets["tokens"]), max_workers=4
    )
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(
            SERVICE_TOKEN_ENV, secrets["service"]
        )  # read when the gateway and router open their hops
        chain = start_chain(backbone, bundle, server=server)
    try:
        yield chain, backbone
    finally:
        chain.stop()


def test_att_robot_and_att_sim_clients_run_an_episode_over_mutual_tls_with_a_robot_token(
    secured_chain: Any, secrets: dict[str, Any]
) -> None:
    chain, backbone = secured_chain
    tls = secrets["tls"]
    robot = Connection(
        str(tls / "ca.pem"), str(tls / "client.pem"), str(tls / "client.key"), secrets["robot"]
    )
    # att sim's preflight, as `att sim --mode routed` runs it.
    infos = preflight(
        RunConfig(modes=("routed",), gateway=chain.target, timeout_s=10, **dataclasses.asdict(robot)),
        cameras=backbone.cameras,
        check_image_size=False,
    )
    assert tuple(infos["routed"]["cameras"]) == tuple(backbone.cameras)
    # att robot's gateway (both deadlines), a whole episode.
    gateway = robot_cli.DeadlineGateway(chain.target, 30, 10, connection=robot)
    try:
        observation = backbone.observation("put the bowl on the plate")
        start = gateway.start_episode(observation)
        assert start.decision in ("act", "abstain") and start.bundle_id  # the router answered: the hops work
        if start.acts:
            assert np.isfinite(gateway.step(start.episode_id, observation)).all()
        gateway.end_episode(start.episode_id, success=True)
    finally:
        gateway.close()


@pytest.mark.parametrize(
    ("change", "code"),
    [
        ({"token": None}, grpc.StatusCode.UNAUTHENTICATED),
        ({"token": "not-a-known-token"}, grpc.StatusCode.UNAUTHENTICATED),
        (
            {"tls_cert": None, "tls_key": None},
            grpc.StatusCode.UNAVAILABLE,
        ),  # mutual TLS: no client certificate
    ],
)
def test_att_robot_without_a_valid_token_or_certificate_is_refused(
    secured_chain: Any, secrets: dict[str, Any], change: dict[str, Any], code: grpc.StatusCode
) -> None:
    chain, backbone = secured_chain
    tls = secrets["tls"]
    robot = Connection(
        str(tls / "ca.pem"), str(tls / "client.pem"), str(tls / "client.key"), secrets["robot"]
    )
    gateway = robot_cli.DeadlineGateway(chain.target, 5, 5, connection=dataclasses.replace(robot, **change))
    try:
        with pytest.raises(grpc.RpcError) as err:
            gateway.start_episode(backbone.observation("put the bowl on the plate"))
        assert err.value.code() == code
    finally:
        gateway.close()
