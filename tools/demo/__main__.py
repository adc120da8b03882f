import sys

from tools.demo.cli import cli

sys.exit(cli())
