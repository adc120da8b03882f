"""Loads a lerobot checkpoint as a backbone: one row per supported lerobot policy type."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import torch

from backbone.base import VLM_DTYPES, Backbone, BackboneConfig
from backbone.pi0 import Pi0Backbone, pi0_build_context, pi0_policy_class, prepare_pi0_config
from backbone.smolvla import SmolVLABackbone, cast_smolvla, prepare_smolvla_config, smolvla_policy_class

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Architecture:
    """What loading one lerobot policy type takes."""

    policy_class: Callable[[], Any]  # the lerobot policy class, imported on use
    prepare_config: Callable[[Any, BackboneConfig], dict[str, dict]]  # returns preprocessor overrides
    build_context: Callable[[str], AbstractContextManager[None]]  # entered while the policy is built
    backbone_class: type[Backbone]
    # Puts the loaded VLM in vlm_dtype; None where prepare_config sets lerobot's own dtype option.
    cast: Callable[[Any, torch.dtype], None] | None


ARCHITECTURES: dict[str, Architecture] = {
    "smolvla": Architecture(
        policy_class=smolvla_policy_class,
        prepare_config=prepare_smolvla_config,
        build_context=lambda checkpoint: contextlib.nullcontext(),
        backbone_class=SmolVLABackbone,
        cast=cast_smolvla,
    ),
    "pi0": Architecture(
        policy_class=pi0_policy_class,
        prepare_config=prepare_pi0_config,
        build_context=pi0_build_context,
        backbone_class=Pi0Backbone,
        cast=None,
    ),
}


def load_backbone(config: BackboneConfig) -> Backbone:
    """Loads a SmolVLA or pi0 checkpoint (local directory or hub id) with lerobot's pre/post processors."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    if not config.checkpoint:
        raise ValueError("checkpoint: a local directory or hub id is required")
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    policy_cfg = PreTrainedConfig.from_pretrained(config.checkpoint)
    kind = policy_cfg.type
    arch = ARCHITECTURES.get(kind)
    if arch is None:
        raise ValueError(f"checkpoint: policy type {kind!r} is not supported ({', '.join(ARCHITECTURES)})")
    policy_cls = arch.policy_class()
    policy_cfg.device = config.device
    pre_overrides: dict[str, dict] = {"device_processor": {"device": config.device}}
    pre_overrides.update(arch.prepare_config(policy_cfg, config))
    with arch.build_context(config.checkpoint):
        policy = policy_cls.from_pretrained(config.checkpoint, config=policy_cfg)
    pre, post = make_pre_post_processors(
        policy_cfg,
        pretrained_path=config.checkpoint,
        preprocessor_overrides=pre_overrides,
        postprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    if arch.cast is not None:
        arch.cast(policy, VLM_DTYPES[config.vlm_dtype])
    backbone = arch.backbone_class(policy, pre, post, config)
    logger.info(
        "loaded %s (%s, vlm %s) on %s", backbone.info.backbone_id, kind, config.vlm_dtype, config.device
    )
    return backbone
