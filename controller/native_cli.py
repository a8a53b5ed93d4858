"""``controller native build|status``: the compiled build of the cycle's modules.

See :mod:`drivers.native`. ``build`` compiles with mypyc into ``build/native/`` (about
two minutes on two cores) and prints where; ``status`` prints whether this process would
run the compiled modules, and why not.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from drivers import native


def configure(parser: argparse.ArgumentParser) -> None:
    if parser.prog.endswith(" build"):
        parser.add_argument(
            "--jobs", type=int, default=os.cpu_count() or 1, help="parallel compiler jobs"
        )
    parser.add_argument("--json", action="store_true", help="print the status as JSON")


def run(args: argparse.Namespace) -> int:
    if args.subcommand == "build":
        t0 = time.monotonic()
        try:
            d = native.build(jobs=args.jobs)
        except native.NativeBuildError as err:
            print(f"controller native build: {err}", file=sys.stderr)
            return 1
        print(f"compiled {len(native.MODULES)} modules into {d} in {time.monotonic() - t0:.0f} s")
        reason = native.check(d)
        if reason:
            print(f"controller native build: the build is not usable: {reason}", file=sys.stderr)
            return 1
        return 0
    st = native.status()
    if args.json:
        print(json.dumps(st.as_dict(), indent=2))
    else:
        print(f"compiled modules {'in use' if st.active else 'not in use'}: {st.directory}")
        if st.reason:
            print(f"  {st.reason}")
    return 0
