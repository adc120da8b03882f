"""services.common: health gating, reflection, metrics, message limits, error mapping, retries, SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from metrics_page import metrics_text

from att_wire.channel import create_channel, retry_service_config
from att_wire.options import ConfigError, parse_config, to_argv
from att_wire.pb import scoring_pb2, scoring_pb2_grpc
from att_wire.services import service_full_name
from att_wire.tensors import from_proto, to_proto
from services.common.errors import handle_errors
from services.common.server import ServerConfig, build_server

ROOT = Path(__file__).resolve().parents[1]
SCORING = service_full_name(scoring_pb2, "Scoring")


class EchoScoring(scoring_pb2_grpc.ScoringServicer):
    """A peer exercising the helpers: Score echoes z_vis, errors on demand; GetBundleInfo fails once."""

    def __init__(self) -> None:
        self.info_calls = 0
        self.reload_calls = 0
        self.lock = threading.Lock()

    @handle_errors(extra={LookupError: grpc.StatusCode.NOT_FOUND})
    def Score(self, request, context):
        z = from_proto(request.z_vis, "z_vis", dtype="float32", ndim=2, finite=True)
        if z.shape[0] == 0:
            raise LookupError("z_vis: no rows")
        if z.shape[1] == 3:
            raise RuntimeError("boom\nsecond line of a traceback")
        if z.shape[1] == 5:
            context.abort(grpc.StatusCode.NOT_FOUND, "z_vis: five columns are never found")
        return scoring_pb2.ScoreResponse(detector_scores=to_proto(z), bundle_id="echo")

    def GetBundleInfo(self, request, context):
        with self.lock:
            self.info_calls += 1
            first = self.info_calls == 1
        if first:
            context.abort(grpc.StatusCode.UNAVAILABLE, "warming up")
        return scoring_pb2.BundleInfo(bundle_id="echo")

    def ReloadBundle(self, request, context):
        with self.lock:
            self.reload_calls += 1
        context.abort(grpc.StatusCode.UNAVAILABLE, "not now")


@pytest.fixture
def echo_server():
    servicer = EchoScoring()
    config = ServerConfig(metrics_port=0, max_message_bytes=64 * 1024)
    _server, port, handle = build_server(
        config, lambda s: scoring_pb2_grpc.add_ScoringServicer_to_server(servicer, s), [SCORING]
    )
    yield servicer, port, handle
    handle.stop(None)


def _health(channel: grpc.Channel, service: str) -> int:
    stub = health_pb2_grpc.HealthStub(channel)
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status


def test_health_is_not_serving_until_marked(echo_server):
    _servicer, port, handle = echo_server
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        assert _health(channel, SCORING) == health_pb2.HealthCheckResponse.NOT_SERVING
        assert _health(channel, "") == health_pb2.HealthCheckResponse.NOT_SERVING
        handle.mark_serving()
        assert _health(channel, SCORING) == health_pb2.HealthCheckResponse.SERVING
        assert _health(channel, "") == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as err:
            _health(channel, "att.v1.NoSuchService")
        assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_reflection_lists_services(echo_server):
    _servicer, port, _handle = echo_server
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        responses = stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")])
        )
        names = {s.name for r in responses for s in r.list_services_response.service}
    assert {SCORING, "grpc.health.v1.Health"} <= names


def test_error_mapping_and_metrics(echo_server):
    _servicer, port, handle = echo_server
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = scoring_pb2_grpc.ScoringStub(channel)
        ok = stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(np.ones((2, 4), np.float32))), timeout=5)
        assert from_proto(ok.detector_scores, "d").shape == (2, 4)
        cases = {
            "nan": (np.full((1, 4), np.nan, np.float32), grpc.StatusCode.INVALID_ARGUMENT, "z_vis"),
            "dtype": (np.ones((1, 4), np.float64), grpc.StatusCode.INVALID_ARGUMENT, "z_vis"),
            "empty": (np.ones((0, 4), np.float32), grpc.StatusCode.NOT_FOUND, "z_vis: no rows"),
            "explicit": (np.ones((1, 5), np.float32), grpc.StatusCode.NOT_FOUND, "z_vis: five columns"),
            "crash": (np.ones((1, 3), np.float32), grpc.StatusCode.INTERNAL, "RuntimeError: boom"),
        }
        for name, (array, code, detail) in cases.items():
            with pytest.raises(grpc.RpcError) as err:
                stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(array)), timeout=5)
            assert err.value.code() == code, name
            assert detail in err.value.details(), (name, err.value.details())
            assert "Traceback" not in err.value.details() and "second line" not in err.value.details()
        # The server keeps serving after all of that.
        stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(np.ones((1, 4), np.float32))), timeout=5)

    assert handle.metrics_port is not None and handle.metrics_port > 0
    text = metrics_text(handle.metrics_port)
    prefix = f'grpc_server_handled_total{{grpc_code="%s",grpc_method="Score",grpc_service="{SCORING}",grpc_type="unary"}}'
    assert prefix % "OK" + " 2.0" in text
    assert prefix % "INVALID_ARGUMENT" + " 2.0" in text
    assert prefix % "NOT_FOUND" + " 2.0" in text
    assert prefix % "INTERNAL" + " 1.0" in text
    count = f'grpc_server_handling_seconds_count{{grpc_method="Score",grpc_service="{SCORING}",grpc_type="unary"}} 7.0'
    assert count in text


def test_oversized_message_is_resource_exhausted(echo_server):
    _servicer, port, _handle = echo_server
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = scoring_pb2_grpc.ScoringStub(channel)
        big = np.ones((1, 64 * 1024 // 4 + 16), np.float32)  # just over the 64 KiB limit
        with pytest.raises(grpc.RpcError) as err:
            stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(big)), timeout=5)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        stub.Score(scoring_pb2.ScoreRequest(z_vis=to_proto(np.ones((1, 4), np.float32))), timeout=5)


def test_retries_only_idempotent_methods(echo_server):
    servicer, port, _handle = echo_server
    channel = create_channel(f"127.0.0.1:{port}", idempotent=[(SCORING, "GetBundleInfo")])
    with channel:
        stub = scoring_pb2_grpc.ScoringStub(channel)
        assert stub.GetBundleInfo(scoring_pb2.GetBundleInfoRequest(), timeout=5).bundle_id == "echo"
        assert servicer.info_calls == 2  # the first attempt's UNAVAILABLE was retried by gRPC
        with pytest.raises(grpc.RpcError) as err:
            stub.ReloadBundle(scoring_pb2.ReloadBundleRequest(name="x"), timeout=5)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert servicer.reload_calls == 1  # not idempotent: never retried


def test_retry_service_config_shape():
    import json

    cfg = json.loads(retry_service_config([("att.v1.Scoring", ""), ("att.v1.Router", "Classify")]))
    (method_config,) = cfg["methodConfig"]
    assert method_config["name"] == [
        {"service": "att.v1.Scoring"},
        {"service": "att.v1.Router", "method": "Classify"},
    ]
    assert method_config["retryPolicy"]["retryableStatusCodes"] == ["UNAVAILABLE"]
    assert json.loads(retry_service_config([]))["methodConfig"] == []


def test_server_config_validation():
    with pytest.raises(ValueError, match="server.port"):
        ServerConfig(port=70000)
    with pytest.raises(ValueError, match="server.max_workers"):
        ServerConfig(max_workers=0)
    with pytest.raises(ValueError, match="server.metrics_port"):
        ServerConfig(metrics_port=-1)


@dataclass
class _DemoServiceConfig:
    bundle: str = field(default="", metadata={"help": "bundle path"})
    threshold: float | None = field(default=None, metadata={"help": "a float or none"})
    server: ServerConfig = field(default_factory=ServerConfig, metadata={"help": "gRPC server"})


def test_parse_config_nested():
    cfg = parse_config(
        _DemoServiceConfig, ["--bundle", "b.npz", "--server-port", "1234", "--server-metrics-port", "0"]
    )
    assert cfg.bundle == "b.npz" and cfg.threshold is None
    assert cfg.server.port == 1234 and cfg.server.metrics_port == 0 and cfg.server.host == "127.0.0.1"
    assert parse_config(_DemoServiceConfig, ["--threshold", "0.5"]).threshold == 0.5
    with pytest.raises(SystemExit):
        parse_config(_DemoServiceConfig, ["--server-port", "99999"])


_SIGTERM_SCRIPT = """
import sys
from att_wire.pb import scoring_pb2, scoring_pb2_grpc
from att_wire.services import service_full_name
from services.common.server import ServerConfig, build_server, serve_forever
name = service_full_name(scoring_pb2, "Scoring")
server, port, handle = build_server(ServerConfig(), lambda s: scoring_pb2_grpc.add_ScoringServicer_to_server(
    scoring_pb2_grpc.ScoringServicer(), s), [name])
