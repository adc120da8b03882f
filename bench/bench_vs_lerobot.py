"""Per-observation cost of a policy call, side by side with lerobot's async-inference PolicyServer, on links like a
lab's: the same tiny random-weight SmolVLA checkpoint (a copy whose camera features say the frame size, so that
both servers take the frames as they are), the same observations (two cameras; camera-like frames: smooth shapes and sensor noise), requests alternating between
lerobot's server (SendObservations + GetActions, its pickle protocol, in this process only), our policy service
(PredictChunk) and the gateway's Step (one hop more, synthetic routing peers) in one run, each of ours in every
frame encoding asked for. Each server sits behind a toxiproxy proxy of the link (bench/links.py; loopback: none).

Per system, link, frame size and encoding (medians): the bytes of one observation on the wire (our serialized
Observation; lerobot's pickled TimedObservation), the client's round trip (encoding and, with
--resize-at-client, the resize to the backbone's encoder input are inside it), and the overhead beyond compute:
the round trip minus the time inside the policy's ``predict_action_chunk`` (timed in each server's own policy
object). The last line is JSON: {"results": [{"link", "size", "encoding", "system", "sent_size",
"bytes_per_obs", "rtt_ms", "overhead_ms"}, ...]}. --breakdown adds, for our path in this process without gRPC,
where the time goes.

    .venv/bin/python -m bench.bench_vs_lerobot [--links loopback,1gbit,100mbit] [--encodings raw,jpeg,png]
        [--sizes 256x256,480x640] [--requests 5]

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import grpc  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from att_wire.client import GatewayClient, PolicyClient  # noqa: E402
from att_wire.frames import FrameEncoding, encoder_inputs_from_proto  # noqa: E402
from att_wire.observation import (  # noqa: E402
    DecodedObservation,
    observation_dict_to_proto,
    observation_from_proto,
    observation_to_proto,
)
from att_wire.pb import gateway_pb2, policy_pb2, tensor_pb2  # noqa: E402
from att_wire.tensors import from_proto, to_proto  # noqa: E402
from backbone import BackboneConfig, load_backbone  # noqa: E402
from backbone.base import observation_digest  # noqa: E402
from bench.links import LINKS, Link, Toxiproxy, links_from  # noqa: E402
from services.common.config import cache_dir  # noqa: E402
from services.common.server import ServerConfig  # noqa: E402
from services.policy.backend import LerobotPolicyBackend  # noqa: E402
from services.policy.server import PolicyServiceConfig, build_policy_server  # noqa: E402
from testing.checkpoints import tiny_smolvla_checkpoint  # noqa: E402
from testing.synthetic import (  # noqa: E402
    SyntheticBackbone,
    SyntheticChain,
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


def camera_frame(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A frame with a camera's statistics rather than white noise (which no codec compresses): smooth shapes
    (a coarse random grid, bilinearly enlarged) and a little sensor noise."""
    import cv2

    coarse = rng.integers(0, 256, (max(2, size[0] // 40), max(2, size[1] // 40), 3), dtype=np.uint8)
    smooth = cv2.resize(coarse, (size[1], size[0]), interpolation=cv2.INTER_LINEAR).astype(np.int16)
    return np.clip(smooth + rng.normal(0, 3, smooth.shape), 0, 255).astype(np.uint8)


def observations(size: tuple[int, int], n: int) -> list[DecodedObservation]:
    rng = np.random.default_rng(0)
    return [
        DecodedObservation(
            images={c: camera_frame(rng, size) for c in CAMERAS},
            state=rng.normal(size=8).astype(np.float32),
            instruction=INSTRUCTION,
        )
        for _ in range(n)
    ]


class LerobotSide:
    """lerobot's async-inference PolicyServer on loopback and a minimal client of it, dialling ``connect``'s
    target (the server itself, or a shaped link's proxy of it)."""

    encoding = "pickle-raw"  # its own wire: the TimedObservation pickled, frames as raw arrays

    def __init__(self, checkpoint: Path, size: tuple[int, int]) -> None:
        from lerobot.async_inference.configs import PolicyServerConfig
        from lerobot.async_inference.helpers import RemotePolicyConfig
        from lerobot.async_inference.policy_server import PolicyServer
        from lerobot.transport import services_pb2, services_pb2_grpc
        from lerobot.utils.feature_utils import hw_to_dataset_features

        self.pb = services_pb2
        self.grpc_stub = services_pb2_grpc.AsyncInferenceStub
        port = free_port()
        # inference_latency 0: the server would otherwise pad each answer to 1/fps.
        self.servicer = PolicyServer(
            PolicyServerConfig(host="127.0.0.1", port=port, inference_latency=0.0, obs_queue_timeout=10.0)
        )
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        services_pb2_grpc.add_AsyncInferenceServicer_to_server(self.servicer, self.server)
        self.server.add_insecure_port(f"127.0.0.1:{port}")
        self.server.start()
        self.target = f"127.0.0.1:{port}"
        self.channel: grpc.Channel | None = None
        self.connect(self.target)
        hw = {f"s{i}": float for i in range(8)} | {c: (*size, 3) for c in CAMERAS}
        features = hw_to_dataset_features(hw, "observation", use_video=False)
        config = RemotePolicyConfig("smolvla", str(checkpoint), features, actions_per_chunk=8, device="cpu")
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(config)), timeout=300)
        self.compute = ComputeTimer(self.servicer.policy)
        self.timestep = 0

    def connect(self, target: str) -> None:
        """A new channel to ``target``; Ready flushes the server's queues as for any new client."""
        if self.channel is not None:
            self.channel.close()
        self.channel = grpc.insecure_channel(target)
        self.stub = self.grpc_stub(self.channel)
        self.stub.Ready(self.pb.Empty(), timeout=30)

    def call(self, obs: DecodedObservation) -> int:
        """One observation in, its chunk back; the bytes of the observation on the wire."""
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
        assert actions, "lerobot's server answered no actions"
        torch.stack([a.get_action() for a in actions]).numpy()
        return len(payload)

    def close(self) -> None:
        if self.channel is not None:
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


SYSTEMS = ("lerobot PolicyServer", "policy service", "gateway Step")


def encoding_from(name: str, resize_at_client: bool) -> FrameEncoding:
    """``raw``, ``png``, ``jpeg`` (quality 90) or ``jpegNN``."""
    if name.startswith("jpeg") and name[4:].isdigit():
        return FrameEncoding("jpeg", jpeg_quality=int(name[4:]), resize_at_client=resize_at_client)
    return FrameEncoding(name, resize_at_client=resize_at_client)


def client_sizes(
    info: tensor_pb2.BackboneInfo, size: tuple[int, int], encoding: FrameEncoding
) -> dict[str, tuple[int, int]]:
    """Per camera, the size the client resizes its frames to: the backbone's encoder input fitted to ``size``
    where it shrinks the frame and ``encoding.resize_at_client`` (none where the backbone names no encoder
    input)."""
    if not encoding.resize_at_client:
        return {}
    fitted = {cam: e.client_size(*size) for cam, e in encoder_inputs_from_proto(info).items()}
    return {cam: s for cam, s in fitted.items() if s is not None}


@dataclass
class OurServers:
    backbone: Any
    compute: ComputeTimer
    policy_target: str
    gateway_target: str
    info: tensor_pb2.BackboneInfo


def gateway_chain(size: tuple[int, int], policy_target: str, info: tensor_pb2.BackboneInfo) -> SyntheticChain:
    """A gateway on ``policy_target`` with synthetic embedding (the policy's encoder inputs, as an embedding
    service on the same backbone says), real scoring and router, that routes INSTRUCTION to Act."""
    synthetic = SyntheticBackbone(
        image_shape=size,
        cameras=CAMERAS,
        state_dim=8,
        action_dim=7,
        chunk_length=8,
        camera_inputs=tuple(encoder_inputs_from_proto(info).values()),
    )
    bundle = cached_synthetic_bundle(cache_dir(), synthetic)
    from detector import CalibrationBundle

    synthetic.embeddings[INSTRUCTION] = embeddings_by_decision(CalibrationBundle.load(bundle), synthetic)[0]
    return start_chain(synthetic, bundle, policy_target=policy_target)


@contextlib.contextmanager
def our_servers(checkpoint: Path, size: tuple[int, int]) -> Iterator[OurServers]:
    """Our policy service on the checkpoint, and a gateway (synthetic embedding, real scoring and router) on it."""
    backbone = load_backbone(BackboneConfig(checkpoint=str(checkpoint), noise_seed=0))
    server = build_policy_server(
        PolicyServiceConfig(backbone=BackboneConfig(checkpoint=str(checkpoint)), server=ServerConfig(port=0)),
        backend=LerobotPolicyBackend(backbone),
    )
    target = f"127.0.0.1:{server.port}"
    with PolicyClient(target) as probe:
        info = probe.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=30)
    chain = gateway_chain(size, target, info)
    try:
        yield OurServers(backbone, ComputeTimer(backbone.policy), target, chain.target, info)
    finally:
        chain.stop()
        server.stop()


