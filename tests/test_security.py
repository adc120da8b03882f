"""The network boundary on loopback: real TLS with certificates made here by `att certs`, real tokens made by
`att tokens`, the role table, the quotas, and the whole gateway chain over mutual TLS with tokens."""

from __future__ import annotations

import hmac
import json
import shutil
import stat
import threading
from concurrent.futures import ThreadPoolExecutor

import grpc
import pytest
from cryptography import x509
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from att_wire.channel import create_channel
from att_wire.client import GatewayClient, PolicyClient, RouterClient, ScoringClient
from att_wire.pb import embedding_pb2, gateway_pb2, policy_pb2, policy_pb2_grpc, router_pb2, scoring_pb2
from att_wire.services import GATEWAY_SERVICE, POLICY_SERVICE
from detector import CalibrationBundle
from services.common import security
from services.common.config import cache_dir
from services.common.security import (
    METHOD_ROLES,
    SERVICE_TOKEN_ENV,
    SecurityConfigError,
    TokenTable,
    peer_channel_security,
    read_token_file,
)
from services.common.server import ServerConfig, build_server
from services.gateway.settings import GatewaySettings
from testing.synthetic import (
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
    start_synthetic_policy,
)
from tools import cli
from tools.certs import make_certificates
from tools.tokens import add_token

