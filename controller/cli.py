"""The ``controller`` command line: one entry point, subcommands imported lazily.

Each subcommand lives in a module that exposes ``configure(parser)`` (adds its
arguments) and ``run(args) -> int`` (does the work, returns the exit code). The
table below maps the command words to those modules, so that ``controller bench
cycle`` does not import OpenCV and ``controller vision`` does not import python-can.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

Command = tuple[tuple[str, ...], str, str]

# (command words, module, one-line help): the product's own commands. The commands
# that wire the controller to the simulated plant (simulate, the benches, training)
# are added by :mod:`harness.cli`, which is what the ``controller`` script runs.
COMMANDS: tuple[Command, ...] = (
    (("run",), "controller.ops.daemon", "run the cell controller daemon (real time)"),
    (("recipe", "check"), "controller.configuration.check", "validate a recipe against a cell"),
    (
        ("rt", "report"),
        "controller.runtime.rtsetup",
        "report which real-time settings can be applied",
    ),
    (
        ("vision", "calibrate"),
        "controller.vision.calibrate_cli",
        "stereo calibration from chessboards",
    ),
    (("vision", "inspect"), "controller.vision.inspect_cli", "run the pipeline on a saved bundle"),
    (
        ("hmi", "passwd"),
        "controller.hmi.passwd_cli",
        "add a user of the web HMI, or change a password",
    ),
    (("hmi", "serve"), "controller.hmi.server", "serve the web HMI (controller run starts it)"),
    (
        ("plant",),
        "controller.ops.plant",
        "subscribe to the cells' MQTT messages into a plant database; the line report",
    ),
)


def _build_parser(
    argv: Sequence[str], commands: Sequence[Command]
) -> tuple[argparse.ArgumentParser, str | None]:
    parser = argparse.ArgumentParser(prog="controller", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction[argparse.ArgumentParser]] = {}
    chosen: str | None = None
    words = [w for w in argv if not w.startswith("-")]
    for names, module, help_text in commands:
        if len(names) == 1:
            p = sub.add_parser(names[0], help=help_text)
        else:
            if names[0] not in groups:
                gp = sub.add_parser(names[0], help=f"{names[0]} commands")
                groups[names[0]] = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            p = groups[names[0]].add_parser(names[1], help=help_text)
        p.set_defaults(_module=module)
        if tuple(words[: len(names)]) == names:
            chosen = module
            mod = importlib.import_module(module)
            mod.configure(p)
    return parser, chosen


def main(argv: Sequence[str] | None = None, commands: Sequence[Command] = COMMANDS) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``), run the chosen command, return its code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser, chosen = _build_parser(args_list, commands)
    args = parser.parse_args(args_list)
    if chosen is None:
        parser.print_help()
        return 2
    mod = importlib.import_module(chosen)
    code: int = mod.run(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