class OurClients:
    """A policy client and a gateway client over one link, with an episode open on the gateway. Each call builds
    its request from the plain observation (resize and encoding inside the timed call) and returns the bytes of
    the observation on the wire."""

    def __init__(
        self, servers: OurServers, policy_target: str, gateway_target: str, first: DecodedObservation
    ):
        self.servers = servers
        self.policy = PolicyClient(policy_target, timeout_s=60)
        self.gateway = GatewayClient(gateway_target, timeout_s=60)
        start = self.gateway.start_episode(first.as_dict())
        assert start.acts, start.reason  # the synthetic table routes this instruction to Act
        self.episode_id = start.episode_id

    def _observation(
        self, obs: DecodedObservation, encoding: FrameEncoding, out: tensor_pb2.Observation
    ) -> int:
        size = next(iter(obs.images.values())).shape[:2]
        sizes = client_sizes(self.servers.info, (size[0], size[1]), encoding)
        observation_to_proto(obs.images, obs.state, obs.instruction, encoding=encoding, sizes=sizes, out=out)
        return out.ByteSize()

    def predict(self, obs: DecodedObservation, encoding: FrameEncoding) -> int:
        request = policy_pb2.PredictChunkRequest(episode_id="bench")
        nbytes = self._observation(obs, encoding, request.observation)
        response = self.policy.stub.PredictChunk(request, timeout=self.policy.timeout_s)
        from_proto(response.actions, "actions", dtype="float32", ndim=2, finite=True)
        return nbytes

    def step(self, obs: DecodedObservation, encoding: FrameEncoding) -> int:
        request = gateway_pb2.StepRequest(episode_id=self.episode_id)
        nbytes = self._observation(obs, encoding, request.observation)
        response = self.gateway.stub.Step(request, timeout=self.gateway.timeout_s)
        from_proto(response.actions, "actions", dtype="float32", ndim=2, finite=True)
        return nbytes

    def close(self) -> None:
        self.gateway.end_episode(self.episode_id, success=False)
        self.policy.close()
        self.gateway.close()


