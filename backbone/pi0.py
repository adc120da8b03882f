"""pi0 through lerobot: the PaliGemma backbone (SigLIP vision tower + Gemma decoder) as a routing backbone.

z_vis: SigLIP last hidden state (before the multi-modal projector), patch mean per camera, mean over cameras.
z_text: Gemma decoder last hidden state on the language tokens alone, masked mean.

lerobot's pi0 fixes its sizes by variant name (gemma_300m / gemma_2b, SigLIP so400m: billions of parameters),
so an offline *tiny* pi0 for tests needs smaller sizes than any variant. ``tiny_pi0_architecture()`` swaps them
in while lerobot builds the model; the tiny checkpoint (testing.checkpoints.pi0) records its sizes in
``TINY_ARCH_FILE`` and ``pi0_build_context`` swaps them in again on loading. Real pi0 checkpoints never carry that
file and load unchanged.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from backbone.base import Backbone, BackboneConfig
from backbone.pooling import masked_mean

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation

TINY_ARCH_FILE = "att_tiny_arch.json"


@contextlib.contextmanager
def tiny_pi0_architecture(arch: dict) -> Iterator[None]:
    """Makes lerobot's pi0 build ``arch``'s sizes instead of gemma_2b / gemma_300m and SigLIP so400m."""
    from lerobot.policies.pi0 import modeling_pi0

    real_paligemma = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    original_gemma = modeling_pi0.get_gemma_config

    def tiny_paligemma(config: Any) -> Any:
        # lerobot sets the so400m MLP width and a 2048 projection just before this; shrink the vision tower.
        vision = config.vision_config
        vision.hidden_size = arch["vision_hidden"]
        vision.intermediate_size = arch["vision_intermediate"]
        vision.num_hidden_layers = arch["vision_layers"]
        vision.num_attention_heads = arch["vision_heads"]
        vision.patch_size = arch["patch_size"]
        vision.projection_dim = arch["width"]
        config.text_config.hidden_size = arch["width"]
        config.projection_dim = arch["width"]
        config.hidden_size = arch["width"]
        return real_paligemma(config=config)

    def gemma_config(variant: str) -> Any:
        if variant == "gemma_2b":  # the PaliGemma decoder
            return modeling_pi0.GemmaConfig(
                arch["width"],
                arch["depth"],
                arch["mlp_dim"],
                arch["num_heads"],
                arch["num_kv_heads"],
                arch["head_dim"],
            )
        return modeling_pi0.GemmaConfig(
            arch["expert_width"],
            arch["depth"],
            arch["expert_mlp_dim"],
            arch["num_heads"],
            arch["num_kv_heads"],
            arch["head_dim"],
        )

    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = tiny_paligemma
    modeling_pi0.get_gemma_config = gemma_config
    try:
        yield
    finally:
        modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = real_paligemma
        modeling_pi0.get_gemma_config = original_gemma


def pi0_policy_class() -> Any:
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    return PI0Policy


def prepare_pi0_config(policy_cfg: Any, config: BackboneConfig) -> dict[str, dict]:
    """pi0 config adjustments before loading; returns preprocessor overrides."""
    policy_cfg.dtype = config.vlm_dtype  # lerobot's own bf16 mode (it keeps the vision tower in float32)
    overrides: dict[str, dict] = {}
    if config.vlm_model_name:  # a local PaliGemma tokenizer for a hub checkpoint
        overrides["tokenizer_processor"] = {"tokenizer_name": config.vlm_model_name}
    return overrides


@contextlib.contextmanager
def pi0_build_context(checkpoint: str) -> Iterator[None]:
    """The tiny architecture for fixture checkpoints; nothing for real ones."""
    marker = Path(checkpoint) / TINY_ARCH_FILE
    if not marker.is_file():
        yield
        return
    meta = json.loads(marker.read_text())
    with tiny_pi0_architecture(meta["arch"]):
        yield


class Pi0Backbone(Backbone):
    kind = "pi0"

    @property
    def _pwe(self) -> Any:
        return self.policy.model.paligemma_with_expert

    @property
    def _paligemma(self) -> Any:
        return self._pwe.paligemma

    def _encoder_input(self) -> tuple[int, int, str] | None:
        # resize_with_pad_torch(img, *image_resolution): (height, width), padded on both sides equally.
        height, width = self.policy.config.image_resolution
        return int(height), int(width), "center"

    def _vision_dim(self) -> int:
        return int(self._paligemma.config.vision_config.hidden_size)

    def _text_dim(self) -> int:
        return int(self._paligemma.config.text_config.hidden_size)

    def _vision_hidden(self, pixel_values: torch.Tensor) -> torch.Tensor:
        tower = self._paligemma.model.vision_tower
        dtype = next(tower.parameters()).dtype
        return tower(pixel_values.to(dtype)).last_hidden_state

    def _install_vision_hook(self) -> None:
        pwe = self._pwe

        def embed_image(image: torch.Tensor) -> torch.Tensor:  # lerobot's, with the vision pass shared
            out_dtype = image.dtype
            hidden = self._policy_vision(image.to(torch.float32))
            features = pwe.paligemma.model.multi_modal_projector(hidden)
            return features.to(out_dtype) if features.dtype != out_dtype else features

        pwe.embed_image = embed_image

    def _embed_text_locked(self, texts: Sequence[str]) -> np.ndarray:
        # lerobot's PiGemma decoder does not honour a 2D padding mask when called on its own (pi0 passes its
        # own 4D prefix masks), so padded batches would leak padding into real tokens: encode each text
        # unpadded, which makes the masked mean a plain mean over its real tokens.
        rows = []
        for text in texts:
            ids, mask = self._text_tokens([text])
            rows.append(masked_mean(self._text_hidden(ids, mask), mask).cpu().numpy())
        return np.concatenate(rows, axis=0).astype(np.float32)

    def _text_hidden(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        lm = self._paligemma.model.language_model
        return lm(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state

    def _prepare_images(self, batch: dict) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return self.policy._preprocess_images(batch)

    @property
    def tokenizer(self) -> Any:
        for step in self.preprocessor.steps:
            tok = getattr(step, "input_tokenizer", None)
            if tok is not None:
                return tok
        raise RuntimeError("the pi0 preprocessor has no tokenizer step")

    def _generate_think(self, observation: DecodedObservation, prompt: str, max_new_tokens: int) -> str:
        # PaliGemma prompt layout: image tokens, then BOS + text + "\n"; greedy decoding of the answer.
        camera = self.config.think_camera or self.cameras[0]
        if camera not in observation.images:
            raise ValueError(f"observation.images: Think needs camera {camera!r}")
        frame = (
            torch.from_numpy(np.array(observation.images[camera], copy=True)).permute(2, 0, 1).float() / 255.0
        )
        images, _ = self._prepare_images(
            {self.image_keys[self.cameras.index(camera)]: frame[None].to(self.device)}
        )
        pixel_values = images[0]
        tok = self.tokenizer
        cfg = self._paligemma.config
        n_image = (cfg.vision_config.image_size // cfg.vision_config.patch_size) ** 2
        text_ids = tok(prompt + "\n", add_special_tokens=False)["input_ids"]
        ids = [cfg.image_token_id] * n_image + [tok.bos_token_id] + text_ids
        input_ids = torch.tensor([ids], device=self.device)
        out = self._paligemma.generate(
            input_ids=input_ids,
            attention_mask=torch.ones_like(input_ids),
            token_type_ids=torch.zeros_like(input_ids),
            pixel_values=pixel_values,
            max_new_tokens=max_new_tokens,
            do_sample=False,
            pad_token_id=tok.pad_token_id,
            eos_token_id=tok.eos_token_id,
        )
        return tok.decode(out[0, input_ids.shape[1] :], skip_special_tokens=True)
