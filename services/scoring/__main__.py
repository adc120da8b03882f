"""`python -m services.scoring --bundle PATH [--server-port N] ...`"""

import logging

from att_wire.options import parse_config
from services.scoring.server import ScoringServiceConfig, serve

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(parse_config(ScoringServiceConfig))
