"""`python -m tools.expert --root DIR ...`: record expert demonstrations."""

import logging
import sys

from tools.expert.record import cli

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(cli())
