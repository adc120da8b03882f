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
