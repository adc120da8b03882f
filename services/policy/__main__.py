"""`python -m services.policy --backbone-checkpoint DIR [--chunk-length N] [--backend retrieval ...]`"""

import logging

from att_wire.options import parse_config
from services.policy.server import PolicyServiceConfig, serve

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(parse_config(PolicyServiceConfig))