ROLE_NAMES = ("robot", "service", "admin")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA with server and client certificates, and a second CA whose client certificate the first refuses."""
    root = tmp_path_factory.mktemp("pki")
    make_certificates(root / "certs")
    make_certificates(root / "other", hosts=["127.0.0.1"])
    return root


@pytest.fixture(scope="module")
def tokens(pki):
    """A token file with one token per role; name -> token."""
    path = pki / "tokens.json"
    return path, {role: add_token(path, f"{role}-1", role) for role in ROLE_NAMES} | {
        "robot-2": add_token(path, "robot-2", "robot")
    }


def _tls(pki, folder="certs", client=True):
    d = pki / folder
    files = {"tls_ca": d / "ca.pem"}
    if client:
        files |= {"tls_cert": d / "client.pem", "tls_key": d / "client.key"}
    return files


def _code(call):
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value.code(), err.value.details()


# ---- the role table --------------------------------------------------------------------------------------------
def test_every_rpc_in_proto_has_a_role_entry_and_nothing_else_does():
    methods = {
        f"/{service.full_name}/{method.name}"
        for module in (embedding_pb2, gateway_pb2, policy_pb2, router_pb2, scoring_pb2)
        for service in module.DESCRIPTOR.services_by_name.values()
        for method in service.methods
    }
    assert set(METHOD_ROLES) == methods
    assert all(roles and roles <= set(ROLE_NAMES) for roles in METHOD_ROLES.values())
    robot = {m for m, roles in METHOD_ROLES.items() if "robot" in roles}
    assert robot == {
        f"/{GATEWAY_SERVICE}/{m}" for m in ("StartEpisode", "Step", "EndEpisode", "GetBackboneInfo")
    }
    admin = {m for m, roles in METHOD_ROLES.items() if "admin" in roles}
    assert admin == {
        f"/att.v1.{s}/{m}" for s in ("Scoring", "Router") for m in ("ReloadBundle", "GetBundleInfo")
    } | {f"/{GATEWAY_SERVICE}/ShadowBundle"}


# ---- a chain over mutual TLS with tokens ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def chain(pki, tokens):
    """Synthetic embedding + policy, real scoring, router and gateway, all behind mutual TLS and the token file;
    the internal hops present the service token (ATT_SERVICE_TOKEN)."""
    backbone = SyntheticBackbone()
    bundle = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    backbone.embeddings["act task"] = embeddings_by_decision(CalibrationBundle.load(bundle), backbone)[0]
    path, issued = tokens
    with pytest.MonkeyPatch.context() as env:
        env.setenv(SERVICE_TOKEN_ENV, issued["service"])
        started = start_chain(
            backbone,
            bundle,
            server=ServerConfig(tls_dir=str(pki / "certs"), auth_tokens=str(path)),
            settings=GatewaySettings(max_open_episodes_per_token=2),
        )
    yield started, backbone
    started.stop()


def test_gateway_end_to_end_over_mutual_tls_with_a_robot_token(chain, pki, tokens):
    started, backbone = chain
    _, issued = tokens
    obs = backbone.observation("act task")
    with GatewayClient(started.target, timeout_s=10, token=issued["robot"], **_tls(pki)) as client:
        assert client.backbone_info()["backbone_id"] == backbone.backbone_id
        start = client.start_episode(obs)
        assert start.decision == "act", start.reason
        assert client.step(start.episode_id, obs).shape == (backbone.chunk_length, backbone.action_dim)
        assert client.end_episode(start.episode_id, True).steps == 1


def test_mutual_tls_refuses_no_client_certificate_and_one_of_another_ca(chain, pki, tokens):
    started, _ = chain
    robot = tokens[1]["robot"]
    for tls in (_tls(pki, client=False), {"tls_ca": pki / "certs" / "ca.pem", **_other_client(pki)}):
        with GatewayClient(started.target, timeout_s=5, token=robot, **tls) as client:
            code, _ = _code(client.backbone_info)
            assert code == grpc.StatusCode.UNAVAILABLE
    with GatewayClient(started.target, timeout_s=5, token=robot) as plaintext:  # no TLS at all
        assert _code(plaintext.backbone_info)[0] == grpc.StatusCode.UNAVAILABLE


def _other_client(pki):
    return {"tls_cert": pki / "other" / "client.pem", "tls_key": pki / "other" / "client.key"}


def test_a_client_refuses_a_server_of_another_ca_and_a_name_the_certificate_lacks(pki, tmp_path, tokens):
    # Server-only TLS (no ca.pem beside the server's pair): clients need no certificate of their own.
    only_localhost = tmp_path / "localhost"
    make_certificates(only_localhost, hosts=["localhost"])
    (only_localhost / "ca.pem").rename(tmp_path / "ca-of-localhost.pem")
    peer = start_synthetic_policy(SyntheticBackbone(), ServerConfig(tls_dir=str(only_localhost)))
    try:
        port = peer.port
        with PolicyClient(f"localhost:{port}", timeout_s=5, tls_ca=tmp_path / "ca-of-localhost.pem") as ok:
            assert ok.backbone_info()["backbone_id"]
        with PolicyClient(f"127.0.0.1:{port}", timeout_s=5, tls_ca=tmp_path / "ca-of-localhost.pem") as wrong:
            assert (
                _code(wrong.backbone_info)[0] == grpc.StatusCode.UNAVAILABLE
            )  # 127.0.0.1 is not in its SANs
        with PolicyClient(f"localhost:{port}", timeout_s=5, tls_ca=pki / "other" / "ca.pem") as stranger:
            assert _code(stranger.backbone_info)[0] == grpc.StatusCode.UNAVAILABLE
    finally:
        peer.stop()


def test_tokens_none_unknown_wrong_role_and_right_role_for_each_role(chain, pki, tokens):
    started, backbone = chain
    _, issued = tokens
    tls = _tls(pki)
    gateway, scoring = started.target, f"127.0.0.1:{started.scoring.port}"
    router, policy = f"127.0.0.1:{started.router.port}", started.policy.target

    def call(client_type, target, token, method, *args):
        with client_type(target, timeout_s=5, token=token, **tls) as client:
            return getattr(client, method)(*args)

    cases = [  # (client, target, method, args, the roles that may call it)
        (GatewayClient, gateway, "backbone_info", (), {"robot"}),
        (PolicyClient, policy, "backbone_info", (), {"service"}),
        (PolicyClient, policy, "reset", ("e1",), {"service"}),
        (ScoringClient, scoring, "bundle_info", (), {"admin"}),
        # The router's GetBundleInfo is also what the gateway asks at startup: service may ask it too.
        (RouterClient, router, "bundle_info", (), {"admin", "service"}),
    ]
    for client_type, target, method, args, roles in cases:
        for token, expected in (
            (None, grpc.StatusCode.UNAUTHENTICATED),
            ("not-a-token-of-this-file", grpc.StatusCode.UNAUTHENTICATED),
        ):
            code, details = _code(lambda: call(client_type, target, token, method, *args))  # noqa: B023
            assert code == expected, (method, details)
        for role in ROLE_NAMES:
            if role in roles:
                call(client_type, target, issued[role], method, *args)  # answers
                continue
            code, details = _code(lambda: call(client_type, target, issued[role], method, *args))  # noqa: B023
            assert code == grpc.StatusCode.PERMISSION_DENIED, (method, role, details)
            assert f"'{role}-1' has role '{role}'" in details and " or ".join(sorted(roles)) in details
    # admin holds the bundle, not the robot's episodes; and its ReloadBundle passes the boundary to the servicer.
    obs = backbone.observation("act task")
    code, _ = _code(lambda: call(GatewayClient, gateway, issued["admin"], "start_episode", obs))
    assert code == grpc.StatusCode.PERMISSION_DENIED
    code, _ = _code(lambda: call(ScoringClient, scoring, issued["admin"], "reload_bundle", ""))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    code, _ = _code(lambda: call(ScoringClient, scoring, issued["service"], "reload_bundle", ""))
    assert code == grpc.StatusCode.PERMISSION_DENIED


def test_health_and_reflection_stay_open_without_a_token(chain, pki):
    started, _ = chain
    channel = create_channel(started.target, **_tls(pki))
    try:
        health = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=GATEWAY_SERVICE), timeout=5
        )
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        replies = reflection_pb2_grpc.ServerReflectionStub(channel).ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
        )
        names = {s.name for reply in replies for s in reply.list_services_response.service}
        assert GATEWAY_SERVICE in names
    finally:
        channel.close()


def test_open_episodes_per_token_are_capped_and_freed_by_end_and_expiry(chain, pki, tokens):
    started, backbone = chain
    _, issued = tokens
    obs = backbone.observation("act task")
    gateway = started.gateway.gateway
    with (
        GatewayClient(started.target, timeout_s=10, token=issued["robot"], **_tls(pki)) as arm1,
        GatewayClient(started.target, timeout_s=10, token=issued["robot-2"], **_tls(pki)) as arm2,
    ):
        first, second = arm1.start_episode(obs), arm1.start_episode(obs)
        code, details = _code(lambda: arm1.start_episode(obs))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "at most 2 open episodes per token" in details and "robot-1" in details
        other = arm2.start_episode(obs)  # another token has its own quota
        arm1.end_episode(first.episode_id, True)
        third = arm1.start_episode(obs)
        assert gateway.open_episodes_of("robot-1") == 2
        # Expiry frees the quota too: the gateway's clock jumps past the episode TTL.
        real_clock = gateway.clock
        gateway.clock = lambda: real_clock() + gateway.settings.episode_ttl_s + 1
        try:
            gateway.expire_now()
        finally:
            gateway.clock = real_clock
        assert gateway.open_episodes_of("robot-1") == 0 and gateway.open_episodes_of("robot-2") == 0
        arm1.end_episode(arm1.start_episode(obs).episode_id, False)
        for ended in (second, third, other):
            assert _code(lambda: arm1.end_episode(ended.episode_id, True))[0] == grpc.StatusCode.NOT_FOUND  # noqa: B023


def test_an_episode_is_stepped_and_ended_only_by_the_token_that_started_it(chain, pki, tokens):
    started, backbone = chain
    _, issued = tokens
    obs = backbone.observation("act task")
    with (
        GatewayClient(started.target, timeout_s=10, token=issued["robot"], **_tls(pki)) as owner,
        GatewayClient(started.target, timeout_s=10, token=issued["robot-2"], **_tls(pki)) as other,
    ):
        episode = owner.start_episode(obs).episode_id
        for call in (lambda: other.step(episode, obs), lambda: other.end_episode(episode, True)):
            code, details = _code(call)
            assert code == grpc.StatusCode.NOT_FOUND and "never started, or expired" in details
        owner.step(episode, obs)
        assert owner.end_episode(episode, True).steps == 1


# ---- concurrent calls per client -----------------------------------------------------------------------------
class BlockingPolicy(policy_pb2_grpc.PolicyServicer):
    """Reset blocks until released, and says when a call has arrived: calls held in flight, without sleeps."""

    def __init__(self) -> None:
        self.arrived = threading.Semaphore(0)
        self.release = threading.Event()

    def Reset(self, request, context):
        self.arrived.release()
        self.release.wait(timeout=30)
        return policy_pb2.ResetResponse()


def _blocking_server(config):
    servicer = BlockingPolicy()
    _, port, handle = build_server(
        config, lambda s: policy_pb2_grpc.add_PolicyServicer_to_server(servicer, s), [POLICY_SERVICE]
    )
    handle.mark_serving()
    return servicer, f"127.0.0.1:{port}", handle


@pytest.mark.parametrize("with_tokens", [False, True], ids=["by host", "by token"])
def test_concurrent_calls_per_client_are_capped(with_tokens, tmp_path):
    path = tmp_path / "tokens.json"
    token_a, token_b = (add_token(path, name, "service") for name in ("a", "b"))
    config = ServerConfig(max_concurrent_calls_per_client=2, auth_tokens=str(path) if with_tokens else None)
    servicer, target, handle = _blocking_server(config)
    clients = [
        PolicyClient(target, timeout_s=10, token=t if with_tokens else None) for t in (token_a, token_b)
    ]
    try:
        with ThreadPoolExecutor(3) as pool:
            held = [pool.submit(clients[0].reset, f"e{i}") for i in range(2)]
            for _ in held:
                assert servicer.arrived.acquire(timeout=10)
            code, details = _code(lambda: clients[0].reset("e3"))
            assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "at most 2 concurrent calls per client" in details
            if with_tokens:  # another token is another client, not held back by the first one's calls
                held.append(pool.submit(clients[1].reset, "b"))
                assert servicer.arrived.acquire(timeout=10)
            else:  # without tokens the client is the host: every loopback caller shares it
                assert _code(lambda: clients[1].reset("b"))[0] == grpc.StatusCode.RESOURCE_EXHAUSTED
            servicer.release.set()
            for call in held:
                call.result(timeout=10)
        clients[0].reset("after")  # the quota is free again once the calls finished
    finally:
        servicer.release.set()
        for client in clients:
            client.close()
        handle.stop(None)


# ---- startup refusals ----------------------------------------------------------------------------------------
def _no_services(server):
    pass


def test_a_non_loopback_host_without_tls_and_tokens_refuses_to_start(pki, tokens):
    path, _ = tokens
    for config in (
        ServerConfig(host="0.0.0.0"),
        ServerConfig(host="0.0.0.0", tls_dir=str(pki / "certs")),
        ServerConfig(host="0.0.0.0", auth_tokens=str(path)),
    ):
        with pytest.raises(SecurityConfigError, match="not a loopback address") as err:
            build_server(config, _no_services, [])
        assert "--server-allow-insecure-network" in str(err.value)
    for config in (
        ServerConfig(host="0.0.0.0", allow_insecure_network=True),
        ServerConfig(host="0.0.0.0", tls_dir=str(pki / "certs"), auth_tokens=str(path)),
        ServerConfig(host="localhost"),
    ):
        _, port, handle = build_server(config, _no_services, [])
        assert port > 0
        handle.stop(None)


def test_bad_tls_folders_and_token_files_fail_the_start_naming_flag_and_file(pki, tmp_path):
    half = tmp_path / "half"
    half.mkdir()
    shutil.copy(pki / "certs" / "server.pem", half / "server.pem")
    with pytest.raises(SecurityConfigError, match=r"--server-tls-dir: cannot read .*server\.key"):
        build_server(ServerConfig(tls_dir=str(half)), _no_services, [])
    shutil.copy(pki / "other" / "server.key", half / "server.key")
    with pytest.raises(SecurityConfigError, match=r"server\.key is not the key of .*server\.pem"):
        build_server(ServerConfig(tls_dir=str(half)), _no_services, [])
    (half / "server.key").write_text("not a key")
    with pytest.raises(SecurityConfigError, match="not an unencrypted PEM private key"):
        build_server(ServerConfig(tls_dir=str(half)), _no_services, [])
    with pytest.raises(SecurityConfigError, match="has no ca.pem"):
        peer_channel_security(half)
    missing = tmp_path / "missing.json"
    with pytest.raises(SecurityConfigError, match=rf"--server-auth-tokens: cannot read {missing}"):
        build_server(ServerConfig(auth_tokens=str(missing)), _no_services, [])
    bad = tmp_path / "bad.json"
    good_hash = "0" * 64
    for content, message in (
        ("{", "is not JSON"),
        ({"version": 2, "tokens": []}, "version 2 is not 1"),
        (
            {"version": 1, "tokens": [{"name": "a", "role": "root", "sha256": good_hash}]},
            r"tokens\[0\]: role",
        ),
        (
            {"version": 1, "tokens": [{"name": "a", "role": "robot", "sha256": "xyz"}]},
            r"tokens\[0\] \(a\): sha256",
        ),
        (
            {"version": 1, "tokens": [{"name": "a", "role": "robot", "sha256": good_hash, "token": "x"}]},
            "exactly",
        ),
        (
            {"version": 1, "tokens": [{"name": "a", "role": "robot", "sha256": good_hash}] * 2},
            "appears twice",
        ),
    ):
        bad.write_text(content if isinstance(content, str) else json.dumps(content))
        with pytest.raises(SecurityConfigError, match=message) as err:
            read_token_file(bad)
        assert str(bad) in str(err.value)


def test_token_lookup_compares_every_entry_in_constant_time(tokens, monkeypatch):
    path, issued = tokens
    table = TokenTable.load(path)
    compared = []
    real = hmac.compare_digest

    def spy(a, b):
        compared.append((a, b))
        return real(a, b)

    monkeypatch.setattr(security.hmac, "compare_digest", spy)
    assert table.lookup(issued["admin"]).name == "admin-1"
    assert len(compared) == len(table.entries)  # no early exit at the match
    assert table.lookup("nope") is None
    assert len(compared) == 2 * len(table.entries)
    assert all(isinstance(a, bytes) and len(a) == 32 for a, _ in compared)


def test_a_token_over_plaintext_loopback_travels_by_the_client_interceptor(tokens):
    path, issued = tokens
    peer = start_synthetic_policy(SyntheticBackbone(), ServerConfig(auth_tokens=str(path)))
    try:
        with PolicyClient(peer.target, timeout_s=5, token=issued["service"]) as client:
            assert client.backbone_info()["backbone_id"]
            client.reset("e1")
        with PolicyClient(peer.target, timeout_s=5) as anonymous:
            assert _code(anonymous.backbone_info)[0] == grpc.StatusCode.UNAUTHENTICATED
    finally:
        peer.stop()
    with pytest.raises(ValueError, match="token: must be"):
        create_channel("127.0.0.1:1", token="two words")


# ---- att tokens, att certs -----------------------------------------------------------------------------------
def test_att_tokens_add_prints_the_token_alone_and_stores_only_its_hash(tmp_path, capsys):
    path = tmp_path / "tokens.json"
    assert cli.main(["tokens", "add", "--file", str(path), "--name", "arm-1", "--role", "robot"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and out.endswith("\n")
    token = out.strip()
    assert len(token) >= 40 and " " not in token
    assert token not in path.read_text()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert TokenTable.load(path).lookup(token).role == "robot"
    assert cli.main(["tokens", "add", "--file", str(path), "--name", "arm-1", "--role", "admin"]) == 2
    assert "already has a token named 'arm-1'" in capsys.readouterr().err
    assert cli.main(["tokens", "add", "--file", str(path), "--name", "ops", "--role", "admin"]) == 0
    capsys.readouterr()
    assert cli.main(["tokens", "list", "--file", str(path)]) == 0
    listed = capsys.readouterr().out
    assert listed == "arm-1\trobot\nops\tadmin\n"
    assert cli.main(["tokens", "remove", "--file", str(path), "--name", "arm-1"]) == 0
    assert [e.name for e in read_token_file(path)] == ["ops"]
    assert cli.main(["tokens", "remove", "--file", str(path), "--name", "arm-1"]) == 2


def test_att_certs_writes_sans_private_keys_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "certs"
    assert cli.main(["certs", "--out", str(out), "--hosts", "127.0.0.1,gateway"]) == 0
    assert capsys.readouterr().out == ""
    for name in ("ca.key", "server.key", "client.key"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o600
    server = x509.load_pem_x509_certificate((out / "server.pem").read_bytes())
    sans = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert sans.get_values_for_type(x509.DNSName) == ["gateway"]
    before = (out / "ca.pem").read_bytes()
    assert cli.main(["certs", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "ca.pem").read_bytes() == before
    assert cli.main(["certs", "--out", str(out), "--force"]) == 0
    assert (out / "ca.pem").read_bytes() != before
    assert cli.main(["certs", "--out", str(tmp_path / "x"), "--hosts", "bad host!"]) == 2
