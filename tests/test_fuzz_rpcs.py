"""Every RPC of every att.v1 service, driven with random and hostile messages, answers a precise status.

The services and their methods come from the generated descriptors of att.v1 (every ``*_pb2`` module of
``att_wire.pb``), so a new RPC is fuzzed without touching this file, and a new service fails here until it has a
server below. The servers are the real five, in this process on port 0: embedding and policy on the tiny
offline SmolVLA, scoring and router on a synthetic bundle of that backbone's sizes, the gateway in front of them.

Each request is either built from the descriptor alone (every field random: huge and empty strings, NUL bytes,
NaN and infinities, unknown enum values, tensors of wrong shapes, dtypes and byte counts, camera frames as raw,
JPEG or PNG that are valid, cut short, corrupted, of the wrong size or bombs) or a well-formed request (its frames
raw, JPEG or PNG, at the camera's size or resized at the client) with a few fields replaced that way, so that the
fuzz also gets past the first validation. No request message carries a BackboneInfo (its camera_inputs are only
ever answered), so those are checked in the answers, not fuzzed. Every answer must be
OK with a non-empty response whose tensors decode, or a status other than UNKNOWN and INTERNAL; afterwards the
server must still be SERVING on grpc.health.v1. Hypothesis is derandomized (CI runs the same examples) and has
no deadline (a slow CI core is not a failure).
"""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

import importlib
import io
import itertools
import os
import pkgutil
import zlib
from collections.abc import Iterator, Sequence
from typing import Any

import grpc
import numpy as np
import pytest
from backbone_fixtures import make_observation, tiny_backbone, tiny_checkpoint  # noqa: F401
from frame_cases import bad_frames, noisy_frame, png_declaring, with_jpeg_size
from google.protobuf import message_factory
from google.protobuf.descriptor import Descriptor, FieldDescriptor, MethodDescriptor
from google.protobuf.message import Message
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import att_wire.pb
from att_wire.frames import (
    EncoderInput,
    FrameEncoding,
    encode_frame,
    encoder_inputs_from_proto,
    read_header,
)
from att_wire.observation import observation_to_proto
from att_wire.pb import tensor_pb2
from att_wire.tensors import TensorError, from_proto, to_proto
from backbone import BackboneConfig
from services.common.config import cache_dir
from services.common.server import ServerConfig
from testing.synthetic import SyntheticBackbone, cached_synthetic_bundle

# Per RPC (19 of them); ATT_FUZZ_EXAMPLES=500 for a deeper search by hand.
MAX_EXAMPLES = int(os.environ.get("ATT_FUZZ_EXAMPLES", "40"))
MAX_MESSAGE = 1024 * 1024
TIMEOUT_S = 30.0
FORBIDDEN = (grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL)


def _discover() -> list[tuple[str, MethodDescriptor]]:
    found = []
    for module_info in pkgutil.iter_modules(att_wire.pb.__path__):
        if not module_info.name.endswith("_pb2"):
            continue
        module = importlib.import_module(f"att_wire.pb.{module_info.name}")
        for service in module.DESCRIPTOR.services_by_name.values():
            found += [(service.full_name, method) for method in service.methods]
    return sorted(found, key=lambda item: (item[0], item[1].name))


RPCS = _discover()


def _message_class(descriptor: Descriptor) -> type[Message]:
    return message_factory.GetMessageClass(descriptor)


# ---------------------------------------------------------------------------------------------------- values

HOSTILE_TEXT = st.one_of(
    st.text(max_size=24),
    st.sampled_from(
        [
            "",
            "\x00",
            "a\x00b",
            "../../../../etc/passwd",
            "/etc",
            "..",
            "image",
            "wrist_image",
            "fuzz",
            "demo",
            " ",
            "\n",
            "\u202e",
            "é" * 300,
        ]
    ),
    st.integers(1000, 200_000).map(lambda n: "x" * n),
)
HOSTILE_BYTES = st.one_of(
    st.binary(max_size=64),
    st.just(b""),
    st.just(b"\xff\xd8\xff\xe0" + b"\x00" * 32),
    st.just(b"\x00" * 70_000),
)
FLOATS64 = st.floats(allow_nan=True, allow_infinity=True)
FLOATS32 = st.floats(allow_nan=True, allow_infinity=True, width=32)
INT32 = st.one_of(st.integers(-(2**31), 2**31 - 1), st.sampled_from([0, -1, 1, 2**31 - 1]))
INT64 = st.one_of(st.integers(-(2**63), 2**63 - 1), st.integers(-3, 1 << 20))
UINT32 = st.integers(0, 2**32 - 1)
UINT64 = st.integers(0, 2**64 - 1)
SHAPES = st.lists(st.one_of(st.integers(-2, 70), st.sampled_from([2**31, 2**40, 2**62])), max_size=4)

