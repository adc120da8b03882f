"""Bad camera frames, each a CameraImage built from a small valid frame, and the field its refusal must name."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from att_wire.frames import FrameEncoding, encode_frame
from att_wire.pb import tensor_pb2


def noisy_frame(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def jpeg_bytes(image: np.ndarray) -> bytes:
    return encode_frame(image, FrameEncoding("jpeg")).jpeg


def png_bytes(image: np.ndarray) -> bytes:
    return encode_frame(image, FrameEncoding("png")).png


def sof_offset(data: bytes) -> int:
    """Where a baseline JPEG's SOF0 segment starts (its FF C0 marker)."""
    return data.index(b"\xff\xc0")


def with_jpeg_size(data: bytes, height: int, width: int) -> bytes:
    """The JPEG with its frame header declaring height x width (the scan data unchanged)."""
    at = sof_offset(data) + 5  # marker (2), length (2), precision (1)
    return data[:at] + struct.pack(">HH", height, width) + data[at + 4 :]


def png_declaring(height: int, width: int) -> bytes:
    """A tiny PNG whose IHDR declares height x width RGB (its CRC right, its image data a few bytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = lambda kind, body: (  # noqa: E731
        struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    )
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 16))
        + chunk(b"IEND", b"")
    )


def bad_frames(height: int, width: int) -> dict[str, tuple[tensor_pb2.CameraImage, str]]:
    """name -> (frame, the payload field it is refused on: jpeg, png, or "" for the camera itself)."""
    image = noisy_frame(height, width)
    jpeg, png = jpeg_bytes(image), png_bytes(image)
    header_end = sof_offset(jpeg) + 19  # past SOF0 of a 3-component frame: the header readable, no scan
    # libjpeg decodes most damage to the scan into garbage pixels without a word; a broken Huffman table it
    # refuses (as it does a file cut short).
    dht = jpeg.index(b"\xff\xc4") + 5
    corrupt_jpeg = jpeg[:dht] + b"\xff" * 16 + jpeg[dht + 16 :]
    corrupt_png = png[:41] + bytes(len(png) - 41)  # the IHDR (and its CRC) intact, the rest zeros
    cases = {
        "corrupt jpeg": (corrupt_jpeg, "jpeg"),
        "truncated jpeg": (jpeg[:header_end], "jpeg"),
        "jpeg cut in its scan": (jpeg[: len(jpeg) // 2], "jpeg"),
        "corrupt png": (corrupt_png, "png"),
        "truncated png": (png[:60], "png"),
        "png bomb 60000x60000": (png_declaring(60000, 60000), "png"),
        "jpeg bomb 12000x12000": (with_jpeg_size(jpeg, 12000, 12000), "jpeg"),
        "jpeg bomb 30000x30000": (with_jpeg_size(jpeg, 30000, 30000), "jpeg"),
        # A header that says one row more than was encoded: Pillow decodes to the header's size (libjpeg fills
        # the row), so what is refused is the size, not the camera's.
        "jpeg header taller than its data": (with_jpeg_size(jpeg, height + 1, width), "jpeg"),
        "not a jpeg": (b"GIF89a" + bytes(64), "jpeg"),
        "not a png": (b"\x89PNX" + bytes(64), "png"),
    }
    frames = {}
    for name, (data, kind) in cases.items():
        msg = tensor_pb2.CameraImage()
        setattr(msg, kind, data)
        frames[name] = (msg, kind)
    frames["no payload"] = (tensor_pb2.CameraImage(), "")
    return frames


def refused_field(camera: str, kind: str, prefix: str = "observation") -> str:
    field = f"{prefix}.images[{camera!r}]"
    return f"{field}.{kind}" if kind else field
