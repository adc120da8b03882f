"""`python -m services.gateway --embedding-target H:P --router-target H:P --policy-target H:P [...]`"""

import logging

from att_wire.options import parse_config
from services.gateway.config import GatewayServiceConfig
from services.gateway.server import serve

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(parse_config(GatewayServiceConfig))
