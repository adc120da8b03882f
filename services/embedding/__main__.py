"""`python -m services.embedding --backbone-checkpoint DIR [--backbone-vlm-dtype bfloat16] [--serve-policy] ...`"""

import logging

from att_wire.options import parse_config
from services.embedding.server import EmbeddingServiceConfig, serve

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(parse_config(EmbeddingServiceConfig))
