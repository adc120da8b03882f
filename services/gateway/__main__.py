"""`python -m services.gateway --embedding-target H:P --router-target H:P --policy-target H:P [...]`"""

import logging

from services.common.config import parse_config
from services.gateway.server import GatewayServiceConfig, serve

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(parse_config(GatewayServiceConfig))
