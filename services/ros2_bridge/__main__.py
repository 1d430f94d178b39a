import sys

from .service import cli

sys.exit(cli())
