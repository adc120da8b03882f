"""att_wire.frames: headers read without decoding, round trips, and bad frames refused naming the field."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from frame_cases import bad_frames

from att_wire.frames import FrameEncoding, decode_frame, encode_frame, read_header
from att_wire.tensors import TensorError

FIELD = "observation.images['image']"


@pytest.mark.parametrize("encoding", ["raw", "jpeg", "png"])
def test_header_says_encoding_and_size_and_round_trips(encoding):
    # A smooth scene (what a camera sees); JPEG's error on pure noise is large by design.
    y, x = np.mgrid[0:48, 0:64]
    image = np.stack([x * 4, y * 5, (x + y) * 2], axis=-1).astype(np.uint8)
    msg = encode_frame(image, FrameEncoding(encoding))
    header = read_header(msg, FIELD)
    assert (header.encoding, header.height, header.width) == (encoding, 48, 64)
    assert header.nbytes == len(msg.raw.data if encoding == "raw" else getattr(msg, encoding))
    decoded = decode_frame(msg, FIELD)
    assert decoded.dtype == np.uint8 and decoded.shape == (48, 64, 3)
    if encoding == "jpeg":  # lossy: q90 keeps a smooth scene within a couple of levels
        assert np.abs(decoded.astype(int) - image).mean() < 2.0
    else:
        np.testing.assert_array_equal(decoded, image)


TALLER = "jpeg header taller than its data"


@pytest.mark.parametrize("name", sorted(set(bad_frames(48, 64)) - {TALLER}))
def test_bad_frame_is_refused_naming_its_field(name):
    msg, kind = bad_frames(48, 64)[name]
    with pytest.raises(TensorError) as err:
        decode_frame(msg, FIELD)
    assert err.value.field == (f"{FIELD}.{kind}" if kind else FIELD)


def test_a_jpeg_header_taller_than_its_data_decodes_to_the_header_size():
    """libjpeg fills the missing row: the decoded size never contradicts the header, so what refuses such a
    frame is the camera's size (check_observation), at every service."""
    msg, _ = bad_frames(48, 64)[TALLER]
    assert read_header(msg, FIELD).height == 49
    assert decode_frame(msg, FIELD).shape == (49, 64, 3)


def test_bombs_are_refused_before_any_large_allocation():
    frames = bad_frames(48, 64)
    bombs = [frames[n][0] for n in frames if "bomb" in n]
    tracemalloc.start()
    try:
        for _ in range(20):
            for msg in bombs:
                with pytest.raises(TensorError, match="more than"):
                    decode_frame(msg, FIELD)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, f"peak {peak} bytes while refusing frames that declare up to 2.7 GB"