def measure(call: Callable[[], int], compute: ComputeTimer) -> tuple[float, float, int]:
    """(round trip s, round trip minus the model's compute s, bytes of the observation on the wire)."""
    t = time.perf_counter()
    nbytes = call()
    total = time.perf_counter() - t
    return total, total - compute.last, nbytes


def run_link(
    link: Link,
    size: tuple[int, int],
    encodings: list[FrameEncoding],
    obs: list[DecodedObservation],
    lerobot: LerobotSide,
    ours: OurServers,
    proxy: Toxiproxy | None,
) -> list[dict[str, Any]]:
    """Every system and encoding over ``link``, the requests alternating; one row of medians per pair."""

    def route(target: str) -> str:
        return target if proxy is None else proxy.route(target, link)

    lerobot.connect(route(lerobot.target))
    clients = OurClients(ours, route(ours.policy_target), route(ours.gateway_target), obs[0])
    try:
        calls: dict[tuple[str, str], tuple[Callable[[DecodedObservation], int], ComputeTimer]] = {
            (SYSTEMS[0], lerobot.encoding): (lerobot.call, lerobot.compute)
        }
        for enc in encodings:
            calls[(SYSTEMS[1], enc.label())] = (lambda o, enc=enc: clients.predict(o, enc), ours.compute)
            calls[(SYSTEMS[2], enc.label())] = (lambda o, enc=enc: clients.step(o, enc), ours.compute)
        for fn, timer in calls.values():  # warm-up, not counted
            measure(lambda fn=fn: fn(obs[0]), timer)
        samples: dict[tuple[str, str], list[tuple[float, float, int]]] = {key: [] for key in calls}
        keys = list(calls)
        for i, o in enumerate(obs):
            k = i % len(keys)
            for key in keys[k:] + keys[:k]:  # the order rotates: none always goes first
                fn, timer = calls[key]
                samples[key].append(measure(lambda fn=fn, o=o: fn(o), timer))
        sent = client_sizes(ours.info, size, encodings[0]) if encodings else {}
    finally:
        clients.close()
    rows = []
    for (system, encoding), values in samples.items():
        sent_size = size if system == SYSTEMS[0] or not sent else next(iter(sent.values()))
        rows.append(
            {
                "link": link.name,
                "size": f"{size[0]}x{size[1]}",
                "encoding": encoding,
                "system": system,
                "sent_size": f"{sent_size[0]}x{sent_size[1]}",
                "bytes_per_obs": int(statistics.median(v[2] for v in values)),
                "rtt_ms": round(1e3 * statistics.median(v[0] for v in values), 2),
                "overhead_ms": round(1e3 * statistics.median(v[1] for v in values), 2),
            }
        )
    return rows


