"""Builds the offline random-weight checkpoints (same as `att fixtures`): tiny SmolVLA / pi0, full-size SmolVLA.

HF_HUB_OFFLINE=1 .venv/bin/python scripts/make_tiny_checkpoints.py [tiny_smolvla tiny_pi0 full_smolvla] [--out DIR]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from testing.checkpoints import add_arguments, main  # noqa: E402

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
