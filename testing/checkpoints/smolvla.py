"""Offline random-weight SmolVLA checkpoints: no hub, no downloaded weights.

lerobot builds SmolVLA's VLM from ``AutoConfig.from_pretrained(vlm_model_name)`` when ``load_vlm_weights=False``
and always loads the processor and tokenizer from the same name. So a checkpoint here is two directories:
``vlm/`` (SmolVLM config, processor config and a tokenizer trained with the `tokenizers` library) and
``policy/`` (lerobot ``save_pretrained`` of the policy plus its pre/post processors, pointing at ``vlm/``).

The tiny architecture keeps the tests fast; ``build_full_smolvla`` uses the public SmolVLM2-500M values
for benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from testing.checkpoints.common import (
    CORPUS,
    LIBERO_ACTION_DIM,
    LIBERO_CAMERAS,
    LIBERO_STATE_DIM,
    dataset_stats,
    policy_features,
)

# SmolVLM chat special tokens; lerobot reads fake_image_token_id / global_image_token_id off the tokenizer.
_SPECIAL = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
_BOS, _EOS = "<|im_start|>", "<|endoftext|>"


@dataclass(frozen=True)
class SmolVLMArch:
    """Architecture values of the SmolVLM inside SmolVLA (vision ViT + Llama text decoder)."""

    vision_hidden: int
    vision_intermediate: int
    vision_layers: int
    vision_heads: int
    image_size: int
    patch_size: int
    text_hidden: int
    text_intermediate: int
    text_layers: int
    text_heads: int
    text_kv_heads: int
    head_dim: int
    scale_factor: int
    vocab_size: int | None  # None: the trained tokenizer's size
    num_vlm_layers: int  # SmolVLA keeps the first num_vlm_layers text layers
    rope_theta: float = 100000.0


TINY_ARCH = SmolVLMArch(
    vision_hidden=32,
    vision_intermediate=64,
    vision_layers=2,
    vision_heads=2,
    image_size=64,
    patch_size=16,
    text_hidden=64,
    text_intermediate=128,
    text_layers=6,
    text_heads=4,
    text_kv_heads=2,
    head_dim=16,
    scale_factor=2,
    vocab_size=None,
    num_vlm_layers=4,
)
# Public SmolVLM2-500M-Video-Instruct values.
FULL_ARCH = SmolVLMArch(
    vision_hidden=768,
    vision_intermediate=3072,
    vision_layers=12,
    vision_heads=12,
    image_size=512,
    patch_size=16,
    text_hidden=960,
    text_intermediate=2560,
    text_layers=32,
    text_heads=15,
    text_kv_heads=5,
    head_dim=64,
    scale_factor=4,
    vocab_size=49280,
    num_vlm_layers=16,
)


def _build_tokenizer(vocab_size: int | None):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = [_EOS, _BOS, *_SPECIAL.values()]
    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=specials, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    tok.train_from_iterator(CORPUS, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token=_BOS,
        eos_token=_EOS,
        pad_token=_EOS,
        extra_special_tokens=dict(_SPECIAL),
        model_max_length=8192,
    )
    size = len(fast) if vocab_size is None else vocab_size
    if size < len(fast):
        raise ValueError(f"vocab_size {size} is smaller than the tokenizer's {len(fast)} tokens")
    return fast, size


def build_vlm_dir(out_dir: Path, arch: SmolVLMArch) -> Path:
    """Writes a SmolVLM config + processor + tokenizer directory (no weights) that lerobot can load offline."""
    from transformers import (
        LlamaConfig,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )
    from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

    out_dir.mkdir(parents=True, exist_ok=True)
    tokenizer, vocab = _build_tokenizer(arch.vocab_size)
    image_token_id = tokenizer.convert_tokens_to_ids(_SPECIAL["image_token"])
    vision = SmolVLMVisionConfig(
        hidden_size=arch.vision_hidden,
        intermediate_size=arch.vision_intermediate,
        num_hidden_layers=arch.vision_layers,
        num_attention_heads=arch.vision_heads,
        image_size=arch.image_size,
        patch_size=arch.patch_size,
    )
    text = LlamaConfig(
        vocab_size=vocab,
        hidden_size=arch.text_hidden,
        intermediate_size=arch.text_intermediate,
        num_hidden_layers=arch.text_layers,
        num_attention_heads=arch.text_heads,
        num_key_value_heads=arch.text_kv_heads,
        head_dim=arch.head_dim,
        rope_theta=arch.rope_theta,
        rms_norm_eps=1e-5,
        max_position_embeddings=8192,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    config = SmolVLMConfig(
        vision_config=vision,
        text_config=text,
        scale_factor=arch.scale_factor,
        image_token_id=image_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )
    config.save_pretrained(out_dir)
    image_seq_len = (arch.image_size // arch.patch_size) ** 2 // arch.scale_factor**2
    size = {"longest_edge": arch.image_size}
    image_processor = SmolVLMImageProcessor(
        do_image_splitting=False,
        do_resize=True,
        size=size,
        max_image_size=size,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )
    video_processor = SmolVLMVideoProcessor(size=size, max_image_size=size)
    processor = SmolVLMProcessor(image_processor, tokenizer, video_processor, image_seq_len=image_seq_len)
    processor.save_pretrained(out_dir)
    return out_dir


def build_smolvla(
    out_dir: Path | str,
    arch: SmolVLMArch,
    *,
    cameras: tuple[str, ...] = LIBERO_CAMERAS,
    image_hw: tuple[int, int] | None = None,
    state_dim: int = LIBERO_STATE_DIM,
    action_dim: int = LIBERO_ACTION_DIM,
    chunk_size: int = 50,
    num_steps: int = 10,
    seed: int = 0,
) -> Path:
    """Builds a random-weight SmolVLA checkpoint under ``out_dir`` (``vlm/`` + ``policy/``); returns policy dir."""
    import torch
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    out = Path(out_dir)
    vlm_dir = build_vlm_dir(out / "vlm", arch)
    hw = image_hw or (arch.image_size, arch.image_size)
    inputs, outputs = policy_features(tuple(cameras), hw, state_dim, action_dim)
    torch.manual_seed(seed)
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm_dir.resolve()),
        load_vlm_weights=False,
        device="cpu",
        input_features=inputs,
        output_features=outputs,
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        num_steps=num_steps,
        resize_imgs_with_padding=(arch.image_size, arch.image_size),
        num_vlm_layers=arch.num_vlm_layers,
        push_to_hub=False,
    )
    policy = SmolVLAPolicy(cfg)
    pre, post = make_smolvla_pre_post_processors(cfg, dataset_stats=dataset_stats(state_dim, action_dim))
    policy_dir = out / "policy"
    policy.save_pretrained(policy_dir)
    pre.save_pretrained(policy_dir)
    post.save_pretrained(policy_dir)
    return policy_dir


def build_tiny_smolvla(out_dir: Path | str, **kwargs) -> Path:
    """Tiny random SmolVLA for tests (64x64 images, a few layers, chunk of 8 actions, 2 denoising steps)."""
    kwargs.setdefault("chunk_size", 8)
    kwargs.setdefault("num_steps", 2)
    return build_smolvla(out_dir, TINY_ARCH, **kwargs)


def build_full_smolvla(out_dir: Path | str, **kwargs) -> Path:
    """Full-size SmolVLA architecture (SmolVLM2-500M, 16 of 32 text layers) with random weights."""
    kwargs.setdefault("image_hw", (256, 256))
    return build_smolvla(out_dir, FULL_ARCH, **kwargs)