def run_size(
    source: Path,
    size: tuple[int, int],
    links: list[Link],
    encodings: list[FrameEncoding],
    requests: int,
    tmp: Path,
    proxy: Toxiproxy | None,
    show_breakdown: bool,
) -> list[dict[str, Any]]:
    checkpoint = checkpoint_for(source, size, tmp)
    obs = observations(size, requests)
    lerobot = LerobotSide(checkpoint, size)
    rows: list[dict[str, Any]] = []
    try:
        with our_servers(checkpoint, size) as ours:
            for link in links:
                rows += run_link(link, size, encodings, obs, lerobot, ours, proxy)
            parts = breakdown(ours.backbone, obs[0], repeats=max(5, requests // 2)) if show_breakdown else {}
    finally:
        lerobot.close()
    print(f"\n### {size[0]}x{size[1]}, two cameras, {requests} requests each (medians)\n")
    print(
        "| link | system | encoding | frames sent | bytes per observation | round trip (ms) | overhead beyond compute (ms) |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['link']} | {r['system']} | {r['encoding']} | {r['sent_size']} | {r['bytes_per_obs']:,} "
            f"| {r['rtt_ms']:.2f} | {r['overhead_ms']:.2f} |"
        )
    if parts:
        parts.pop("(observation on the wire, MB)")
        print("\nwhere our PredictChunk's time goes (in process, no gRPC; median ms):\n")
        print("| piece | ms |")
        print("|---|---|")
        for name, ms in parts.items():
            print(f"| {name} | {ms:.2f} |")
    return rows


def run(
    links: list[Link],
    encodings: list[FrameEncoding],
    sizes: list[tuple[int, int]],
    requests: int,
    show_breakdown: bool = False,
) -> list[dict[str, Any]]:
    """The rows of every size and link (toxiproxy started here when a link is shaped)."""
    source = tiny_smolvla_checkpoint(cache_dir() / "checkpoints")
    rows: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        proxy = stack.enter_context(Toxiproxy()) if any(link.shaped for link in links) else None
        tmp = stack.enter_context(tempfile.TemporaryDirectory())
        cwd = os.getcwd()
        os.chdir(tmp)  # lerobot's server writes its logs/ into the working directory
        stack.callback(os.chdir, cwd)
        for size in sizes:
            rows += run_size(source, size, links, encodings, requests, Path(tmp), proxy, show_breakdown)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--links", default="loopback,1gbit,100mbit", help=f"links, comma-separated: {', '.join(LINKS)}"
    )
    parser.add_argument(
        "--encodings", default="raw,jpeg,png", help="our frame encodings: raw, jpeg, jpegNN, png"
    )
    parser.add_argument("--sizes", default="256x256,480x640", help="camera frame sizes HxW, comma-separated")
    parser.add_argument(
        "--requests", type=int, default=5, help="requests per system, encoding, link and size"
    )
    parser.add_argument(
        "--resize-at-client",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="resize frames to the backbone's encoder input before encoding (where it names one)",
    )
    parser.add_argument("--breakdown", action="store_true", help="also where our PredictChunk's time goes")
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        links = links_from(args.links)
        encodings = [
            encoding_from(e.strip(), args.resize_at_client) for e in args.encodings.split(",") if e.strip()
        ]
    except ValueError as exc:
        parser.error(str(exc))
    sizes = [(int(h), int(w)) for h, w in (s.split("x") for s in args.sizes.split(",") if s.strip())]
    rows = run(links, encodings, sizes, args.requests, args.breakdown)
    print(json.dumps({"results": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
