"""``python -m controller.hmi``: what ``controller run`` starts (:mod:`controller.hmi.server`)."""

import argparse
import sys

from controller.hmi.server import configure, run

parser = argparse.ArgumentParser(prog="controller hmi serve")
configure(parser)
sys.exit(run(parser.parse_args()))
