"""`python -m services.router --bundle PATH --scoring-target H:P --embedding-target H:P [--server-port N] ...`"""

import logging

from att_wire.options import parse_config
from services.router.server import RouterServiceConfig, serve

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(parse_config(RouterServiceConfig))
