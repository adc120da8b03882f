"""SmolVLA through lerobot: the SmolVLM2 backbone (SigLIP-style ViT + Llama decoder) as a routing backbone."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from backbone.base import Backbone, BackboneConfig
from backbone.chunks import RTCConditioning

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation


def smolvla_policy_class() -> Any:
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    return SmolVLAPolicy


def prepare_smolvla_config(policy_cfg: Any, config: BackboneConfig) -> dict[str, dict]:
    """SmolVLA config adjustments before loading; returns preprocessor overrides."""
    # The checkpoint's safetensors hold every weight; building the VLM from its config is enough.
    policy_cfg.load_vlm_weights = False
    overrides: dict[str, dict] = {}
    if config.vlm_model_name:
        policy_cfg.vlm_model_name = config.vlm_model_name
        overrides["tokenizer_processor"] = {"tokenizer_name": config.vlm_model_name}
    return overrides


def cast_smolvla(policy: Any, dtype: torch.dtype) -> None:
    """Only the VLM: casting the whole policy breaks lerobot's action head (dtype mismatch)."""
    if dtype != torch.float32:
        policy.model.vlm_with_expert.vlm.to(dtype=dtype)


class SmolVLABackbone(Backbone):
    """SmolVLA: SmolVLM2 (SigLIP-style ViT + Llama decoder, first num_vlm_layers layers) and an action expert."""

    kind = "smolvla"

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, config: BackboneConfig):
        super().__init__(policy, preprocessor, postprocessor, config)
        from lerobot.policies.rtc.configuration_rtc import RTCConfig

        # RTC on: a chunk without a leftover takes lerobot's plain path (RTCProcessor.denoise_step returns the
        # velocity unguided), so only rows that bring one are conditioned. The horizon is each request's prefix.
        policy.config.rtc_config = RTCConfig(enabled=True, execution_horizon=self.chunk_size)
        policy.init_rtc_processor()
        self.capabilities = dataclasses.replace(self.capabilities, rtc_refusal="")
        self._unnormalizer = next(
            (s for s in postprocessor.steps if type(s).__name__ == "UnnormalizerProcessorStep"), None
        )

    def _rtc_kwargs(self, rtc: Sequence[RTCConditioning]) -> dict[str, Any]:
        # lerobot's RTC compares the leftover with the model's own (normalised) actions, before the
        # postprocessor; the wire carries them as handed out (un-normalised): normalise them back.
        prefix = torch.from_numpy(np.stack([np.asarray(r.prefix, dtype=np.float32) for r in rtc]))
        if self._unnormalizer is not None:
            prefix = self._unnormalizer._normalize_action(prefix, inverse=False)
        return {
            "inference_delay": int(rtc[0].inference_delay),
            "prev_chunk_left_over": prefix.to(self.device, dtype=torch.float32),
            "execution_horizon": int(prefix.shape[1]),
        }

    @property
    def _vlm(self) -> Any:
        return self.policy.model.vlm_with_expert

    def _encoder_input(self) -> tuple[int, int, str] | None:
        size = self.policy.config.resize_imgs_with_padding
        # lerobot stores it as (width, height) and calls resize_with_pad(img, size[1], size[0]): the frame ends
        # at the bottom right, zeros padded on the top and left.
        return None if size is None else (int(size[1]), int(size[0]), "top_left")

    def _vision_dim(self) -> int:
        return int(self._vlm.config.vision_config.hidden_size)

    def _text_dim(self) -> int:
        return int(self._vlm.config.text_config.hidden_size)

    def _vision_hidden(self, pixel_values: torch.Tensor) -> torch.Tensor:
        vision = self._vlm.get_vlm_model().vision_model
        return vision(pixel_values=pixel_values.to(dtype=vision.dtype)).last_hidden_state

    def _install_vision_hook(self) -> None:
        vlm = self._vlm

        def embed_image(image: torch.Tensor) -> torch.Tensor:  # same as lerobot's, vision pass shared
            return vlm.get_vlm_model().connector(self._policy_vision(image))

        vlm.embed_image = embed_image

    def _text_hidden(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        text_model = self._vlm.get_vlm_model().text_model
        return text_model(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state

    def _prepare_images(self, batch: dict) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return self.policy.prepare_images(batch)

    @property
    def tokenizer(self) -> Any:
        return self._vlm.processor.tokenizer

    def _generate_think(self, observation: DecodedObservation, prompt: str, max_new_tokens: int) -> str:
        from PIL import Image

        processor = self._vlm.processor
        camera = self.config.think_camera or self.cameras[0]
        if camera not in observation.images:
            raise ValueError(f"observation.images: Think needs camera {camera!r}")
        image = Image.fromarray(np.ascontiguousarray(observation.images[camera]))
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
        if getattr(processor, "chat_template", None):
            text = processor.apply_chat_template(messages, add_generation_prompt=True)
        else:  # SmolVLM's chat format, for tokenizers saved without a template (the offline fixtures)
            text = f"<|im_start|>User:<image>{prompt}<end_of_utterance>\nAssistant:"
        inputs = processor(text=[text], images=[[image]], return_tensors="pt").to(self.device)
        vlm = self._vlm.vlm
        inputs["pixel_values"] = inputs["pixel_values"].to(dtype=vlm.dtype)
        tokenizer = processor.tokenizer
        out = vlm.generate(
            **inputs,
            max_new_tokens=max_new_tokens,
            do_sample=False,
            pad_token_id=tokenizer.pad_token_id,
            eos_token_id=tokenizer.eos_token_id,
        )
        new_tokens = out[0, inputs["input_ids"].shape[1] :]
        return tokenizer.decode(new_tokens, skip_special_tokens=True)
