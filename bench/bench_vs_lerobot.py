"""Per-observation overhead of a policy call beyond the model's own compute, side by side with lerobot's
async-inference PolicyServer: the same tiny random-weight SmolVLA checkpoint (a copy whose camera
features say the frame size, so that both servers take the frames as they are), the same observations (two
cameras), requests alternating between our policy service (PredictChunk), the gateway's Step (one hop more,
synthetic routing peers) and lerobot's server (SendObservations + GetActions, its pickle protocol, in this
process only) in one run.

Overhead = the client's round trip minus the time spent inside the policy's ``predict_action_chunk`` (timed in
each server's own policy object). Then, for our path in this process without gRPC, where the time goes: the
observation's protobuf encoding and parse, validation to numpy views, the image digest behind the shared vision
pass, numpy -> torch and the policy's preprocessor, and the chunk's way back.

    .venv/bin/python -m bench.bench_vs_lerobot [--sizes 256x256,480x640] [--requests 20]

What random weights cannot show: nothing here depends on them; the model's compute is excluded by design.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pickle  # noqa: S403  lerobot's own protocol, spoken only to its server in this process
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import grpc  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from att_wire.client import GatewayClient, PolicyClient  # noqa: E402
from att_wire.observation import DecodedObservation, observation_dict_to_proto, observation_from_proto  # noqa: E402
from att_wire.pb import tensor_pb2  # noqa: E402
from att_wire.tensors import to_proto  # noqa: E402
from backbone import BackboneConfig, load_backbone  # noqa: E402
from backbone import base as backbone_base  # noqa: E402
from backbone.base import observation_digest  # noqa: E402
from services.common.config import cache_dir  # noqa: E402
from services.common.server import ServerConfig  # noqa: E402
from services.policy.backend import LerobotPolicyBackend  # noqa: E402
from services.policy.server import PolicyServiceConfig, build_policy_server  # noqa: E402
from testing.checkpoints import tiny_smolvla_checkpoint  # noqa: E402
from testing.synthetic import (  # noqa: E402
    SyntheticBackbone,
    cached_synthetic_bundle,
    embeddings_by_decision,
    start_chain,
)
from tools.stack.config import free_port  # noqa: E402

INSTRUCTION = "pick up the black bowl and place it on the plate"
CAMERAS = ("image", "wrist_image")


def checkpoint_for(source: Path, size: tuple[int, int], out: Path) -> Path:
    """A copy of ``source`` whose camera features are ``size`` (the weights do not depend on it: SmolVLA resizes
    every frame to its own resize_imgs_with_padding)."""
    dst = out / f"tiny_smolvla_{size[0]}x{size[1]}" / "policy"
    shutil.copytree(source, dst)
    marker = source.parent / "fixture.json"
    if marker.is_file():
        shutil.copy(marker, dst.parent / "fixture.json")
    config = json.loads((dst / "config.json").read_text())
    for cam in CAMERAS:
        config["input_features"][f"observation.images.{cam}"]["shape"] = [3, *size]
    (dst / "config.json").write_text(json.dumps(config))
    return dst


class ComputeTimer:
    """Wraps a policy's predict_action_chunk: the seconds of the last call (the model's compute)."""

    def __init__(self, policy: Any) -> None:
        self.last = 0.0
        inner = policy.predict_action_chunk

        def timed(*args: Any, **kwargs: Any) -> Any:
            t = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.last = time.perf_counter() - t

        policy.predict_action_chunk = timed


def observations(size: tuple[int, int], n: int) -> list[DecodedObservation]:
    rng = np.random.default_rng(0)
    return [
        DecodedObservation(
            images={c: rng.integers(0, 256, (*size, 3), dtype=np.uint8) for c in CAMERAS},
            state=rng.normal(size=8).astype(np.float32),
            instruction=INSTRUCTION,
        )
        for _ in range(n)
    ]


class LerobotSide:
    """lerobot's async-inference PolicyServer on loopback and a minimal client of it."""

    def __init__(self, checkpoint: Path, size: tuple[int, int]) -> None:
        from lerobot.async_inference.configs import PolicyServerConfig
        from lerobot.async_inference.helpers import RemotePolicyConfig
        from lerobot.async_inference.policy_server import PolicyServer
        from lerobot.transport import services_pb2, services_pb2_grpc
        from lerobot.utils.feature_utils import hw_to_dataset_features

        self.pb = services_pb2
        port = free_port()
        # inference_latency 0: the server would otherwise pad each answer to 1/fps.
        self.servicer = PolicyServer(
            PolicyServerConfig(host="127.0.0.1", port=port, inference_latency=0.0, obs_queue_timeout=10.0)
        )
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        services_pb2_grpc.add_AsyncInferenceServicer_to_server(self.servicer, self.server)
        self.server.add_insecure_port(f"127.0.0.1:{port}")
        self.server.start()
        self.channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        hw = {f"s{i}": float for i in range(8)} | {c: (*size, 3) for c in CAMERAS}
        self.features = hw_to_dataset_features(hw, "observation", use_video=False)
        config = RemotePolicyConfig(
            "smolvla", str(checkpoint), self.features, actions_per_chunk=8, device="cpu"
        )
        self.stub.Ready(services_pb2.Empty(), timeout=30)
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(config)), timeout=300)
        self.compute = ComputeTimer(self.servicer.policy)
        self.timestep = 0

    def call(self, obs: DecodedObservation) -> np.ndarray:
        from lerobot.async_inference.helpers import TimedObservation
        from lerobot.transport.utils import send_bytes_in_chunks

        raw: dict[str, Any] = {f"s{i}": float(v) for i, v in enumerate(obs.state)}
        raw |= dict(obs.images) | {"task": obs.instruction}
        self.timestep += 1
        timed = TimedObservation(time.time(), self.timestep, raw, must_go=True)
        payload = pickle.dumps(timed)
        self.stub.SendObservations(
            send_bytes_in_chunks(payload, self.pb.Observation, silent=True), timeout=60
        )
        answer = self.stub.GetActions(self.pb.Empty(), timeout=60)
        actions = pickle.loads(answer.data)  # noqa: S301  (its own server's answer, in this process)
        return torch.stack([a.get_action() for a in actions]).numpy()

    def close(self) -> None:
        self.channel.close()
        self.server.stop(None)


