"""Camera frames decoded where the backbone runs: JPEG on the GPU (nvJPEG) with ``--device cuda``.

The header is checked first (att_wire.frames.read_header: encoding, size, the pixel limit), so nothing is
allocated on a header's word, on either device. On CUDA a JPEG's bytes go to torchvision's nvJPEG decoder and the
pixels never exist on the host; raw and PNG frames (and every frame on the CPU) are decoded by
att_wire.frames.decode_frame and moved. Either way the result is what ``Backbone.to_batch`` feeds the
preprocessor: a float32 (3, H, W) tensor in [0, 1] on ``device``.
"""

from __future__ import annotations

import numpy as np
import torch

from att_wire.frames import DEFAULT_MAX_IMAGE_PIXELS, decode_frame, read_header
from att_wire.pb import tensor_pb2
from att_wire.tensors import TensorError


def frame_tensor(image: np.ndarray | torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """A decoded frame (an HxWx3 uint8 array, or a (3, H, W) uint8 tensor as nvJPEG gives it) as float32
    (3, H, W) in [0, 1] on ``device``."""
    device = torch.device(device)
    if isinstance(image, torch.Tensor):
        return image.to(device).to(torch.float32).div_(255.0)
    img = np.asarray(image)
    if device.type == "cpu":  # one pass from the wire's read-only uint8 view to a float32 array torch may own
        return torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1).div_(255.0)
    # uint8 over the bus (a quarter of float32's bytes), scaled on the GPU; torch needs a writable array
    host = torch.from_numpy(img if img.flags.writeable else img.copy())
    return host.to(device).permute(2, 0, 1).to(torch.float32).div_(255.0)


def decode_frame_on(
    cam: tensor_pb2.CameraImage,
    field: str,
    device: torch.device | str,
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
) -> torch.Tensor:
    """One CameraImage as float32 (3, H, W) in [0, 1] on ``device``; raises TensorError naming ``field`` for a
    malformed, corrupt or oversized frame, as att_wire.frames.decode_frame does."""
    device = torch.device(device)
    header = read_header(cam, field, max_pixels)
    if device.type != "cuda" or header.encoding != "jpeg":
        return frame_tensor(decode_frame(cam, field, max_pixels), device)
    from torchvision.io import ImageReadMode, decode_jpeg

    fname = f"{field}.jpeg"
    data = torch.frombuffer(bytearray(cam.jpeg), dtype=torch.uint8)
    try:
        chw = decode_jpeg(data, mode=ImageReadMode.RGB, device=device)
    except RuntimeError as exc:  # nvJPEG and libjpeg report corrupt data as RuntimeError
        raise TensorError(fname, f"not a decodable JPEG ({type(exc).__name__})") from None
    if tuple(chw.shape) != (3, header.height, header.width):
        raise TensorError(
            fname, f"decodes to {list(chw.shape[1:])}, its header says {header.height}x{header.width}"
        )
    return frame_tensor(chw, device)