_SCALARS: dict[int, st.SearchStrategy[Any]] = {
    FieldDescriptor.TYPE_STRING: HOSTILE_TEXT,
    FieldDescriptor.TYPE_BYTES: HOSTILE_BYTES,
    FieldDescriptor.TYPE_DOUBLE: FLOATS64,
    FieldDescriptor.TYPE_FLOAT: FLOATS32,
    FieldDescriptor.TYPE_INT32: INT32,
    FieldDescriptor.TYPE_SINT32: INT32,
    FieldDescriptor.TYPE_SFIXED32: INT32,
    FieldDescriptor.TYPE_INT64: INT64,
    FieldDescriptor.TYPE_SINT64: INT64,
    FieldDescriptor.TYPE_SFIXED64: INT64,
    FieldDescriptor.TYPE_UINT32: UINT32,
    FieldDescriptor.TYPE_FIXED32: UINT32,
    FieldDescriptor.TYPE_UINT64: UINT64,
    FieldDescriptor.TYPE_FIXED64: UINT64,
    FieldDescriptor.TYPE_BOOL: st.booleans(),
    FieldDescriptor.TYPE_ENUM: st.integers(-3, 12),  # proto3 enums are open: unknown values reach the server
}


ITEMSIZE = {1: 1, 2: 1, 3: 4, 4: 8, 5: 2, 6: 2, 7: 4, 8: 8, 9: 1}  # att.v1.DType -> bytes
DIMS = st.sampled_from([0, 1, 1, 2, 3, 4, 8, 32, 64, 65])  # the tiny backbone's Dv 32, Dt 64, images 64


