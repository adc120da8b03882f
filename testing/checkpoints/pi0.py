"""An offline random-weight pi0 (PaliGemma backbone) smaller than any of lerobot's variants.

The checkpoint is ``tokenizer/`` (a BPE tokenizer standing in for the hub PaliGemma one) and ``policy/`` (lerobot
``save_pretrained`` of the policy and its processors, plus ``TINY_ARCH_FILE`` with the sizes, which
``backbone.pi0.pi0_build_context`` swaps in again when the checkpoint is loaded).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from testing.checkpoints.common import (
    CORPUS,
    LIBERO_ACTION_DIM,
    LIBERO_CAMERAS,
    LIBERO_STATE_DIM,
    dataset_stats,
    policy_features,
)

# The hub tokenizer lerobot's pi0 processor names; the fixture points it at its own.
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


def _build_paligemma_tokenizer(out_dir: Path) -> Path:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<eos>", "<bos>", "<unk>", "<image>"]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=specials, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    tok.train_from_iterator(CORPUS, trainer=trainer)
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


def build_tiny_pi0(out_dir: Path | str, *, seed: int = 0, image_size: int = 64, chunk_size: int = 8) -> Path:
    """Tiny random pi0 (``tokenizer/`` + ``policy/``) built offline through lerobot's own classes."""
    import torch
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

    from backbone.pi0 import TINY_ARCH_FILE, tiny_pi0_architecture

    out = Path(out_dir)
    tok_dir = _build_paligemma_tokenizer(out / "tokenizer")
    inputs, outputs = policy_features(
        LIBERO_CAMERAS, (image_size, image_size), LIBERO_STATE_DIM, LIBERO_ACTION_DIM
    )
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
            cfg, dataset_stats=dataset_stats(LIBERO_STATE_DIM, LIBERO_ACTION_DIM)
        )
    policy_dir = out / "policy"
    policy.save_pretrained(policy_dir)
    pre.save_pretrained(policy_dir)
    post.save_pretrained(policy_dir)
    pre_json = policy_dir / "policy_preprocessor.json"
    pre_json.write_text(pre_json.read_text().replace(PALIGEMMA_TOKENIZER, str(tok_dir.resolve())))
    (policy_dir / TINY_ARCH_FILE).write_text(json.dumps({"arch": TINY_PI0, "tokenizer": "../tokenizer"}))
    return policy_dir
