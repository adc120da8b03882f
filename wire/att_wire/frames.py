"""Camera frames on the wire: raw uint8 HWC, JPEG or PNG.

A frame is encoded once at the robot (optionally resized first to what the backbone's vision encoder is fed),
checked from its header alone where it is only forwarded (no decode, no copy), and decoded once, into uint8,
where its pixels are used. Every check happens before any allocation the header asks for, so a small file that
declares 60000x60000 is refused as cheaply as a wrong camera name.

Pillow encodes and decodes JPEG and PNG (libjpeg-turbo and zlib; the measurements behind the choice are in
docs/performance.md), OpenCV resizes (bilinear with half-pixel centres and no antialiasing, as the backbones'
own ``F.interpolate(..., mode="bilinear", align_corners=False)``). Both are imported only when used: raw frames
need neither; ``pip install att-wire[images]`` brings them.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from att_wire.pb import tensor_pb2
from att_wire.tensors import TensorError

ENCODINGS = ("raw", "jpeg", "png")
# What every client sends unless told otherwise (att sim, att robot, att demo, RoutedPolicy): one place to change.
DEFAULT_ENCODING = "raw"
DEFAULT_JPEG_QUALITY = 90
# A bundle's manifest (and a dataset D) without a record of the frames it was calibrated on.
UNKNOWN = "unknown"
# The largest frame decoded: 16.8 Mpx, 50 MB as uint8 RGB, 8x a 1080p frame. A header that asks for more is
# refused before anything is allocated.
DEFAULT_MAX_IMAGE_PIXELS = 4096 * 4096

_JPEG_SOI = b"\xff\xd8"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Start-of-frame markers (baseline, progressive, lossless, arithmetic); C4 (DHT), C8 (JPG), CC (DAC) are not.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM and RSTn carry no length
_PNG_RGB, _PNG_RGBA = 2, 6


@dataclass(frozen=True)
class FrameEncoding:
    """How a client puts camera frames on the wire."""

    encoding: str = field(
        default=DEFAULT_ENCODING,
        metadata={"help": "camera frames on the wire", "flag": "image_encoding", "choices": ENCODINGS},
    )
    jpeg_quality: int = field(
        default=DEFAULT_JPEG_QUALITY, metadata={"help": "JPEG quality, 1..100 (with --image-encoding jpeg)"}
    )
    resize_at_client: bool = field(
        default=True,
        metadata={
            "help": "resize each frame to the size the backbone feeds its vision encoder before encoding "
            "(when the backbone says one and it is smaller)"
        },
    )

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding: must be one of {', '.join(ENCODINGS)}, got {self.encoding!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: must be in 1..100, got {self.jpeg_quality}")

    def label(self) -> str:
        """e.g. ``jpeg90`` or ``raw``: what a bundle's manifest and the metrics call this encoding."""
        return f"jpeg{self.jpeg_quality}" if self.encoding == "jpeg" else self.encoding


def encoding_kind(label: str) -> str:
    """raw, jpeg or png of a label (``jpeg90`` -> ``jpeg``); UNKNOWN for anything else (an old manifest's "")."""
    kind = "jpeg" if label.startswith("jpeg") else label
    return kind if kind in ENCODINGS else UNKNOWN


def size_label(size: tuple[int, int] | None) -> str:
    """``224x224``, or ``none`` for a frame sent at its camera's size: what D and a manifest record per camera."""
    return "none" if size is None else f"{size[0]}x{size[1]}"


@dataclass(frozen=True)
class FrameHeader:
    """What a frame says about itself, read without decoding it."""

    encoding: str  # raw | jpeg | png
    height: int
    width: int
    nbytes: int  # bytes on the wire


@dataclass(frozen=True)
class EncoderInput:
    """How a backbone brings one camera's frames to its vision encoder (att.v1.CameraInput)."""

    camera: str
    height: int
    width: int
    padding: str = "top_left"  # or "center"

    def fitted(self, height: int, width: int) -> tuple[int, int]:
        """The size of a height x width frame after the backbone's aspect-preserving resize, before padding
        (lerobot's resize_with_pad: ``int(side / max(w / W, h / H))``)."""
        ratio = max(width / self.width, height / self.height)
        return int(height / ratio), int(width / ratio)

    def client_size(self, height: int, width: int) -> tuple[int, int] | None:
        """The size a client resizes a height x width frame to, or None when resizing would not shrink it."""
        fitted = self.fitted(height, width)
        return fitted if fitted[0] < height and fitted[1] <= width else None