handle.mark_serving()
print(port, flush=True)
serve_forever(server, handle, grace_s=1.0)
print("stopped", flush=True)
"""


def test_sigterm_stops_gracefully():
    proc = subprocess.Popen(
        [sys.executable, "-c", _SIGTERM_SCRIPT],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        port = int(proc.stdout.readline())
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            assert _health(channel, SCORING) == health_pb2.HealthCheckResponse.SERVING
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0
        assert "stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()


@dataclass
class _BusyServiceConfig:
    server: ServerConfig = field(
        default_factory=lambda: ServerConfig(max_workers=32), metadata={"help": "gRPC server"}
    )


def test_parse_config_keeps_a_nested_default_factory():
    assert parse_config(_BusyServiceConfig, []).server.max_workers == 32
    cfg = parse_config(_BusyServiceConfig, ["--server-port", "5"])
    assert (cfg.server.max_workers, cfg.server.port) == (32, 5)
    assert parse_config(_BusyServiceConfig, ["--server-max-workers", "4"]).server.max_workers == 4


@dataclass(frozen=True)
class _Limits:
    max_batch: int = field(default=32, metadata={"help": "most items in one request"})
    strict: bool = field(default=False, metadata={"help": "refuse what is unknown"})


@dataclass
class _RichServiceConfig:
    """Every kind of field to_argv writes: required, optional, bool, tuple, flattened and nested."""

    bundle: str = field(metadata={"help": "required: no default"})
    label: str | None = field(default=None, metadata={"help": "an optional str"})
    threshold: float | None = field(default=0.5, metadata={"help": "an optional float"})
    verbose: bool = field(default=False, metadata={"help": "a bool"})
    cameras: tuple[str, ...] = field(default=("top",), metadata={"help": "a tuple"})
    sizes: tuple[int, ...] = field(default=(), metadata={"help": "a tuple of ints"})
    limits: _Limits = field(default_factory=_Limits, metadata={"flatten": True})
    server: ServerConfig = field(default_factory=lambda: ServerConfig(max_workers=32))

    def __post_init__(self) -> None:
        if not self.bundle:
            raise ValueError("bundle: is required")


def test_to_argv_writes_only_what_differs_and_round_trips():
    default = _RichServiceConfig(bundle="b")
    assert to_argv(default) == ["--bundle=b"]
    assert parse_config(_RichServiceConfig, to_argv(default)) == default
    changed = _RichServiceConfig(
        bundle="b",
        label="left arm",
        threshold=None,
        verbose=True,
        cameras=("wrist", "top"),
        sizes=(-1, 2),
        limits=_Limits(max_batch=4, strict=True),
        server=ServerConfig(port=5, metrics_port=0, max_workers=8, shutdown_grace_s=2),
    )
    argv = to_argv(changed)
    # Flattened settings keep their own names; nested ones get the field's prefix.
    assert "--max-batch=4" in argv and "--strict" in argv and "--server-port=5" in argv
    assert "--threshold=none" in argv and "--verbose" in argv
    assert argv[argv.index("--cameras") : argv.index("--cameras") + 3] == ["--cameras", "wrist", "top"]
    # 8 workers differ from this service's default factory (32), though they are ServerConfig's own default.
    assert "--server-max-workers=8" in argv
    assert parse_config(_RichServiceConfig, argv) == changed
    emptied = _RichServiceConfig(bundle="b", cameras=())
    assert to_argv(emptied) == ["--bundle=b", "--cameras"]
    assert parse_config(_RichServiceConfig, to_argv(emptied)) == emptied


def test_to_argv_refuses_values_that_read_back_as_something_else():
    # An optional str reads "" (and "none") as None: such a value cannot be written, so it is refused.
    for label in ("", "None"):
        with pytest.raises(ValueError, match="--label: .* would be read back as None"):
            to_argv(_RichServiceConfig(bundle="b", label=label))
    with pytest.raises(ValueError, match="--cameras: an item .* would be read as an option"):
        to_argv(_RichServiceConfig(bundle="b", cameras=("-x",)))


def test_parse_config_starts_from_values_and_the_options_given_win():
    values = {"bundle": "wired", "server": ServerConfig(host="0.0.0.0", port=7)}
    cfg = parse_config(_RichServiceConfig, ["--server-port", "9", "--max-batch", "2"], values=values)
    assert cfg.bundle == "wired" and cfg.limits.max_batch == 2
    assert (cfg.server.host, cfg.server.port, cfg.server.max_workers) == ("0.0.0.0", 9, 8)
    assert parse_config(_RichServiceConfig, ["--bundle", "given"], values=values).bundle == "given"


def test_parse_config_can_raise_the_parsers_message_instead_of_exiting():
    with pytest.raises(ConfigError, match="unrecognized arguments: --no-such-flag"):
        parse_config(_RichServiceConfig, ["--bundle=b", "--no-such-flag"], exit_on_error=False)
    with pytest.raises(ConfigError, match="--max-batch: invalid literal"):
        parse_config(_RichServiceConfig, ["--bundle=b", "--max-batch=many"], exit_on_error=False)
    with pytest.raises(ConfigError, match="--verbose: expected true/false"):
        parse_config(_RichServiceConfig, ["--bundle=b", "--verbose=maybe"], exit_on_error=False)
    with pytest.raises(ConfigError, match="bundle: is required"):
        parse_config(_RichServiceConfig, ["--bundle="], exit_on_error=False)
