"""Pooling of VLM hidden states into the routing embeddings of paper Section III-A.

z_vis: ViT last hidden state, spatial mean over the S_v patches of each camera, then mean over the N_c cameras.
z_text: text decoder last hidden state on the language tokens alone, masked mean over the real tokens.
z_fused = [l2norm(z_vis) || l2norm(z_text)] is the detector's ``detector.fuse``: the embedding service fuses.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["masked_mean", "spatial_mean", "vision_embedding"]


def spatial_mean(hidden: torch.Tensor) -> torch.Tensor:
    """(B, S_v, D) -> (B, D): average over the patches of one camera, in float32."""
    if hidden.ndim != 3:
        raise ValueError(f"hidden: expected (B, S, D), got {tuple(hidden.shape)}")
    return hidden.float().mean(dim=1)


def vision_embedding(
    per_camera: Sequence[torch.Tensor], camera_masks: Sequence[torch.Tensor]
) -> torch.Tensor:
    """z_vis (B, D_v): patch mean per camera, then mean over the cameras present (mask True) in each sample.

    ``per_camera[c]`` is the ViT last hidden state (B, S_v, D_v) of camera c; ``camera_masks[c]`` is (B,) bool
    (False for lerobot's empty padding cameras, which must not dilute the mean).
    """
    if not per_camera or len(per_camera) != len(camera_masks):
        raise ValueError("per_camera and camera_masks must be non-empty and of equal length")
    pooled = torch.stack([spatial_mean(h) for h in per_camera], dim=1)  # (B, C, D)
    mask = torch.stack(
        [m.to(device=pooled.device, dtype=torch.float32) for m in camera_masks], dim=1
    )  # (B, C)
    count = mask.sum(dim=1, keepdim=True)
    if bool((count == 0).any()):
        raise ValueError("camera_masks: a sample has no camera present")
    return (pooled * mask[:, :, None]).sum(dim=1) / count


def masked_mean(hidden: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """z_text (B, D_t): mean of (B, S_t, D_t) over the positions where ``attention_mask`` is 1 (padding ignored)."""
    if hidden.ndim != 3 or attention_mask.shape != hidden.shape[:2]:
        raise ValueError(
            f"masked_mean: hidden {tuple(hidden.shape)} and mask {tuple(attention_mask.shape)} disagree"
        )
    mask = attention_mask.to(device=hidden.device, dtype=torch.float32)
    count = mask.sum(dim=1, keepdim=True)
    if bool((count == 0).any()):
        raise ValueError("attention_mask: a sequence has no real token")
    return (hidden.float() * mask[:, :, None]).sum(dim=1) / count
