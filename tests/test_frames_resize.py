# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
"""A frame resized at the client is what the tiny SmolVLA sees of the full-size frame, and both stay close to
lerobot's own float resize of the full-size frame (the path before frames were shrunk in uint8)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from backbone_fixtures import tiny_backbone, tiny_checkpoint  # noqa: F401
from frame_cases import noisy_frame

from att_wire.frames import resize_frame
from att_wire.observation import DecodedObservation

# Larger than the tiny encoder's 64x64: an exact halving (to 48x64) and an uneven ratio (to 42x64).
FRAME_SIZES = [(96, 128), (100, 150)]
# Measured: 0.50 and 0.77 grey levels (noise and smooth frames alike); z_vis 0.0077 and 0.0032 (|z_vis| ~1).
MAX_PIXEL_LEVELS = 1.0
MAX_Z_VIS = 0.015


def _observation(images: dict[str, np.ndarray]) -> DecodedObservation:
    return DecodedObservation(images=images, state=np.zeros(8, np.float32), instruction="pick up the bowl")


def _frames(backbone, size: tuple[int, int]) -> tuple[DecodedObservation, DecodedObservation]:
    """The full-size observation and the same resized at the client to each camera's client_size."""
    full = {c: noisy_frame(*size, seed=i) for i, c in enumerate(backbone.cameras)}
    sizes = {c: backbone.encoder_inputs[c].client_size(*size) for c in backbone.cameras}
    assert all(s is not None and s[0] < size[0] for s in sizes.values()), sizes
    return _observation(full), _observation({c: resize_frame(f, sizes[c]) for c, f in full.items()})


@pytest.mark.parametrize("size", FRAME_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_a_client_resized_frame_gives_the_batch_and_z_vis_of_the_full_size_frame(tiny_backbone, size):
    full, resized = _frames(tiny_backbone, size)
    encoder = tiny_backbone.encoder_inputs[tiny_backbone.cameras[0]]
    fitted = encoder.fitted(*size)
    from_full, from_client = tiny_backbone.to_batch(full), tiny_backbone.to_batch(resized)
    for key in tiny_backbone.image_keys:
        # lerobot's preprocessor took the small frame as it is: the policy's resize_with_pad only pads it.
        assert from_client[key].shape == (1, 3, *fitted)
        assert torch.equal(from_full[key], from_client[key]), key
    pixels, _ = tiny_backbone._prepare_images(from_client)
    assert [p.shape for p in pixels] == [(1, 3, encoder.height, encoder.width)] * len(pixels)
    z_full, z_client = tiny_backbone.embed([full])[0], tiny_backbone.embed([resized])[0]
    np.testing.assert_allclose(z_client, z_full, rtol=0, atol=1e-6)


@pytest.mark.parametrize("size", FRAME_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_the_uint8_resize_stays_close_to_lerobots_float_resize(tiny_backbone, size, monkeypatch):
    full, resized = _frames(tiny_backbone, size)
    pixels, _ = tiny_backbone._prepare_images(tiny_backbone.to_batch(resized))
    z_vis = tiny_backbone.embed([resized])[0]
    # Without encoder inputs to_batch hands the full-size float frame to lerobot, which resizes it itself.
    monkeypatch.setattr(tiny_backbone, "encoder_inputs", {})
    old_batch = tiny_backbone.to_batch(full)
    assert old_batch[tiny_backbone.image_keys[0]].shape == (1, 3, *size)
    old_pixels, _ = tiny_backbone._prepare_images(old_batch)
    old_z_vis = tiny_backbone.embed([full])[0]
    # Pixel values in [-1, 1]: 2 / 255 per grey level.
    levels = max(float((new - old).abs().max()) * 127.5 for new, old in zip(pixels, old_pixels, strict=True))
    assert 0 < levels <= MAX_PIXEL_LEVELS
    z_diff = float(np.abs(z_vis - old_z_vis).max())
    assert 0 < z_diff <= MAX_Z_VIS