def encoder_inputs_from_proto(info: tensor_pb2.BackboneInfo) -> dict[str, EncoderInput]:
    return {
        c.camera: EncoderInput(c.camera, c.encoder_height, c.encoder_width, c.padding or "top_left")
        for c in info.camera_inputs
        if c.encoder_height > 0 and c.encoder_width > 0
    }


def client_sizes(
    inputs: Mapping[str, EncoderInput], images: Mapping[str, np.ndarray]
) -> dict[str, tuple[int, int] | None]:
    """Per camera, the size a client resizes its frame to before encoding (None: sent as it is)."""
    out: dict[str, tuple[int, int] | None] = {}
    for camera, image in images.items():
        entry = inputs.get(camera)
        out[camera] = entry.client_size(*np.shape(image)[:2]) if entry is not None else None
    return out


def encoder_input_to_proto(entry: EncoderInput, out: tensor_pb2.CameraInput) -> tensor_pb2.CameraInput:
    out.camera, out.encoder_height, out.encoder_width, out.padding = (
        entry.camera,
        entry.height,
        entry.width,
        entry.padding,
    )
    return out


# ---- the robot's side: resize, encode ----------------------------------------------------------------------
def resize_frame(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an HxWx3 uint8 frame to ``size`` (height, width), half-pixel centres, no antialiasing:
    within 0.72 grey levels of the backbones' own float interpolation (docs/performance.md), and the same
    function on every side, so a frame resized at the robot equals one resized in the service."""
    import cv2  # the images extra; the services have it too

    if image.shape[:2] == tuple(size):
        return image
    return cv2.resize(np.ascontiguousarray(image), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)


def encode_frame(
    image: np.ndarray, encoding: FrameEncoding, out: tensor_pb2.CameraImage | None = None
) -> tensor_pb2.CameraImage:
    """One HxWx3 uint8 frame into a CameraImage in ``encoding``."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"a camera frame must be HxWx3 uint8, got {img.dtype} {img.shape}")
    msg = out if out is not None else tensor_pb2.CameraImage()
    if encoding.encoding == "raw":
        from att_wire.tensors import to_proto

        to_proto(img, out=msg.raw)
        return msg
    from PIL import Image  # the images extra: only encoded transport needs it

    buf = io.BytesIO()
    pil = Image.fromarray(np.ascontiguousarray(img))
    if encoding.encoding == "jpeg":
        pil.save(buf, format="JPEG", quality=encoding.jpeg_quality)
        msg.jpeg = buf.getvalue()
    else:
        pil.save(buf, format="PNG", compress_level=1)  # level 1: most of the size for a fraction of the time
        msg.png = buf.getvalue()
    return msg


# ---- a forwarding service's side: the header only ----------------------------------------------------------
def read_header(
    cam: tensor_pb2.CameraImage, field: str, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> FrameHeader:
    """The frame's encoding and size from its header alone; raises TensorError naming ``field`` (the camera)
    for anything malformed, unknown or larger than ``max_pixels``. Touches no pixel."""
    kind = cam.WhichOneof("payload")
    if kind == "raw":
        header = _raw_header(cam.raw, f"{field}.raw")
    elif kind == "jpeg":
        header = _jpeg_header(cam.jpeg, f"{field}.jpeg")
    elif kind == "png":
        header = _png_header(cam.png, f"{field}.png")
    else:
        raise TensorError(field, f"no payload set (one of {', '.join(ENCODINGS)})")
    if header.height <= 0 or header.width <= 0:
        raise TensorError(f"{field}.{kind}", f"empty image {header.height}x{header.width}")
    if header.height * header.width > max_pixels:
        raise TensorError(
            f"{field}.{kind}",
            f"declares {header.height}x{header.width} = {header.height * header.width} pixels, "
            f"more than the {max_pixels} this service decodes",
        )
    return header


def _raw_header(tensor: tensor_pb2.Tensor, field: str) -> FrameHeader:
    if tensor.dtype != tensor_pb2.DTYPE_UINT8:
        raise TensorError(field, f"dtype must be uint8, got {tensor_pb2.DType.Name(tensor.dtype)}")
    shape = list(tensor.shape)
    if len(shape) != 3 or shape[2] != 3 or min(shape) < 0:
        raise TensorError(field, f"shape must be [H, W, 3], got {shape}")
    if len(tensor.data) != shape[0] * shape[1] * 3:
        raise TensorError(
            field, f"has {len(tensor.data)} bytes, shape {shape} needs {shape[0] * shape[1] * 3}"
        )
    return FrameHeader("raw", int(shape[0]), int(shape[1]), len(tensor.data))


def _jpeg_header(data: bytes, field: str) -> FrameHeader:
    """Walks the JPEG's marker segments up to its start-of-frame (a few dozen bytes in)."""
    if not data.startswith(_JPEG_SOI):
        raise TensorError(field, "not a JPEG (no start-of-image marker)")
    pos, end = 2, len(data)
    while pos < end:
        if data[pos] != 0xFF:
            raise TensorError(field, f"corrupt JPEG (no marker at byte {pos})")
        while pos < end and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= end:
            break
        marker = data[pos]
        pos += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD9, 0xDA):  # end of image, or scan data before any frame header
            raise TensorError(field, "corrupt JPEG (no frame header before the image data)")
        if pos + 2 > end:
            break
        (length,) = struct.unpack_from(">H", data, pos)
        if length < 2 or pos + length > end:
            break
        if marker in _JPEG_SOF:
            if length < 8:
                raise TensorError(field, "corrupt JPEG (short frame header)")
            precision, height, width, components = struct.unpack_from(">BHHB", data, pos + 2)
            if precision != 8:
                raise TensorError(field, f"JPEG with {precision}-bit samples; only 8-bit is decoded")
            if components not in (1, 3):
                raise TensorError(field, f"JPEG with {components} components; only grey or colour (1 or 3)")
            return FrameHeader("jpeg", height, width, len(data))
        pos += length
    raise TensorError(field, "truncated JPEG (it ends before its frame header)")


def _png_header(data: bytes, field: str) -> FrameHeader:
    if not data.startswith(_PNG_SIGNATURE):
        raise TensorError(field, "not a PNG (no PNG signature)")
    if len(data) < 33:
        raise TensorError(field, "truncated PNG (it ends before its header)")
    length, chunk = struct.unpack_from(">I4s", data, 8)
    if chunk != b"IHDR" or length != 13:
        raise TensorError(field, "corrupt PNG (the first chunk is not a 13-byte IHDR)")
    width, height, depth, colour = struct.unpack_from(">IIBB", data, 16)
    if depth != 8 or colour not in (_PNG_RGB, _PNG_RGBA):
        raise TensorError(
            field, f"PNG with bit depth {depth} and colour type {colour}; only 8-bit RGB or RGBA"
        )
    return FrameHeader("png", height, width, len(data))


# ---- the side that uses the pixels: decode once ------------------------------------------------------------
def decode_frame(
    cam: tensor_pb2.CameraImage, field: str, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> np.ndarray:
    """The frame as HxWx3 uint8 (a read-only view of the message for raw frames). The header is checked
    first (read_header), so nothing larger than ``max_pixels`` is ever allocated; a decoded size that
    contradicts the header, a truncated or a corrupt file raise TensorError naming ``field``."""
    header = read_header(cam, field, max_pixels)
    if header.encoding == "raw":
        return np.frombuffer(cam.raw.data, dtype=np.uint8).reshape(header.height, header.width, 3)
    data = cam.jpeg if header.encoding == "jpeg" else cam.png
    fname = f"{field}.{header.encoding}"
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data), formats=[header.encoding.upper()]) as img:
            if img.size != (header.width, header.height):
                raise TensorError(
                    fname,
                    f"decodes to {img.size[1]}x{img.size[0]}, its header says {header.height}x{header.width}",
                )
            img.load()
            rgb = img if img.mode == "RGB" else img.convert("RGB")
            decoded = np.asarray(rgb, dtype=np.uint8)
    except TensorError:
        raise
    except Exception as exc:  # Pillow raises many types on corrupt data; all mean the same to a client
        raise TensorError(
            fname, f"not a decodable {header.encoding.upper()} ({type(exc).__name__})"
        ) from None
    if decoded.shape != (header.height, header.width, 3):
        raise TensorError(
            fname, f"decodes to {list(decoded.shape)}, its header says {header.height}x{header.width}"
        )
    return decoded
