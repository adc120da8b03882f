"""Test-session settings shared by every test module."""

import os
from pathlib import Path

# Offline always: no test may reach a model hub. MuJoCo renders on the CPU through EGL (Mesa llvmpipe).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# One cache for every test and every process it starts (tiny checkpoints, bundles), wherever pytest runs from.
os.environ.setdefault("ATT_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".cache"))


def pytest_collection_modifyitems(config, items):
    """`gpu`-marked tests run only where torch sees a CUDA GPU (bench/gpu_check.sh runs them there)."""
    gpu_items = [item for item in items if item.get_closest_marker("gpu") is not None]
    if not gpu_items:
        return
    import pytest
    import torch

    if torch.cuda.is_available():
        return
    reason = (
        f"needs CUDA: torch {torch.__version__} sees no GPU on this machine (bench/gpu_check.sh runs these)"
    )
    for item in gpu_items:
        item.add_marker(pytest.mark.skip(reason=reason))
