"""Observations on the wire: images per named camera, proprioceptive state and the instruction.

A plain-Python observation is ``{"images": {camera: HxWx3 uint8}, "state": float32 (S,), "instruction": str}``.
Decoding validates everything a peer could get wrong and raises :class:`TensorError` naming the field, e.g.
``observation.images['wrist_image'].raw``, so servers can answer INVALID_ARGUMENT with that name.
JPEG is optional on the wire; encoding and decoding it needs Pillow, imported only when used.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from att_wire.pb import tensor_pb2
from att_wire.tensors import TensorError, from_proto, to_proto

# Large enough for any real instruction plus a Think enrichment, small enough to refuse garbage early.
DEFAULT_MAX_INSTRUCTION_CHARS = 1024


@dataclass(frozen=True)
class ObservationSpec:
    """What a server accepts. None means 'any'."""

    cameras: tuple[str, ...] = field(
        default=(), metadata={"help": "camera names that must be present, exactly"}
    )
    image_shape: tuple[int, int] | None = field(
        default=None, metadata={"help": "(height, width) of raw frames"}
    )
    state_dim: int | None = field(default=None, metadata={"help": "length of the state vector; None: any"})
    require_state: bool = field(default=False, metadata={"help": "refuse observations without a state"})
    max_instruction_chars: int = field(
        default=DEFAULT_MAX_INSTRUCTION_CHARS, metadata={"help": "longest instruction accepted"}
    )

    def __post_init__(self) -> None:
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"ObservationSpec.cameras has duplicates: {self.cameras}")
        if self.image_shape is not None and (len(self.image_shape) != 2 or min(self.image_shape) <= 0):
            raise ValueError(
                f"ObservationSpec.image_shape must be (height, width) > 0, got {self.image_shape}"
            )
        if self.state_dim is not None and self.state_dim <= 0:
            raise ValueError(f"ObservationSpec.state_dim must be positive, got {self.state_dim}")
        if self.max_instruction_chars <= 0:
            raise ValueError("ObservationSpec.max_instruction_chars must be positive")


@dataclass
class DecodedObservation:
    images: dict[str, np.ndarray]
    state: np.ndarray | None
    instruction: str

    def as_dict(self) -> dict:
        return {"images": self.images, "state": self.state, "instruction": self.instruction}


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image  # optional dependency: only JPEG transport needs it

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_jpeg(data: bytes, field_name: str) -> np.ndarray:
    try:
        from PIL import Image

        with Image.open(io.BytesIO(data)) as img:
            img.load()
            if img.format != "JPEG":
                raise TensorError(field_name, f"expected JPEG bytes, got {img.format}")
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except TensorError:
        raise
    except Exception as exc:  # Pillow raises many types on corrupt data; all mean the same to a client
        raise TensorError(field_name, f"not a decodable JPEG ({type(exc).__name__})") from None


def observation_to_proto(
    images: Mapping[str, np.ndarray],
    state: np.ndarray | None,
    instruction: str,
    *,
    jpeg_quality: int | None = None,
    out: tensor_pb2.Observation | None = None,
) -> tensor_pb2.Observation:
    """Builds an Observation message. ``jpeg_quality`` switches the images to JPEG transport."""
    msg = out if out is not None else tensor_pb2.Observation()
    for name, image in images.items():
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"images[{name!r}] must be HxWx3 uint8, got {img.dtype} {img.shape}")
        if jpeg_quality is None:
            to_proto(img, out=msg.images[name].raw)
        else:
            msg.images[name].jpeg = encode_jpeg(img, jpeg_quality)
    if state is not None:
        to_proto(np.asarray(state, dtype=np.float32).reshape(-1), out=msg.state)
    msg.instruction = instruction
    return msg


def observation_dict_to_proto(obs: Mapping, *, jpeg_quality: int | None = None) -> tensor_pb2.Observation:
    """The plain-dict form used by the sim and robot clients."""
    return observation_to_proto(
        obs["images"], obs.get("state"), obs["instruction"], jpeg_quality=jpeg_quality
    )


def observation_from_proto(
    msg: tensor_pb2.Observation, spec: ObservationSpec | None = None, field: str = "observation"
) -> DecodedObservation:
    """Decodes and validates an Observation; raises TensorError naming the offending field."""
    spec = spec or ObservationSpec()
    names = set(msg.images.keys())
    if spec.cameras and names != set(spec.cameras):
        missing = sorted(set(spec.cameras) - names)
        extra = sorted(names - set(spec.cameras))
        parts = ([f"missing {missing}"] if missing else []) + ([f"unexpected {extra}"] if extra else [])
        raise TensorError(f"{field}.images", f"camera set must be {sorted(spec.cameras)}: {', '.join(parts)}")
    if not names:
        raise TensorError(f"{field}.images", "at least one camera image is required")
    images: dict[str, np.ndarray] = {}
    for name in sorted(names):
        cam = msg.images[name]
        kind = cam.WhichOneof("payload")
        if kind == "raw":
            fname = f"{field}.images[{name!r}].raw"
            want = (*spec.image_shape, 3) if spec.image_shape else (None, None, 3)
            img = from_proto(cam.raw, fname, dtype="uint8", shape=want)
        elif kind == "jpeg":
            fname = f"{field}.images[{name!r}].jpeg"
            img = decode_jpeg(cam.jpeg, fname)
            if spec.image_shape and img.shape[:2] != tuple(spec.image_shape):
                raise TensorError(
                    fname, f"expected {spec.image_shape[0]}x{spec.image_shape[1]}, got {img.shape[:2]}"
                )
        else:
            raise TensorError(f"{field}.images[{name!r}]", "neither raw nor jpeg payload is set")
        if img.shape[0] == 0 or img.shape[1] == 0:
            raise TensorError(fname, f"empty image {list(img.shape)}")
        images[name] = img
    state: np.ndarray | None = None
    if msg.HasField("state"):
        want_state = (spec.state_dim,) if spec.state_dim else (None,)
        state = from_proto(
            msg.state, f"{field}.state", dtype=("float32", "float64"), shape=want_state, finite=True
        )
        state = state.astype(np.float32)
    elif spec.require_state:
        raise TensorError(f"{field}.state", "is required")
    instruction = msg.instruction
    if not instruction.strip():
        raise TensorError(f"{field}.instruction", "must not be empty")
    if len(instruction) > spec.max_instruction_chars:
        raise TensorError(
            f"{field}.instruction",
            f"has {len(instruction)} characters, more than {spec.max_instruction_chars}",
        )
    return DecodedObservation(images=images, state=state, instruction=instruction)
