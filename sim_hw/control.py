"""Fault injection and inspection of a running plant through a line protocol.

One command per line, one JSON reply per line (``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``). In lockstep call :func:`apply_command` (or the
plant's methods) directly; ``python -m sim_hw --control PATH`` serves the same
commands on a Unix stream socket (:class:`ControlServer`), and :func:`send_command`
is the client.

Commands (NODE is a node name of the cell file):

    status
    trip NODE [CODE] [persistent]      drive fault with EMCY CODE (default 0x2310)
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
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import socket
from pathlib import Path
from typing import Any, Final

from sim_hw.plant import SimPlant

MAX_LINE: Final = 4096
MAX_CLIENTS: Final = 8


class CommandError(ValueError):
    """A control command is malformed or names an unknown node."""


def _node(plant: SimPlant, name: str) -> str:
    if name not in plant.nodes:
        raise CommandError(f"unknown node {name!r} (known: {', '.join(plant.nodes)})")
    return name


def _on_off(word: str) -> bool:
    if word not in ("on", "off"):
        raise CommandError(f"expected on|off, got {word!r}")
    return word == "on"


def apply_command(plant: SimPlant, line: str) -> dict[str, Any]:
    """Execute one command line on ``plant``; returns the JSON-able reply."""
    words = line.split()
    try:
        if not words:
            raise CommandError("empty command")
        cmd, args = words[0], words[1:]
        if cmd == "status":
            return {"ok": True, "status": plant.status()}
        if cmd == "trip":
            code = int(args[1], 0) if len(args) > 1 else 0x2310
            plant.trip_drive_fault(_node(plant, args[0]), code, persistent="persistent" in args)
        elif cmd == "clear":
            plant.clear_drive_fault(_node(plant, args[0]))
        elif cmd == "silence":
            plant.silence_node(_node(plant, args[0]), _on_off(args[1]) if len(args) > 1 else True)
        elif cmd == "drop":
            plant.drop_tpdos(_node(plant, args[0]), int(args[1]))
        elif cmd == "delay":
            plant.delay_tpdos(_node(plant, args[0]), int(args[1]))
        elif cmd == "encoder":
            if args[0] == "freeze":
                plant.freeze_encoder(True)
            elif args[0] == "release":
                plant.freeze_encoder(False)
            elif args[0] == "jump":
                plant.jump_encoder(int(args[1]))
            else:
                raise CommandError(f"encoder {args[0]!r}: expected freeze|release|jump")
        elif cmd == "barrier":
            if args[0] == "stick":
                plant.stick_light_barrier(None if args[1] == "real" else _on_off(args[1]))
            elif args[0] == "chatter":
                plant.chatter_light_barrier(float(args[1]))
            else:
                raise CommandError(f"barrier {args[0]!r}: expected stick|chatter")
        elif cmd == "estop":
            plant.open_estop(args[0] == "open")
        elif cmd == "guard":
            plant.open_guard(args[0] == "open")
        elif cmd == "errorframes":
            plant.send_error_frames(int(args[0]))
        elif cmd == "powercycle":
            plant.power_cycle_node(_node(plant, args[0]))
        else:
            raise CommandError(f"unknown command {cmd!r}")
    except (CommandError, IndexError, ValueError) as exc:
        return {"ok": False, "error": f"{line.strip()!r}: {exc}"}
    return {"ok": True}


class ControlServer:
    """Non-blocking Unix stream socket serving :func:`apply_command` (poll it)."""

    def __init__(self, path: str | Path, plant: SimPlant) -> None:
        self.path = Path(path)
        self.plant = plant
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
                reply = apply_command(self.plant, line.decode(errors="replace"))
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
