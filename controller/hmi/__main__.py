"""``python -m controller.hmi``: what ``controller run`` starts (:mod:`controller.hmi.server`)."""

import argparse
import os
import sys

# Page traffic is no real-time work: leave a SCHED_FIFO inherited from the daemon
# before anything else (the imports below take a moment of CPU).
try:
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
except (AttributeError, OSError):
    pass

from controller.hmi.server import configure, run

parser = argparse.ArgumentParser(prog="controller hmi serve")
configure(parser)
sys.exit(run(parser.parse_args()))
