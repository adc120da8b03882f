"""Observations on the wire: images per named camera, proprioceptive state and the instruction.

A plain-Python observation is ``{"images": {camera: HxWx3 uint8}, "state": float32 (S,), "instruction": str}``.
``check_observation`` validates everything a peer could get wrong from the frames' headers alone (what a
forwarding service needs); ``observation_from_proto`` also decodes the frames (what the service using the pixels
needs). Both raise :class:`TensorError` naming the field, e.g. ``observation.images['wrist_image'].jpeg``, so
servers can answer INVALID_ARGUMENT with that name. Frames: att_wire.frames.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from att_wire.frames import (
    DEFAULT_MAX_IMAGE_PIXELS,
    EncoderInput,
    FrameEncoding,
    FrameHeader,
    decode_frame,
    encode_frame,
    read_header,
    resize_frame,
)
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
        default=None, metadata={"help": "(height, width) of the camera frames; None: any"}
    )
    encoder_inputs: tuple[EncoderInput, ...] = field(
        default=(),
        metadata={
            "help": "per camera, the encoder's input: frames resized to it at the client are accepted too"
        },
    )
    max_image_pixels: int = field(
        default=DEFAULT_MAX_IMAGE_PIXELS, metadata={"help": "largest frame decoded (height x width)"}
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
        if self.max_image_pixels <= 0:
            raise ValueError("ObservationSpec.max_image_pixels must be positive")

    def encoder_input(self, camera: str) -> EncoderInput | None:
        return next((e for e in self.encoder_inputs if e.camera == camera), None)

    def accepted_sizes(self, camera: str) -> tuple[tuple[int, int], ...]:
        """The frame sizes accepted for ``camera``: the camera size, and that size resized at the client to
        the encoder's input. Empty: any size."""
        if self.image_shape is None:
            return ()
        height, width = self.image_shape
        sizes: list[tuple[int, int]] = [(height, width)]
        entry = self.encoder_input(camera)
        resized = entry.client_size(*self.image_shape) if entry is not None else None
        if resized is not None:
            sizes.append(resized)
        return tuple(sizes)


@dataclass
class DecodedObservation:
    images: dict[str, np.ndarray]
    state: np.ndarray | None
    instruction: str

    def as_dict(self) -> dict:
        return {"images": self.images, "state": self.state, "instruction": self.instruction}


@dataclass
class CheckedObservation:
    """An observation checked without decoding its frames: each camera's header, the state, the instruction."""

    frames: dict[str, FrameHeader]
    state: np.ndarray | None
    instruction: str

    @property
    def nbytes(self) -> int:
        """Bytes of the frames on the wire."""
        return sum(h.nbytes for h in self.frames.values())

    def encoding(self) -> str:
        """The frames' encoding: raw, jpeg or png, or "mixed"."""
        kinds = {h.encoding for h in self.frames.values()}
        return kinds.pop() if len(kinds) == 1 else "mixed"


def observation_to_proto(
    images: Mapping[str, np.ndarray],
    state: np.ndarray | None,
    instruction: str,
    *,
    encoding: FrameEncoding | None = None,
    sizes: Mapping[str, tuple[int, int]] | None = None,
    out: tensor_pb2.Observation | None = None,
) -> tensor_pb2.Observation:
    """Builds an Observation message: each frame resized to ``sizes[camera]`` where given, then encoded as
    ``encoding`` says (raw by default)."""
    msg = out if out is not None else tensor_pb2.Observation()
    encoding = encoding or FrameEncoding()
    for name, image in images.items():
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"images[{name!r}] must be HxWx3 uint8, got {img.dtype} {img.shape}")
        size = (sizes or {}).get(name)
        encode_frame(resize_frame(img, size) if size is not None else img, encoding, out=msg.images[name])
    if state is not None:
        to_proto(np.asarray(state, dtype=np.float32).reshape(-1), out=msg.state)
    msg.instruction = instruction
    return msg


def observation_dict_to_proto(
    obs: Mapping,
    *,
    encoding: FrameEncoding | None = None,
    sizes: Mapping[str, tuple[int, int]] | None = None,
) -> tensor_pb2.Observation:
    """The plain-dict form used by the sim and robot clients."""
    return observation_to_proto(
        obs["images"], obs.get("state"), obs["instruction"], encoding=encoding, sizes=sizes
    )


def check_observation(
    msg: tensor_pb2.Observation, spec: ObservationSpec | None = None, field: str = "observation"
) -> CheckedObservation:
    """Validates an Observation from its frames' headers (no frame is decoded or copied); raises TensorError
    naming the offending field."""
    spec = spec or ObservationSpec()
    names = set(msg.images.keys())
    if spec.cameras and names != set(spec.cameras):
        missing = sorted(set(spec.cameras) - names)
        extra = sorted(names - set(spec.cameras))
        parts = ([f"missing {missing}"] if missing else []) + ([f"unexpected {extra}"] if extra else [])
        raise TensorError(f"{field}.images", f"camera set must be {sorted(spec.cameras)}: {', '.join(parts)}")
    if not names:
        raise TensorError(f"{field}.images", "at least one camera image is required")
    frames: dict[str, FrameHeader] = {}
    for name in sorted(names):
        fname = f"{field}.images[{name!r}]"
        header = read_header(msg.images[name], fname, spec.max_image_pixels)
        accepted = spec.accepted_sizes(name)
        if accepted and (header.height, header.width) not in accepted:
            want = " or ".join(f"{h}x{w}" for h, w in accepted)
            raise TensorError(
                f"{fname}.{header.encoding}", f"expected {want}, got {header.height}x{header.width}"
            )
        frames[name] = header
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
    return CheckedObservation(frames=frames, state=state, instruction=instruction)


def observation_from_proto(
    msg: tensor_pb2.Observation, spec: ObservationSpec | None = None, field: str = "observation"
) -> DecodedObservation:
    """Checks (check_observation), then decodes every frame to HxWx3 uint8 once."""
    spec = spec or ObservationSpec()
    checked = check_observation(msg, spec, field)
    images = {
        name: decode_frame(msg.images[name], f"{field}.images[{name!r}]", spec.max_image_pixels)
        for name in checked.frames
    }
    return DecodedObservation(images=images, state=checked.state, instruction=checked.instruction)