def digest_with_a_copy(observation: DecodedObservation) -> str:
    """The image digest as it was before this benchmark: each image copied (tobytes) to be hashed."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(observation.images):
        img = np.ascontiguousarray(observation.images[name])
        h.update(name.encode())
        h.update(str(img.shape).encode())
        h.update(img.tobytes())
    return h.hexdigest()


@contextlib.contextmanager
def before_the_changes(backbone: Any) -> Iterator[None]:
    """Our policy service as it was: the digest (with its copies) on every PredictChunk, cached features or not."""
    digest, holds = backbone_base.observation_digest, backbone._holds_features_of
    backbone_base.observation_digest = digest_with_a_copy
    backbone._holds_features_of = lambda episode_id: True
    try:
        yield
    finally:
        backbone_base.observation_digest, backbone._holds_features_of = digest, holds


def measure(call: Callable[[], Any], compute: ComputeTimer) -> tuple[float, float]:
    t = time.perf_counter()
    call()
    total = time.perf_counter() - t
    return total, total - compute.last


def breakdown(backbone: Any, obs: DecodedObservation, repeats: int) -> dict[str, float]:
    """Milliseconds per piece of our PredictChunk path, without gRPC (median of ``repeats``)."""
    info = backbone.info
    from att_wire.observation import ObservationSpec

    spec = ObservationSpec(
        cameras=tuple(info.cameras),
        image_shape=(info.image_height, info.image_width),
        state_dim=info.state_dim,
        require_state=True,
    )
    plain = obs.as_dict()
    wire = observation_dict_to_proto(plain)
    data = wire.SerializeToString()
    decoded = observation_from_proto(wire, spec)
    batch = backbone.to_batch(decoded)
    actions = np.zeros((8, 7), np.float32)
    pieces: dict[str, Callable[[], Any]] = {
        "client: observation dict -> protobuf": lambda: observation_dict_to_proto(plain),
        "protobuf serialize + parse (both ends)": lambda: tensor_pb2.Observation.FromString(
            wire.SerializeToString()
        ),
        "validation, protobuf -> numpy views": lambda: observation_from_proto(wire, spec),
        "image digest, before: each image copied to be hashed": lambda: digest_with_a_copy(decoded),
        "image digest, now: hashed in place (and skipped on a Step)": lambda: observation_digest(decoded),
        "uint8 -> float32 torch, before: a uint8 copy, then float": lambda: [
            torch.from_numpy(np.array(i, copy=True)).permute(2, 0, 1).float().div_(255.0)
            for i in decoded.images.values()
        ],
        "uint8 -> float32 torch, now: one pass": lambda: [
            torch.from_numpy(i.astype(np.float32)).permute(2, 0, 1).div_(255.0)
            for i in decoded.images.values()
        ],
        "numpy -> torch + the policy's preprocessor": lambda: backbone.to_batch(decoded),
        "the policy's predict_action_chunk (compute)": lambda: backbone.policy.predict_action_chunk(batch),
        "chunk -> protobuf": lambda: to_proto(actions),
    }
    out = {}
    for name, fn in pieces.items():
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        out[name] = 1e3 * statistics.median(times)
    out["(observation on the wire, MB)"] = len(data) / 1e6
    return out


@contextlib.contextmanager
def our_side(checkpoint: Path, size: tuple[int, int]) -> Iterator[tuple[Any, Any, Any]]:
    backbone = load_backbone(BackboneConfig(checkpoint=str(checkpoint), noise_seed=0))
    server = build_policy_server(
        PolicyServiceConfig(backbone=BackboneConfig(checkpoint=str(checkpoint)), server=ServerConfig(port=0)),
        backend=LerobotPolicyBackend(backbone),
    )
    synthetic = SyntheticBackbone(
        image_shape=size, cameras=CAMERAS, state_dim=8, action_dim=7, chunk_length=8
    )
    bundle = cached_synthetic_bundle(cache_dir(), synthetic)
    from detector import CalibrationBundle

    synthetic.embeddings[INSTRUCTION] = embeddings_by_decision(CalibrationBundle.load(bundle), synthetic)[0]
    chain = start_chain(synthetic, bundle, policy_target=f"127.0.0.1:{server.port}")
    policy = PolicyClient(f"127.0.0.1:{server.port}", timeout_s=60)
    gateway = GatewayClient(chain.target, timeout_s=60)
    try:
        yield backbone, policy, gateway
    finally:
        policy.close()
        gateway.close()
        chain.stop()
        server.stop()


def run_size(source: Path, size: tuple[int, int], requests: int, tmp: Path) -> None:
    checkpoint = checkpoint_for(source, size, tmp)
    obs = observations(size, requests)
    lerobot = LerobotSide(checkpoint, size)
    try:
        with our_side(checkpoint, size) as (backbone, policy, gateway):
            ours_compute = ComputeTimer(backbone.policy)
            start = gateway.start_episode(obs[0].as_dict())
            assert start.acts, start.reason  # noqa: S101  the synthetic table routes this instruction to Act
            before = "policy service, before (digest with copies on every call)"

            def predict_before(o: DecodedObservation) -> Any:
                with before_the_changes(backbone):
                    return policy.predict_chunk("bench", o.as_dict())

            calls = {
                before: (predict_before, ours_compute),
                "policy service": (lambda o: policy.predict_chunk("bench", o.as_dict()), ours_compute),
                "gateway Step": (lambda o: gateway.step(start.episode_id, o.as_dict()), ours_compute),
                "lerobot PolicyServer": (lerobot.call, lerobot.compute),
            }
            for fn, timer in calls.values():  # warm-up, not counted
                measure(lambda fn=fn: fn(obs[0]), timer)
            rows: dict[str, list[float]] = {name: [] for name in calls}
            names = list(calls)
            for i, o in enumerate(obs):
                k = i % len(names)
                for name in names[k:] + names[:k]:  # the order rotates: none always goes first
                    fn, timer = calls[name]
                    rows[name].append(measure(lambda fn=fn, o=o: fn(o), timer)[1])
            parts = breakdown(backbone, obs[0], repeats=max(5, requests // 2))
    finally:
        lerobot.close()
    med = {name: 1e3 * statistics.median(v) for name, v in rows.items()}
    mb = parts.pop("(observation on the wire, MB)")
    print(
        f"\n### {size[0]}x{size[1]}, two cameras ({mb:.2f} MB an observation on our wire), {requests} requests each\n"
    )
    print("| path | overhead beyond compute, median (ms) | lerobot / this |")
    print("|---|---|---|")
    for name, ms in med.items():
        print(f"| {name} | {ms:.2f} | {med['lerobot PolicyServer'] / ms:.1f}x |")
    print("\nwhere our PredictChunk's time goes (in process, no gRPC; median ms):\n")
    print("| piece | ms |")
    print("|---|---|")
    for name, ms in parts.items():
        print(f"| {name} | {ms:.2f} |")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", default="256x256,480x640", help="camera frame sizes HxW, comma-separated")
    parser.add_argument("--requests", type=int, default=20, help="requests per server and size")
    args = parser.parse_args()
    torch.set_num_threads(1)
    source = tiny_smolvla_checkpoint(cache_dir() / "checkpoints")
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",") if s.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # lerobot's server writes its logs/ into the working directory
        try:
            for size in sizes:
                run_size(source, (size[0], size[1]), args.requests, Path(tmp))
        finally:
            os.chdir(cwd)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
