"""Frames decoded where the backbone runs (backbone.frames): on the CPU through att_wire.frames, the same checks
first; the CUDA path (nvJPEG) is compared with the CPU's in tests/test_gpu.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from att_wire.frames import FrameEncoding, encode_frame
from att_wire.pb import tensor_pb2
from att_wire.tensors import TensorError
from backbone import decode_frame_on, frame_tensor


def scene(height: int = 48, width: int = 64) -> np.ndarray:
    """A smooth gradient with a little noise: JPEG keeps it within a few grey levels."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([x * 255 / width, y * 255 / height, (x + y) * 127 / (width + height)], axis=-1)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def as_chw_float(img: np.ndarray) -> np.ndarray:
    return img.transpose(2, 0, 1).astype(np.float32) / 255.0


@pytest.mark.parametrize("encoding", ["raw", "png"])
def test_lossless_frames_decode_to_their_pixels_scaled_to_unit_range(encoding: str) -> None:
    img = scene()
    out = decode_frame_on(encode_frame(img, FrameEncoding(encoding)), "observation.images['image']", "cpu")
    assert out.dtype == torch.float32 and out.device.type == "cpu" and tuple(out.shape) == (3, 48, 64)
    np.testing.assert_array_equal(out.numpy(), as_chw_float(img))


def test_a_jpeg_frame_decodes_on_the_cpu_close_to_its_pixels() -> None:
    img = scene()
    out = decode_frame_on(encode_frame(img, FrameEncoding("jpeg", 95)), "cam", torch.device("cpu"))
    assert tuple(out.shape) == (3, 48, 64)
    err = np.abs(out.numpy() - as_chw_float(img)) * 255
    assert err.mean() < 2.0 and err.max() < 20


def test_a_read_only_wire_frame_becomes_a_tensor_torch_owns() -> None:
    img = scene()
    view = np.frombuffer(img.tobytes(), dtype=np.uint8).reshape(img.shape)  # what a raw frame decodes to
    assert not view.flags.writeable
    out = frame_tensor(view, "cpu")
    out.mul_(2.0)  # writable, and no alias of the message's bytes
    np.testing.assert_array_equal(view, img)
    np.testing.assert_allclose(out.numpy(), 2 * as_chw_float(img))


def test_a_uint8_chw_tensor_is_scaled_like_an_array() -> None:
    img = scene()
    chw = torch.from_numpy(img.copy()).permute(2, 0, 1)
    np.testing.assert_array_equal(frame_tensor(chw, "cpu").numpy(), frame_tensor(img, "cpu").numpy())


def test_a_corrupt_jpeg_is_refused_naming_the_field() -> None:
    good = encode_frame(scene(), FrameEncoding("jpeg"))
    cam = tensor_pb2.CameraImage(jpeg=good.jpeg[: len(good.jpeg) // 3])
    with pytest.raises(TensorError, match=r"observation.images\['image'\].jpeg"):
        decode_frame_on(cam, "observation.images['image']", "cpu")


def test_a_header_over_the_pixel_limit_is_refused_before_any_decode() -> None:
    cam = encode_frame(scene(), FrameEncoding("jpeg"))
    with pytest.raises(TensorError, match="more than the 1000 this service decodes"):
        decode_frame_on(cam, "cam", "cpu", max_pixels=1000)
