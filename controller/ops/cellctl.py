"""``cellctl``: talk to the running cell controller over its control socket.

Usage::

    cellctl [--socket PATH] [--timeout S] status [--json]
    cellctl start | stop | reset [--json]
    cellctl recipe load NAME [--json]
    cellctl speed MM_S [--json]
    cellctl bundles on|off [--json]
    cellctl alarms [--json]
    cellctl ack ID|CODE|all [--json]
    cellctl lot|shift|operator VALUE [--json]     ("" clears it)
    cellctl set lot=VALUE [shift=VALUE] [operator=VALUE] [--json]

The socket defaults to ``$CELL_CONTROLLER_SOCKET`` or
``/run/cell-controller/control.sock``. Exit codes: 0 ok, 1 the controller refused
(the error is printed on stderr), 2 usage error, 3 no controller answered, 4 the
controller refused the connection: it serves as many clients as it takes ("refused:
too many clients"; try again when one has finished).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, TextIO

from controller.ops.alarms import describe
from controller.ops.control import CONTEXT_KEYS, TOO_MANY_CLIENTS, ControlClientError, request

DEFAULT_SOCKET = "/run/cell-controller/control.sock"
SOCKET_ENV = "CELL_CONTROLLER_SOCKET"

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_NO_DAEMON = 3
EXIT_TOO_MANY_CLIENTS = 4


DEFAULT_TIMEOUT_S = 5.0
RECIPE_TIMEOUT_S = 40.0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cellctl``."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--json", action="store_true", default=argparse.SUPPRESS, help="print the raw reply"
    )
    parser = argparse.ArgumentParser(
        prog="cellctl", description="Control the cell controller daemon.", parents=[common]
    )
    parser.add_argument(
        "--socket",
        default=os.environ.get(SOCKET_ENV, DEFAULT_SOCKET),
        help=f"control socket (default: ${SOCKET_ENV} or {DEFAULT_SOCKET})",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="seconds to wait for a reply (default 5; 40 for recipe load, which the daemon"
        " parses and validates first)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sub.add_parser("status", parents=[common], help="state, objects, faults, cycle statistics")
    sub.add_parser("start", parents=[common], help="start production")
    sub.add_parser("stop", parents=[common], help="controlled stop")
    sub.add_parser("reset", parents=[common], help="Stopped -> Idle (drives' faults reset)")
    sub.add_parser("clear", parents=[common], help="Aborted -> Stopped once the cause is gone")
    sub.add_parser("hold", parents=[common], help="hold production: belt stopped, tool parked")
    sub.add_parser("unhold", parents=[common], help="resume from Held")
    sub.add_parser("abort", parents=[common], help="abort: stop at once, every actuator safe")
    mode = sub.add_parser("mode", parents=[common], help="unit mode (while Stopped or Idle)")
    mode.add_argument("unit_mode", choices=("production", "maintenance", "manual"))
    jog = sub.add_parser("jog", parents=[common], help="maintenance: move one axis (axis mm)")
    jog.add_argument("axis", choices=("x", "y", "z"))
    jog.add_argument("mm", type=float)
    sub.add_parser("home", parents=[common], help="maintenance: to the park position, slowly")
    speed = sub.add_parser(
        "speed", parents=[common], help="production's belt speed setpoint (mm/s), ramped"
    )
    speed.add_argument("mm_s", type=float)
    recipe = sub.add_parser("recipe", help="recipe commands")
    recipe_sub = recipe.add_subparsers(dest="recipe_command", metavar="SUBCOMMAND", required=True)
    load = recipe_sub.add_parser(
        "load", parents=[common], help="validate and switch at the next object boundary"
    )
    load.add_argument("name", help="recipe name (config/recipes/NAME.yaml)")
    bundles = sub.add_parser("bundles", parents=[common], help="save capture bundles on/off")
    bundles.add_argument("switch", choices=("on", "off"))
    sub.add_parser(
        "alarms", parents=[common], help="the alarms not normal: active or unacknowledged"
    )
    ack = sub.add_parser("ack", parents=[common], help="acknowledge an alarm (or all)")
    ack.add_argument("alarm", help="the alarm's number or code (cellctl alarms), or all")
    for key, what in (
        ("lot", "the lot (batch)"),
        ("shift", "the shift"),
        ("operator", "the operator"),
    ):
        p = sub.add_parser(key, parents=[common], help=f"set {what} of the objects from now on")
        p.add_argument("value", help='the value ("" clears it; at most 64 printable characters)')
    setp = sub.add_parser(
        "set", parents=[common], help="set lot, shift and/or operator: KEY=VALUE ..."
    )
    setp.add_argument("pairs", nargs="+", metavar="KEY=VALUE", help="lot=, shift=, operator=")
    return parser


def payload_of(args: argparse.Namespace) -> dict[str, Any]:
    """The request for the parsed command line."""
    if args.command == "recipe":
        return {"cmd": "recipe_load", "name": args.name}
    if args.command == "bundles":
        return {"cmd": "bundles", "on": args.switch == "on"}
    if args.command == "mode":
        return {"cmd": "mode", "mode": args.unit_mode}
    if args.command == "jog":
        return {"cmd": "jog", "axis": args.axis, "mm": args.mm}
    if args.command == "ack":
        return {"cmd": "ack", "alarm": args.alarm}
    if args.command == "speed":
        return {"cmd": "speed", "mm_s": args.mm_s}
    if args.command in CONTEXT_KEYS:
        return {"cmd": "set", args.command: args.value}
    if args.command == "set":
        out: dict[str, Any] = {"cmd": "set"}
        for pair in args.pairs:
            key, eq, value = pair.partition("=")
            if not eq or key not in CONTEXT_KEYS:
                raise UsageError(
                    f"set: {pair!r}: must be KEY=VALUE, KEY one of lot, shift, operator"
                )
            if key in out:
                raise UsageError(f"set: {key} given twice")
            out[key] = value
        return out
    return {"cmd": args.command}


class UsageError(ValueError):
    """A command line argparse accepts but the command does not."""


def format_alarms(reply: Mapping[str, Any]) -> str:
    """``cellctl alarms``: one line per alarm, most urgent first."""
    shown = reply.get("alarms") or reply.get("acknowledged") or []
    if not shown:
        return "no alarms"
    return "\n".join(describe(a) for a in shown if isinstance(a, Mapping))


def _flatten(value: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    if isinstance(value, Mapping):
        if not value and prefix:
            yield prefix, "-"
        for k, v in value.items():
            yield from _flatten(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(value, (list, tuple)):
        yield prefix, ", ".join(str(v) for v in value) if value else "-"
    elif isinstance(value, bool):
        yield prefix, "yes" if value else "no"
    elif value is None:
        yield prefix, "-"
    elif isinstance(value, float):
        yield prefix, f"{value:.6g}"
    else:
        yield prefix, str(value)


def format_reply(reply: Mapping[str, Any]) -> str:
    """A readable rendering of an ``ok`` reply: ``key: value`` lines, nested keys
    dotted; ``ok`` alone when there is nothing else to say."""
    body = {k: v for k, v in reply.items() if k not in ("ok", "id")}
    if not body:
        return "ok"
    alarms = body.get("alarms")
    if isinstance(alarms, Mapping) and isinstance(alarms.get("shown"), list):
        shown = [describe(a) for a in alarms["shown"] if isinstance(a, Mapping)]
        body["alarms"] = {**alarms, "shown": "; ".join(shown) or "-"}
    pairs = list(_flatten(body))
    width = max(len(k) for k, _ in pairs)
    return "\n".join(f"{k + ':':<{width + 1}} {v}" for k, v in pairs)


def main(
    argv: Sequence[str] | None = None, out: TextIO | None = None, err: TextIO | None = None
) -> int:
    """Run ``cellctl``; returns the exit code (see the module doc)."""
    stdout = out if out is not None else sys.stdout
    stderr = err if err is not None else sys.stderr
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    as_json = getattr(args, "json", False)
    try:
        payload = payload_of(args)
    except UsageError as exc:
        print(f"cellctl: {exc}", file=stderr)
        return EXIT_USAGE
    try:
        timeout = args.timeout
        if timeout is None:
            timeout = RECIPE_TIMEOUT_S if args.command == "recipe" else DEFAULT_TIMEOUT_S
        reply = request(args.socket, payload, timeout_s=timeout)
    except ControlClientError as exc:
        print(f"cellctl: {exc}", file=stderr)
        return EXIT_NO_DAEMON
    if reply.get("ok") is False and reply.get("error") == TOO_MANY_CLIENTS and len(reply) == 2:
        # The daemon is there but serves as many clients as it takes: not "no daemon".
        if as_json:
            print(json.dumps(reply, indent=2, sort_keys=True), file=stdout)
        print(
            f"cellctl: refused: too many clients on {args.socket} (the controller is"
            " running; try again when another client has finished)",
            file=stderr,
        )
        return EXIT_TOO_MANY_CLIENTS
    if as_json:
        print(json.dumps(reply, indent=2, sort_keys=True), file=stdout)
    ok = reply.get("ok") is True
    if not ok:
        if not as_json:
            print(f"cellctl: {args.command}: {reply.get('error', 'refused')}", file=stderr)
        return EXIT_REFUSED
    if not as_json:
        alarmish = args.command in ("alarms", "ack")
        print(format_alarms(reply) if alarmish else format_reply(reply), file=stdout)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
