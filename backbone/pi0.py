"""pi0 through lerobot: the PaliGemma backbone (SigLIP vision tower + Gemma decoder) as a routing backbone.

z_vis: SigLIP last hidden state (before the multi-modal projector), patch mean per camera, mean over cameras.
z_text: Gemma decoder last hidden state on the language tokens alone, masked mean.

lerobot's pi0 fixes its sizes by variant name (gemma_300m / gemma_2b, SigLIP so400m: billions of parameters),
so an offline *tiny* pi0 for tests needs smaller sizes than any variant. ``tiny_pi0_architecture()`` swaps them
in while lerobot builds the model, and the tiny checkpoint records that in ``att_tiny_arch.json`` so that
:func:`load_backbone` rebuilds the same shapes. Real pi0 checkpoints never carry that file and load unchanged.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from backbone.model import Backbone, BackboneConfig
from backbone.pooling import masked_mean

if TYPE_CHECKING:
    from att_wire.observation import DecodedObservation

TINY_ARCH_FILE = "att_tiny_arch.json"
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"
TINY_PI0 = {
    "width": 64,
    "depth": 2,
    "mlp_dim": 128,
    "num_heads": 2,
    "num_kv_heads": 1,
    "head_dim": 32,
    "expert_width": 32,
    "expert_mlp_dim": 64,
    "vision_hidden": 32,
    "vision_intermediate": 64,
    "vision_layers": 2,
    "vision_heads": 2,
    "patch_size": 16,
}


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


def _build_paligemma_tokenizer(out_dir: Path) -> Path:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from testing.checkpoints import _CORPUS

    specials = ["<pad>", "<eos>", "<bos>", "<unk>", "<image>"]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=specials, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    tok.train_from_iterator(_CORPUS, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<bos>",
        eos_token="<eos>",
        pad_token="<pad>",
        unk_token="<unk>",
        model_max_length=8192,
    )
    fast.save_pretrained(out_dir)
    return out_dir


@contextlib.contextmanager
def _local_tokenizer(path: Path) -> Iterator[None]:
    """lerobot's pi0 processor names the hub PaliGemma tokenizer; point that name at a local directory."""
    from lerobot.processor import tokenizer_processor

    original = tokenizer_processor.AutoTokenizer.from_pretrained

    def from_pretrained(name: str, *args: Any, **kwargs: Any) -> Any:
        return original(str(path) if name == PALIGEMMA_TOKENIZER else name, *args, **kwargs)

    tokenizer_processor.AutoTokenizer.from_pretrained = from_pretrained  # type: ignore[method-assign]
    try:
        yield
    finally:
        tokenizer_processor.AutoTokenizer.from_pretrained = original  # type: ignore[method-assign]


def build_pi0_checkpoint(out: Path, *, seed: int = 0, image_size: int = 64, chunk_size: int = 8) -> Path:
    """Tiny random pi0 (``tokenizer/`` + ``policy/``) built offline through lerobot's own classes."""
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

    from testing.checkpoints import (
        LIBERO_ACTION_DIM,
        LIBERO_CAMERAS,
        LIBERO_STATE_DIM,
        _dataset_stats,
        _features,
    )

    tok_dir = _build_paligemma_tokenizer(out / "tokenizer")
    inputs, outputs = _features(LIBERO_CAMERAS, (image_size, image_size), LIBERO_STATE_DIM, LIBERO_ACTION_DIM)
    cfg = PI0Config(
        input_features=inputs,
        output_features=outputs,
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        num_inference_steps=2,
        image_resolution=(image_size, image_size),
        device="cpu",
        dtype="float32",
        push_to_hub=False,
    )
    torch.manual_seed(seed)
    with tiny_pi0_architecture(TINY_PI0), _local_tokenizer(tok_dir):
        policy = PI0Policy(cfg)
        pre, post = make_pi0_pre_post_processors(
            cfg, dataset_stats=_dataset_stats(LIBERO_STATE_DIM, LIBERO_ACTION_DIM)
        )
    policy_dir = out / "policy"
    policy.save_pretrained(policy_dir)
    pre.save_pretrained(policy_dir)
    post.save_pretrained(policy_dir)
    pre_json = policy_dir / "policy_preprocessor.json"
    pre_json.write_text(pre_json.read_text().replace(PALIGEMMA_TOKENIZER, str(tok_dir.resolve())))
    (policy_dir / TINY_ARCH_FILE).write_text(json.dumps({"arch": TINY_PI0, "tokenizer": "../tokenizer"}))
    return policy_dir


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
