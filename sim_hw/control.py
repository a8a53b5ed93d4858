"""Fault injection and inspection of a running plant through a line protocol.

One command per line, one JSON reply per line (``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``). In lockstep call :func:`apply_command` (or the
plant's methods) directly; ``python -m sim_hw --control PATH`` serves the same
commands on a Unix stream socket (:class:`ControlServer`), and :func:`send_command`
is the client.

Commands (NODE is a node name of the cell file):

    status
    trip NODE [CODE] [persistent]      drive fault with EMCY CODE 0..0xFFFF (default 0x2310)
    clear NODE                         remove a persistent drive fault cause
    silence NODE on|off                heartbeat, TPDOs, SDO, EMCY of NODE stop / resume
    drop NODE COUNT                    drop NODE's next COUNT synchronous TPDOs
    delay NODE CYCLES                  send NODE's TPDOs CYCLES SYNCs late (0: on time)
    encoder freeze|release|jump COUNTS
    barrier stick on|off|real | barrier chatter HALF_PERIOD_MS
    estop open|close
    guard open|close
    errorframes COUNT
    powercycle NODE
    camera CAM mute|unmute             (with --cameras sim) camera CAM sends nothing
                                       more, not even heartbeats / sends again

Arguments are checked before anything changes: COUNT of drop 0..1e6, CYCLES 0..10000,
errorframes COUNT 0..1000, encoder jump COUNTS within +-(2^32 - 1), HALF_PERIOD_MS
0..60000 (0: off). A bad one is answered with an error naming it; the plant goes on.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from drivers.canopen import objects as o
from sim_hw.devices import Cia402Drive
from sim_hw.plant import SimPlant

MAX_LINE: Final = 4096
MAX_CLIENTS: Final = 8


class CommandError(ValueError):
    """A control command is malformed, names an unknown node or has an argument out of
    range; the message names the argument."""


MAX_EMCY_CODE: Final = 0xFFFF
MAX_TPDO_COUNT: Final = 1_000_000
MAX_DELAY_CYCLES: Final = 10_000
MAX_ERROR_FRAMES: Final = 1_000
MAX_ENCODER_JUMP: Final = (1 << 32) - 1
MAX_CHATTER_HALF_PERIOD_MS: Final = 60_000.0


def _arg(args: list[str], i: int, name: str) -> str:
    if i >= len(args):
        raise CommandError(f"missing argument {name}")
    return args[i]


def _node(plant: SimPlant, name: str) -> str:
    if name not in plant.nodes:
        raise CommandError(f"unknown node {name!r} (known: {', '.join(plant.nodes)})")
    return name


def _choice(word: str, name: str, choices: tuple[str, ...]) -> str:
    if word not in choices:
        raise CommandError(f"{name} {word!r}: expected {'|'.join(choices)}")
    return word


def _on_off(word: str, name: str = "STATE") -> bool:
    return _choice(word, name, ("on", "off")) == "on"


def _int(word: str, name: str, lo: int, hi: int) -> int:
    """An integer argument (decimal, 0x..., 0o..., 0b...) within ``lo``..``hi``."""
    try:
        value = int(word, 0)
    except ValueError:
        raise CommandError(f"{name} {word!r} is not an integer") from None
    if not lo <= value <= hi:
        raise CommandError(f"{name} {word} out of range {lo}..{hi}")
    return value


def _float(word: str, name: str, lo: float, hi: float) -> float:
    try:
        value = float(word)
    except ValueError:
        raise CommandError(f"{name} {word!r} is not a number") from None
    if not lo <= value <= hi:  # NaN fails too
        raise CommandError(f"{name} {word} out of range {lo:g}..{hi:g}")
    return value


def _no_more(args: list[str], n: int) -> None:
    if len(args) > n:
        raise CommandError(f"unexpected argument {args[n]!r}")


Extra = dict[str, Callable[[list[str]], dict[str, Any]]]
"""Commands served beside the plant's (e.g. ``camera`` by sim_hw's camera server): a
handler takes the arguments and returns the reply, raising ``ValueError`` on bad ones."""


def apply_command(plant: SimPlant, line: str, extra: Extra | None = None) -> dict[str, Any]:
    """Execute one command line on ``plant``; returns the JSON-able reply.

    Never raises: a malformed command, an unknown node or an argument out of range (a
    16-bit EMCY code, a count, a time) is answered ``{"ok": false, "error": ...}``
    naming the argument, and nothing is changed.
    """
    words = line.split()
    try:
        if not words:
            raise CommandError("empty command")
        cmd, args = words[0], words[1:]
        if extra is not None and cmd in extra:
            return extra[cmd](args)
        if cmd == "status":
            _no_more(args, 0)
            return {"ok": True, "status": plant.status()}
        if cmd == "trip":
            node = _node(plant, _arg(args, 0, "NODE"))
            code = o.EMCY_OVERCURRENT_OUTPUT
            rest = args[1:]
            if rest and rest[0] != "persistent":
                code = _int(rest[0], "CODE", 0, MAX_EMCY_CODE)
                rest = rest[1:]
            persistent = False
            if rest:
                _choice(rest[0], "FLAG", ("persistent",))
                persistent = True
            _no_more(rest, 1)
            plant.trip_drive_fault(_drive(plant, node), code, persistent=persistent)
        elif cmd == "clear":
            node = _drive(plant, _node(plant, _arg(args, 0, "NODE")))
            _no_more(args, 1)
            plant.clear_drive_fault(node)
        elif cmd == "silence":
            node = _node(plant, _arg(args, 0, "NODE"))
            silent = _on_off(args[1]) if len(args) > 1 else True
            _no_more(args, 2)
            plant.silence_node(node, silent)
        elif cmd == "drop":
            node = _node(plant, _arg(args, 0, "NODE"))
            count = _int(_arg(args, 1, "COUNT"), "COUNT", 0, MAX_TPDO_COUNT)
            _no_more(args, 2)
            plant.drop_tpdos(node, count)
        elif cmd == "delay":
            node = _node(plant, _arg(args, 0, "NODE"))
            cycles = _int(_arg(args, 1, "CYCLES"), "CYCLES", 0, MAX_DELAY_CYCLES)
            _no_more(args, 2)
            plant.delay_tpdos(node, cycles)
        elif cmd == "encoder":
            what = _choice(_arg(args, 0, "ACTION"), "encoder", ("freeze", "release", "jump"))
            if what == "jump":
                counts = _int(
                    _arg(args, 1, "COUNTS"), "COUNTS", -MAX_ENCODER_JUMP, MAX_ENCODER_JUMP
                )
                _no_more(args, 2)
                plant.jump_encoder(counts)
            else:
                _no_more(args, 1)
                plant.freeze_encoder(what == "freeze")
        elif cmd == "barrier":
            what = _choice(_arg(args, 0, "ACTION"), "barrier", ("stick", "chatter"))
            if what == "stick":
                state = _choice(_arg(args, 1, "STATE"), "STATE", ("on", "off", "real"))
                plant.stick_light_barrier(None if state == "real" else state == "on")
            else:
                half = _float(
                    _arg(args, 1, "HALF_PERIOD_MS"),
                    "HALF_PERIOD_MS",
                    0.0,
                    MAX_CHATTER_HALF_PERIOD_MS,
                )
                plant.chatter_light_barrier(half)
            _no_more(args, 2)
        elif cmd in ("estop", "guard"):
            opened = _choice(_arg(args, 0, "STATE"), "STATE", ("open", "close")) == "open"
            _no_more(args, 1)
            if cmd == "estop":
                plant.open_estop(opened)
            else:
                plant.open_guard(opened)
        elif cmd == "errorframes":
            count = _int(_arg(args, 0, "COUNT"), "COUNT", 0, MAX_ERROR_FRAMES)
            _no_more(args, 1)
            plant.send_error_frames(count)
        elif cmd == "powercycle":
            node = _node(plant, _arg(args, 0, "NODE"))
            _no_more(args, 1)
            plant.power_cycle_node(node)
        else:
            raise CommandError(f"unknown command {cmd!r}")
    except (CommandError, ValueError) as exc:
        return {"ok": False, "error": f"{line.strip()!r}: {exc}"}
    except Exception as exc:
        # Whatever a command runs into, the plant must go on: answer it, never die.
        return {"ok": False, "error": f"{line.strip()!r}: {type(exc).__name__}: {exc}"}
    return {"ok": True}


def _drive(plant: SimPlant, node: str) -> str:
    if not isinstance(plant.nodes[node], Cia402Drive):
        raise CommandError(f"NODE {node!r} is not a drive")
    return node


class ControlServer:
    """Non-blocking Unix stream socket serving :func:`apply_command` (poll it)."""

    def __init__(self, path: str | Path, plant: SimPlant) -> None:
        self.path = Path(path)
        self.plant = plant
        self.extra: Extra = {}
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(str(self.path))
        self._sock.listen(MAX_CLIENTS)
        self._sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._sock, selectors.EVENT_READ)
        self._buffers: dict[socket.socket, bytes] = {}

    def poll(self) -> None:
        """Accept clients and answer complete lines (never blocks)."""
        for key, _ in self._sel.select(timeout=0):
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            if sock is self._sock:
                with contextlib.suppress(BlockingIOError):
                    conn, _ = self._sock.accept()
                    conn.setblocking(False)
                    self._sel.register(conn, selectors.EVENT_READ)
                    self._buffers[conn] = b""
                continue
            try:
                data = sock.recv(MAX_LINE)
            except (BlockingIOError, ConnectionError):
                data = b""
            if not data:
                self._drop(sock)
                continue
            buf = self._buffers[sock] + data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                # never raises
                reply = apply_command(self.plant, line.decode(errors="replace"), self.extra)
                with contextlib.suppress(OSError):
                    sock.sendall(json.dumps(reply).encode() + b"\n")
            self._buffers[sock] = buf[-MAX_LINE:]

    def _drop(self, sock: socket.socket) -> None:
        self._sel.unregister(sock)
        self._buffers.pop(sock, None)
        sock.close()

    def close(self) -> None:
        for sock in list(self._buffers):
            self._drop(sock)
        self._sel.close()
        self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)


def send_command(path: str | Path, line: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Client: send one command to a running ``python -m sim_hw --control PATH``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        s.sendall(line.strip().encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(MAX_LINE)
            if not chunk:
                break
            buf += chunk
    reply: dict[str, Any] = json.loads(buf.decode())
    return reply