@st.composite
def tensors(draw: st.DrawFn) -> tensor_pb2.Tensor:
    """Tensors that are wrong in one way or another, or right: a well-typed array of a nearby shape (float32
    mostly, NaN and infinities sometimes, the byte count sometimes off), or dtype, shape and bytes drawn apart."""
    if draw(st.booleans()):
        dtype = draw(
            st.sampled_from([np.float32, np.float32, np.float32, np.uint8, np.float64, np.int64, np.bool_])
        )
        shape = tuple(draw(st.lists(DIMS, min_size=1, max_size=3)))
        if int(np.prod(shape)) > 20_000:
            shape = shape[:1]
        rng = np.random.default_rng(draw(st.integers(0, 2**16)))
        with np.errstate(over="ignore", invalid="ignore"):  # 1e30 overflows float32 to inf, on purpose
            array = (rng.normal(size=shape) * draw(st.sampled_from([1.0, 1e3, 1e30]))).astype(dtype)
        if dtype == np.float32 and array.size and draw(st.booleans()):
            array.flat[draw(st.integers(0, array.size - 1))] = draw(
                st.sampled_from([np.nan, np.inf, -np.inf])
            )
        tensor = to_proto(array)
        corruption = draw(st.sampled_from(["none", "none", "none", "short", "long", "shape"]))
        if corruption == "short":
            tensor.data = tensor.data[:-1]
        elif corruption == "long":
            tensor.data += b"\x00"
        elif corruption == "shape":
            tensor.shape.append(draw(st.integers(-1, 3)))
        return tensor
    dtype = draw(st.integers(-1, 12))
    shape = draw(SHAPES)
    kind = draw(st.sampled_from(["consistent", "random", "empty"]))
    if kind == "consistent" and all(0 <= d <= 70 for d in shape):
        size = int(np.prod(shape, dtype=np.int64)) * ITEMSIZE.get(dtype, 4)
        fill = draw(st.sampled_from([b"\x00", b"\xff", b"\x7f\xc0\x00\x00", b"\x00\x00\x80\x7f", b"\x01"]))
        data = (fill * (size // len(fill) + 1))[:size]
    elif kind == "random":
        data = draw(HOSTILE_BYTES)
    else:
        data = b""
    return tensor_pb2.Tensor(dtype=dtype, shape=shape, data=data)


# --------------------------------------------------------------------------------------------- camera frames

Frames = Sequence[tensor_pb2.CameraImage]


def _camera_image(kind: str, data: bytes) -> tensor_pb2.CameraImage:
    msg = tensor_pb2.CameraImage()
    setattr(msg, kind, data)
    return msg


def frame_pool(sizes: Sequence[tuple[int, int]]) -> list[tensor_pb2.CameraImage]:
    """Frames for a service that takes frames of ``sizes`` (the camera's, the client-resized): at each size
    valid raw, JPEG, PNG (also grey JPEG and RGBA PNG, which decode to RGB), the bad frames of frame_cases
    (corrupt, truncated, bombs), a PNG whose data inflates to 200x what its header needs, headers one pixel
    off, and a bomb that declares 4000x4000 (under the decode cap, over any camera's size)."""
    from PIL import Image

    pool = []
    for height, width in sizes:
        image = noisy_frame(height, width, seed=height * 7 + width)
        pool += [encode_frame(image, FrameEncoding(e)) for e in ("raw", "jpeg", "png")]
        pool.append(encode_frame(image, FrameEncoding("jpeg", jpeg_quality=1)))
        for mode, fmt in (("L", "JPEG"), ("RGBA", "PNG")):
            buffer = io.BytesIO()
            Image.fromarray(image).convert(mode).save(buffer, format=fmt)
            pool.append(_camera_image(fmt.lower(), buffer.getvalue()))
        pool += [frame for frame, _ in bad_frames(height, width).values()]
        inflating = png_declaring(height, width)
        idat = zlib.compress(bytes(200 * height * (3 * width + 1)), 9)
        at = inflating.index(b"IDAT") - 4
        chunk = len(idat).to_bytes(4, "big") + b"IDAT" + idat + zlib.crc32(b"IDAT" + idat).to_bytes(4, "big")
        pool.append(_camera_image("png", inflating[:at] + chunk + inflating[-12:]))
        jpeg = encode_frame(image, FrameEncoding("jpeg")).jpeg
        pool += [
            _camera_image("jpeg", with_jpeg_size(jpeg, height - 1, width)),
            _camera_image("jpeg", with_jpeg_size(jpeg, height, width + 1)),
            _camera_image("png", png_declaring(height + 1, width)),
            _camera_image("png", png_declaring(4000, 4000)),
        ]
    return pool


@st.composite
def camera_images(draw: st.DrawFn, frames: Frames) -> tensor_pb2.CameraImage:
    """One of ``frames`` as it is, or a JPEG or PNG of them damaged: cut at any byte, bytes overwritten at any
    place, or random bytes behind the right signature."""
    how = draw(st.sampled_from(["pool", "pool", "cut", "overwrite", "signature"]))
    if how == "pool":
        return draw(st.sampled_from(frames))
    if how == "signature":
        kind = draw(st.sampled_from(["jpeg", "png"]))
        head = b"\xff\xd8\xff" if kind == "jpeg" else b"\x89PNG\r\n\x1a\n"
        return _camera_image(kind, head + draw(st.binary(max_size=256)))
    encoded = [f for f in frames if f.WhichOneof("payload") in ("jpeg", "png")]
    frame = draw(st.sampled_from(encoded))
    kind = frame.WhichOneof("payload")
    data = getattr(frame, kind)
    at = draw(st.integers(0, len(data) - 1))
    if how == "cut":
        return _camera_image(kind, data[:at])
    patch = draw(st.binary(min_size=1, max_size=16))
    return _camera_image(kind, data[:at] + patch + data[at + len(patch) :])


def _is_map(field: FieldDescriptor) -> bool:
    return field.message_type is not None and field.message_type.GetOptions().map_entry


def _fill(draw: st.DrawFn, message: Message, depth: int, frames: Frames) -> None:
    """Sets a random subset of the fields of ``message`` to random values (messages to depth 3)."""
    for field in message.DESCRIPTOR.fields:
        if not draw(st.booleans()):
            continue
        _set_random(draw, message, field, depth, frames)


def _random_message(draw: st.DrawFn, descriptor: Descriptor, depth: int, frames: Frames) -> Message:
    if descriptor.full_name == "att.v1.Tensor":
        return draw(tensors())
    if descriptor.full_name == "att.v1.CameraImage" and draw(st.integers(0, 3)):
        return draw(camera_images(frames))
    message = _message_class(descriptor)()
    if depth < 3:
        _fill(draw, message, depth + 1, frames)
    return message


def _set_random(
    draw: st.DrawFn, message: Message, field: FieldDescriptor, depth: int, frames: Frames
) -> None:
    name = field.name
    if _is_map(field):
        key_field, value_field = (
            field.message_type.fields_by_name["key"],
            field.message_type.fields_by_name["value"],
        )
        target = getattr(message, name)
        for _ in range(draw(st.integers(0, 3))):
            key = draw(_SCALARS[key_field.type])
            if value_field.message_type is not None:
                target[key].CopyFrom(_random_message(draw, value_field.message_type, depth, frames))
            else:
                target[key] = draw(_SCALARS[value_field.type])
        return
    if field.is_repeated:
        target = getattr(message, name)
        del target[:]
        count = draw(st.integers(0, 3 if field.message_type is not None else 6))
        if field.message_type is not None:
            target.extend(_random_message(draw, field.message_type, depth, frames) for _ in range(count))
        else:
            target.extend(draw(_SCALARS[field.type]) for _ in range(count))
        return
    if field.message_type is not None:
        getattr(message, name).CopyFrom(_random_message(draw, field.message_type, depth, frames))
        return
    setattr(message, name, draw(_SCALARS[field.type]))


def _perturb_tensor(draw: st.DrawFn, tensor: tensor_pb2.Tensor) -> None:
    """One thing wrong with a well-formed tensor: its rows, its last dimension, its dtype, a NaN, its bytes."""
    try:
        array = from_proto(tensor, "seed")
    except TensorError:  # already broken by an earlier mutation: break it afresh
        tensor.CopyFrom(draw(tensors()))
        return
    how = draw(st.sampled_from(["rows", "rows", "columns", "dtype", "nan", "bytes", "rank"]))
    if how in ("rows", "columns") and array.ndim:
        axis = 0 if how == "rows" else array.ndim - 1
        n = draw(DIMS)
        array = (
            np.resize(array, array.shape[:axis] + (n,) + array.shape[axis + 1 :])
            if n
            else array.take([], axis)
        )
    elif how == "dtype":
        array = array.astype(draw(st.sampled_from([np.float64, np.float16, np.uint8, np.int32, np.bool_])))
    elif how == "nan" and array.size and array.dtype.kind == "f":
        array = array.copy()
        array.flat[draw(st.integers(0, array.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    elif how == "rank":
        array = array.reshape(-1) if array.ndim > 1 else array[None]
    tensor.CopyFrom(to_proto(array))
    if how == "bytes":
        tensor.data = tensor.data[: draw(st.integers(0, max(len(tensor.data) - 1, 0)))]


def _mutate(draw: st.DrawFn, message: Message, frames: Frames) -> None:
    """Replaces or clears one field somewhere in ``message`` (descending into set sub-messages, and into one
    entry of a map of messages, e.g. one camera's frame under its right name)."""
    fields = message.DESCRIPTOR.fields
    if not fields:
        return
    field = draw(st.sampled_from(list(fields)))
    value = getattr(message, field.name)
    entry_type = field.message_type.fields_by_name["value"] if _is_map(field) else None
    if entry_type is not None and entry_type.message_type is not None and len(value) and draw(st.booleans()):
        key = draw(st.sampled_from(sorted(value)))
        value[key].CopyFrom(_random_message(draw, entry_type.message_type, 1, frames))
        return
    if (
        field.message_type is not None
        and field.message_type.full_name == "att.v1.Tensor"
        and not field.is_repeated
        and message.HasField(field.name)
        and draw(st.integers(0, 2))
    ):
        _perturb_tensor(draw, value)
        return
    descend = (
        field.message_type is not None
        and not field.is_repeated
        and message.HasField(field.name)
        and field.message_type.fields
        and draw(st.booleans())
    )
    if descend:
        _mutate(draw, value, frames)
    elif draw(st.integers(0, 4)) == 0:
        message.ClearField(field.name)
    else:
        _set_random(draw, message, field, 1, frames)


# ------------------------------------------------------------------------------------------- well-formed seeds


def _frame_values(
    images: dict[str, np.ndarray],
    state: np.ndarray,
    instruction: str,
    encoder_inputs: dict[str, EncoderInput],
) -> dict[str, Any]:
    """The seed observation raw (the one "observation" starts with), JPEG and PNG at the camera's size, JPEG
    and PNG resized at the client to the encoder's size; and the frame pool at both sizes."""
    sizes = {c: encoder_inputs[c].client_size(*i.shape[:2]) for c, i in images.items() if c in encoder_inputs}
    resized = {c: size for c, size in sizes.items() if size is not None}
    seeds = [
        observation_to_proto(images, state, instruction, encoding=FrameEncoding(e), sizes=at)
        for at, encodings in (({}, ("raw", "jpeg", "png")), (resized, ("jpeg", "png") if resized else ()))
        for e in encodings
    ]
    camera = next(iter(images.values())).shape[:2]
    return {
        "observation": seeds[0],
        "observations": [seeds[0]],
        "observation_seeds": seeds,
        "frames": frame_pool([camera, *sorted(set(resized.values()))]),
    }


def _seed_values(world: dict[str, Any]) -> dict[str, Any]:
    """Well-formed values by field name: a request of any att.v1 method starts from these where it has them."""
    obs = make_observation(7, size=world["image_size"])
    return {
        **_frame_values(obs.images, obs.state, obs.instruction, world["encoder_inputs"]),
        "episode_id": "fuzz-episode",  # the world replaces it with a fresh id per request
        "z_vis": to_proto(np.zeros((1, world["vision_dim"]), np.float32)),
        "z_text": to_proto(np.zeros((1, world["text_dim"]), np.float32)),
        "score_vector": to_proto(np.ones((1, world["score_dim"]), np.float32)),
        "texts": ["pick up the bowl"],
        "name": world["bundle_name"],
        "success": True,
    }


def _obs_parts(obs: Any) -> tuple[Any, Any, str]:
    return obs.images, obs.state, obs.instruction


def _seed(service: str, descriptor: Descriptor, values: dict[str, Any]) -> Message:
    message = _message_class(descriptor)()
    for field in descriptor.fields:
        if field.name not in values:
            continue
        value = values[field.name]
        value = value(service) if callable(value) else value
        if field.is_repeated:
            getattr(message, field.name).extend(value)
        elif field.message_type is not None:
            getattr(message, field.name).CopyFrom(value)
        elif field.type == FieldDescriptor.TYPE_STRING and isinstance(value, str):
            setattr(message, field.name, value)
        elif field.type == FieldDescriptor.TYPE_BOOL and isinstance(value, bool):
            setattr(message, field.name, value)
    return message


def _observations_in(message: Message) -> list[Message]:
    """Every att.v1.Observation inside ``message`` (in singular and repeated fields, at any depth)."""
    found = []
    for field, value in message.ListFields():
        if field.message_type is None or _is_map(field):
            continue
        for item in value if field.is_repeated else [value]:
            found += (
                [item] if field.message_type.full_name == "att.v1.Observation" else _observations_in(item)
            )
    return found


@st.composite
def requests(draw: st.DrawFn, service: str, descriptor: Descriptor, values: dict[str, Any]) -> Message:
    """A random request; or a seed with a few fields replaced; or, where the request holds observations, a seed
    with one camera's frame replaced by a hostile one under its right name (so it reaches the decoder)."""
    frames = values["frames"]
    observation = draw(st.sampled_from(values["observation_seeds"]))
    message = _seed(
        service, descriptor, {**values, "observation": observation, "observations": [observation]}
    )
    inside = _observations_in(message)
    # Half of an observation-taking RPC's examples go to its frames: the decoder is where the bytes get far.
    how = draw(st.sampled_from(["random", "mutated", "frame", "frame"] if inside else ["random", "mutated"]))
    if how == "random":
        return _random_message(draw, descriptor, 0, frames)
    if how == "frame":
        images = draw(st.sampled_from(inside)).images
        images[draw(st.sampled_from(sorted(images)))].CopyFrom(draw(camera_images(frames)))
        return message
    for _ in range(draw(st.integers(0, 3))):
        _mutate(draw, message, frames)
    return message


# ------------------------------------------------------------------------------------------------- the servers


@pytest.fixture(scope="module")
def world(tiny_backbone, tiny_checkpoint) -> Iterator[dict[str, Any]]:  # noqa: F811
    from services.embedding.core import EmbeddingLimits
    from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
    from services.gateway.config import GatewayServiceConfig
    from services.gateway.server import build_gateway_server
    from services.policy.backend import LerobotPolicyBackend
    from services.policy.server import PolicyServiceConfig, build_policy_server
    from services.router.core import RouterSettings
    from services.router.server import RouterServiceConfig, build_router_server
    from services.scoring.server import ScoringServiceConfig, build_scoring_server

    info = tiny_backbone.info
    shape = SyntheticBackbone(
        backbone_id=info.backbone_id, vision_dim=info.vision_dim, text_dim=info.text_dim
    )
    bundle = cached_synthetic_bundle(cache_dir(), shape, seed=0)
    server = ServerConfig(port=0, max_message_bytes=MAX_MESSAGE, max_workers=4)
    stops: list[Any] = []
    try:
        embedding = build_embedding_server(
            EmbeddingServiceConfig(
                backbone=BackboneConfig(checkpoint=str(tiny_checkpoint), think_max_new_tokens=4),
                limits=EmbeddingLimits(max_batch=4, max_instruction_chars=200, max_new_tokens=8),
                server=server,
            ),
            backbone=tiny_backbone,
        )
        stops.append(embedding.stop)
        policy = build_policy_server(
            PolicyServiceConfig(backbone=BackboneConfig(checkpoint=str(tiny_checkpoint)), server=server),
            backend=LerobotPolicyBackend(tiny_backbone, chunk_length=4),
        )
        stops.append(policy.stop)
        scoring = build_scoring_server(
            ScoringServiceConfig(bundle=str(bundle), bundle_root=str(bundle.parent), server=server)
        )
        stops.append(scoring.stop)
        router = build_router_server(
            RouterServiceConfig(
                bundle=str(bundle),
                bundle_root=str(bundle.parent),
                scoring_target=f"127.0.0.1:{scoring.port}",
                embedding_target=f"127.0.0.1:{embedding.port}",
                settings=RouterSettings(think_timeout_s=10.0, think_max_new_tokens=4),
                server=server,
            )
        )
        stops.append(router.stop)
        gateway = build_gateway_server(
            GatewayServiceConfig(
                embedding_target=f"127.0.0.1:{embedding.port}",
                router_target=f"127.0.0.1:{router.port}",
                policy_target=f"127.0.0.1:{policy.port}",
                scoring_target=f"127.0.0.1:{scoring.port}",
                max_instruction_chars=200,
                startup_timeout_s=60.0,
                server=server,
            )
        )
        stops.append(gateway.stop)
        ports = {
            "att.v1.Embedding": embedding.port,
            "att.v1.Policy": policy.port,
            "att.v1.Scoring": scoring.port,
            "att.v1.Router": router.port,
            "att.v1.Gateway": gateway.port,
        }
        options = [("grpc.max_send_message_length", 4 * MAX_MESSAGE)]
        channels = {
            name: grpc.insecure_channel(f"127.0.0.1:{port}", options=options) for name, port in ports.items()
        }
        from att_wire.pb import gateway_pb2, gateway_pb2_grpc
        from detector import CalibrationBundle

        gateway_stub = gateway_pb2_grpc.GatewayStub(channels["att.v1.Gateway"])
        answered = gateway_stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=TIMEOUT_S)
        world = {
            "channels": channels,
            "image_size": info.image_height or 64,
            "encoder_inputs": encoder_inputs_from_proto(answered),
            "vision_dim": info.vision_dim,
            "text_dim": info.text_dim,
            "score_dim": len(CalibrationBundle.load(bundle).score_vector_names),
            "bundle_name": bundle.name,
        }
        world["values"] = _seed_values(world)
        observation = world["values"]["observation"]

        fresh = itertools.count()

        def episode_id(service: str) -> str:
            """For the gateway an episode it has just started (so Step and EndEpisode get past the lookup); for
            the others an id they have not seen (so the router's Route is a first one)."""
            if service != "att.v1.Gateway":
                return f"fuzz-{next(fresh)}"
            request = gateway_pb2.StartEpisodeRequest(observation=observation)
            try:
                return gateway_stub.StartEpisode(request, timeout=TIMEOUT_S).episode_id
            except grpc.RpcError:  # e.g. the episode table is full: a made-up id then
                return "fuzz-episode"

        world["values"]["episode_id"] = episode_id
        yield world
        for channel in channels.values():
            channel.close()
    finally:
        for stop in reversed(stops):
            stop()


def test_every_service_has_a_server(world):
    assert sorted({service for service, _ in RPCS}) == sorted(world["channels"]), (
        "a new service needs a server"
    )
    assert len(RPCS) >= 19


def test_every_backbone_info_says_the_encoder_inputs(world, tiny_backbone):  # noqa: F811
    """The encoder inputs the seeds are resized to are the backbone's, and every service that answers
    GetBackboneInfo says the same (the tiny backbone's 64x64 frames need no resize: the routing world below
    fuzzes frames resized at the client)."""
    assert world["encoder_inputs"] == tiny_backbone.encoder_inputs
    assert sorted(world["encoder_inputs"]) == ["image", "wrist_image"]
    for service, method in RPCS:
        if method.name == "GetBackboneInfo":
            answer = _call(world, service, method, tensor_pb2.GetBackboneInfoRequest())
            assert encoder_inputs_from_proto(answer) == world["encoder_inputs"], service


@pytest.mark.parametrize("seed", range(3), ids=["raw", "jpeg", "png"])
def test_the_well_formed_seeds_are_answered_ok(world, seed: int):
    """The seeds, with frames in every encoding, reach past validation (else the mutations around them would
    test little)."""
    seeds = world["values"]["observation_seeds"]
    assert len(seeds) == 3
    values = {**world["values"], "observation": seeds[seed], "observations": [seeds[seed]]}
    ok = set()
    for service, method in RPCS:
        request = _seed(service, method.input_type, values)
        try:
            _call(world, service, method, request)
            ok.add(method.name)
        except grpc.RpcError as exc:
            assert exc.code() not in FORBIDDEN, (method.full_name, exc.code(), exc.details())
    assert {
        "StartEpisode",
        "Embed",
        "EmbedText",
        "Think",
        "PredictChunk",
        "Score",
        "Route",
        "Classify",
    } <= ok, ok
    assert {"ReloadBundle", "GetBundleInfo", "GetBackboneInfo"} <= ok, ok


def _call(world: dict[str, Any], service: str, method: MethodDescriptor, request: Message) -> Message:
    response_class = _message_class(method.output_type)
    call = world["channels"][service].unary_unary(
        f"/{service}/{method.name}",
        request_serializer=lambda m: m.SerializeToString(),
        response_deserializer=response_class.FromString,
    )
    return call(request, timeout=TIMEOUT_S)


def _check_well_formed(message: Message, where: str) -> None:
    """Every tensor in an OK response decodes; sub-messages likewise."""
    for field, value in message.ListFields():
        if field.message_type is None or field.message_type.GetOptions().map_entry:
            continue
        for item in value if field.is_repeated else [value]:
            if field.message_type.full_name == "att.v1.Tensor":
                from_proto(item, f"{where}.{field.name}")
            else:
                _check_well_formed(item, f"{where}.{field.name}")


def _fuzz(world: dict[str, Any], service: str, method: MethodDescriptor) -> None:
    health = health_pb2_grpc.HealthStub(world["channels"][service])

    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(request=requests(service, method.input_type, world["values"]))
    def fuzz(request: Message) -> None:
        try:
            response = _call(world, service, method, request)
        except grpc.RpcError as exc:
            code, details = exc.code(), exc.details() or ""
            assert code not in FORBIDDEN, f"{method.full_name}: {code.name}: {details}"
            # A deadline the client ran out of is a hang, not an answer.
            assert not (code == grpc.StatusCode.DEADLINE_EXCEEDED and details == "Deadline Exceeded"), (
                method.name
            )
        else:
            if method.output_type.fields:
                assert response.ListFields(), f"{method.full_name}: OK with an empty response"
            _check_well_formed(response, method.output_type.name)
        status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status
        assert status == health_pb2.HealthCheckResponse.SERVING, method.full_name

    fuzz()


def _ids(rpcs: list[tuple[str, MethodDescriptor]]) -> list[str]:
    return [f"{service.split('.')[-1]}.{method.name}" for service, method in rpcs]


@pytest.mark.parametrize(("service", "method"), RPCS, ids=_ids(RPCS))
def test_rpc_answers_a_precise_status_and_keeps_serving(world, service: str, method: MethodDescriptor):
    _fuzz(world, service, method)


# ------------------------------------------------------- the gateway routing in process, on episodes that Act

GATEWAY_RPCS = [(s, m) for s, m in RPCS if s in ("att.v1.Gateway", "att.v1.Router")]


@pytest.fixture(scope="module")
def acting_world(tmp_path_factory) -> Iterator[dict[str, Any]]:
    """The synthetic chain with the gateway routing in process (so it serves att.v1.Router too): its "act task"
    episodes Act, so Step reaches the policy with the fuzzed observations."""
    from detector import CalibrationBundle
    from testing.synthetic import embeddings_by_decision, start_chain

    # Its 32x32 frames may come resized at the client to the 16x16 its encoder is said to take.
    backbone = SyntheticBackbone(
        camera_inputs=tuple(EncoderInput(c, 16, 16, "center") for c in ("image", "wrist_image"))
    )
    path = cached_synthetic_bundle(cache_dir(), backbone, seed=0)
    bundle = CalibrationBundle.load(path)
    backbone.embeddings["act task"] = embeddings_by_decision(bundle, backbone)[0]
    chain = start_chain(
        backbone,
        path,
        episode_store=tmp_path_factory.mktemp("fuzz-episodes"),
        route_in_process=True,
        server=ServerConfig(port=0, max_message_bytes=MAX_MESSAGE, max_workers=4),
    )
    channel = grpc.insecure_channel(chain.target, options=[("grpc.max_send_message_length", 4 * MAX_MESSAGE)])
    try:
        obs = backbone.observation("act task")
        observation = observation_to_proto(obs["images"], obs["state"], obs["instruction"])
        from att_wire.pb import gateway_pb2, gateway_pb2_grpc

        gateway = gateway_pb2_grpc.GatewayStub(channel)
        start = gateway.StartEpisode(
            gateway_pb2.StartEpisodeRequest(observation=observation), timeout=TIMEOUT_S
        )
        assert start.decision == tensor_pb2.DECISION_ACT, start.reason
        fresh = itertools.count()

        def episode_id(service: str) -> str:
            if service != "att.v1.Gateway":
                return f"fuzz-{next(fresh)}"
            request = gateway_pb2.StartEpisodeRequest(observation=observation)
            try:
                return gateway.StartEpisode(request, timeout=TIMEOUT_S).episode_id
            except grpc.RpcError:
                return "fuzz-episode"

        values = {
            **_frame_values(
                obs["images"], obs["state"], obs["instruction"], {e.camera: e for e in backbone.camera_inputs}
            ),
            "episode_id": episode_id,
            "z_vis": to_proto(np.zeros((1, backbone.vision_dim), np.float32)),
            "z_text": to_proto(np.zeros((1, backbone.text_dim), np.float32)),
            "score_vector": to_proto(np.ones((1, len(bundle.score_vector_names)), np.float32)),
            "name": path.name,
            "success": True,
        }
        yield {"channels": {"att.v1.Gateway": channel, "att.v1.Router": channel}, "values": values}
    finally:
        channel.close()
        chain.stop()


def test_every_routing_seed_starts_an_episode(acting_world):
    """Raw, JPEG and PNG frames at the camera's size and JPEG and PNG resized at the client all get past
    validation: StartEpisode answers OK and Acts."""
    from att_wire.pb import gateway_pb2, gateway_pb2_grpc

    gateway = gateway_pb2_grpc.GatewayStub(acting_world["channels"]["att.v1.Gateway"])
    seeds = acting_world["values"]["observation_seeds"]
    headers = [read_header(s.images["image"], "image") for s in seeds]
    assert [(h.encoding, h.height, h.width) for h in headers] == [
        ("raw", 32, 32),
        ("jpeg", 32, 32),
        ("png", 32, 32),
        ("jpeg", 16, 16),
        ("png", 16, 16),
    ]
    for observation in seeds:
        start = gateway.StartEpisode(
            gateway_pb2.StartEpisodeRequest(observation=observation), timeout=TIMEOUT_S
        )
        assert start.decision == tensor_pb2.DECISION_ACT, start.reason


@pytest.mark.parametrize(("service", "method"), GATEWAY_RPCS, ids=_ids(GATEWAY_RPCS))
def test_gateway_routing_in_process_answers_a_precise_status(
    acting_world, service: str, method: MethodDescriptor
):
    _fuzz(acting_world, service, method)
