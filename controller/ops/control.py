"""The control socket: line-delimited JSON over a Unix socket, served by one thread.

Protocol. A client connects to the socket (mode 0660, group configurable; there is
no TCP port) and sends one JSON object per line; each gets one JSON reply line::

    {"cmd": "status"}                         -> {"ok": true, "state": "running", ...}
    {"cmd": "start"} / {"cmd": "stop"} / {"cmd": "reset"}
    {"cmd": "recipe_load", "name": "apple"}
    {"cmd": "speed", "mm_s": 300}             (production's belt speed setpoint)
    {"cmd": "bundles", "on": true}
    {"cmd": "alarms"}                         -> {"ok": true, "alarms": [...], ...}
    {"cmd": "ack", "alarm": "1002"}           (a number, a code, or "all")
    {"cmd": "last_inspection"}                -> the last inspected object's LED images
                                                 (JPEG, base64) with its detections drawn
    {"cmd": "set", "lot": "L42", "shift": "B", "operator": "alice"}   (any of the three)
    anything wrong                            -> {"ok": false, "error": "..."}

A request may carry an ``"id"`` (string or integer) that the reply echoes, and a
``"user"`` (who gives the command; the daemon records it with the command). A
request line longer than ``max_request_bytes`` (4 KiB) gets an error reply and the
connection is closed; so does a line not finished ``request_deadline_s`` (2 s) after
its first byte (an absolute deadline: trickling bytes does not extend it), a client
that sends no request for ``idle_timeout_s`` (blank lines do not count), one that
does not read its replies, and any connection beyond ``max_clients`` (the reply is
:data:`TOO_MANY_CLIENTS`). Malformed JSON (including a key given twice: ``{"cmd":
"status", "cmd": "stop"}`` is refused, not read as the last one), unknown commands
or fields get an error reply and the connection stays open.

Threads. :class:`ControlServer` runs a selector loop in its own thread and calls the
``handler`` there with a parsed :class:`Command`; the handler returns the reply
mapping. The cell's cyclic task never sees a socket: :class:`CellHandler` answers
``status`` from the :class:`~controller.ops.snapshot.SnapshotBox` the cell publishes,
and queues every other command in a :class:`CommandQueue` that the cell polls
(:meth:`CommandQueue.poll`, non-blocking) and answers through
:meth:`PendingCommand.reply`. A command the cell did not take within the timeout is
withdrawn and reported as not executed.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import grp
import json
import logging
import math
import os
import queue
import re
import selectors
import socket
import stat
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.ops.records import context_problem
from controller.ops.snapshot import SnapshotBox

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 4096
REQUEST_DEADLINE_S = 2.0
"""Seconds from the first byte of a request line to its newline before the client is closed."""
TOO_MANY_CLIENTS = "too many connections"
"""The ``error`` of the reply to a connection beyond ``max_clients`` (then closed)."""
SOCKET_MODE = 0o660
DIRECTORY_MODE = 0o750
RECIPE_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


UNIT_MODES = ("production", "maintenance", "manual")


class CommandName(enum.StrEnum):
    STATUS = "status"
    START = "start"
    STOP = "stop"
    RESET = "reset"
    CLEAR = "clear"
    HOLD = "hold"
    UNHOLD = "unhold"
    ABORT = "abort"
    MODE = "mode"
    JOG = "jog"
    HOME = "home"
    SPEED = "speed"
    RECIPE_LOAD = "recipe_load"
    BUNDLES = "bundles"
    ALARMS = "alarms"
    ACK = "ack"
    LAST_INSPECTION = "last_inspection"
    SET = "set"


CONTEXT_KEYS = ("lot", "shift", "operator")
"""The quality context ``set`` takes (any of them, at least one)."""
# The fields each command takes besides "cmd" and "id": name -> JSON type.
_FIELDS: dict[CommandName, dict[str, type]] = {
    CommandName.STATUS: {},
    CommandName.START: {},
    CommandName.STOP: {},
    CommandName.RESET: {},
    CommandName.CLEAR: {},
    CommandName.HOLD: {},
    CommandName.UNHOLD: {},
    CommandName.ABORT: {},
    CommandName.MODE: {"mode": str},
    CommandName.JOG: {"axis": str, "mm": float},
    CommandName.HOME: {},
    CommandName.SPEED: {"mm_s": float},
    CommandName.RECIPE_LOAD: {"name": str},
    CommandName.BUNDLES: {"on": bool},
    CommandName.ALARMS: {},
    CommandName.ACK: {"alarm": str},
    CommandName.LAST_INSPECTION: {},
    CommandName.SET: {},  # optional fields: CONTEXT_KEYS
}
ALARM_NAME_RE = re.compile(r"^[a-z0-9_]{1,32}$")


@dataclass(frozen=True)
class Command:
    """One parsed, validated request.

    Attributes:
        name: the command.
        recipe: recipe name for ``recipe_load`` (letters, digits, ``_ . -``; no path).
        on: the switch for ``bundles``.
        mode: the unit mode for ``mode`` (``production``, ``maintenance``, ``manual``).
        axis, mm: the axis and its target (axis coordinates, mm) for ``jog``.
        mm_s: production's belt speed setpoint (mm/s) for ``speed``.
        alarm: the alarm's number or code for ``ack``, or ``all``.
        request_id: the client's ``id``, echoed in the reply.
        user: who gives the command (the optional ``"user"`` of any request, e.g. the
            HMI's logged-in user), recorded with it.
        view: ``status`` with ``"view": true``: the reply holds the belt view the web
            HMI draws (objects, classes, state timeline) too.
        context: ``set``: the (key, value) pairs of the quality context to set (lot,
            shift, operator; an empty value clears one).
    """

    name: CommandName
    recipe: str | None = None
    on: bool | None = None
    request_id: str | int | None = None
    mode: str | None = None
    axis: str | None = None
    mm: float | None = None
    alarm: str | None = None
    user: str | None = None
    view: bool = False
    mm_s: float | None = None
    context: tuple[tuple[str, str], ...] = ()


USER_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.@-]{0,31}$")


class RequestError(ValueError):
    """A request is malformed; the message is the reply's ``error``."""

    def __init__(self, text: str, request_id: str | int | None = None) -> None:
        super().__init__(text)
        self.request_id = request_id


class ControlServerError(RuntimeError):
    """The socket cannot be created (path, group, permissions, another daemon)."""


class _DuplicateKeyError(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKeyError(key)
        out[key] = value
    return out


def parse_request(line: bytes) -> Command:
    """Parse one request line (without its newline); raise :class:`RequestError`.

    A key given twice in one object is an error (``json`` would keep the last one).
    """
    try:
        data = json.loads(line.decode("utf-8"), object_pairs_hook=_no_duplicates)
    except UnicodeDecodeError:
        raise RequestError("malformed request: not UTF-8") from None
    except _DuplicateKeyError as exc:
        raise RequestError(
            f"malformed request: key {str(exc)[:40]!r} given twice (each key once)"
        ) from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise RequestError(f"malformed request: not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise RequestError("malformed request: must be a JSON object")
    rid = data.get("id")
    if rid is not None and (isinstance(rid, bool) or not isinstance(rid, (str, int))):
        raise RequestError("id must be a string or an integer")
    cmd = data.get("cmd")
    known = ", ".join(c.value for c in CommandName)
    if not isinstance(cmd, str):
        raise RequestError(f"missing cmd (one of {known})", rid)
    try:
        name = CommandName(cmd)
    except ValueError:
        raise RequestError(f"unknown command {cmd[:40]!r} (one of {known})", rid) from None
    fields = _FIELDS[name]
    for key in data:
        if key in ("cmd", "id", "user") or key in fields:
            continue
        if name is CommandName.SET and key in CONTEXT_KEYS:
            continue
        if not (key == "view" and name is CommandName.STATUS):
            raise RequestError(f"unknown field {str(key)[:40]!r} for {name.value}", rid)
    view = data.get("view", False)
    if not isinstance(view, bool):
        raise RequestError("status needs 'view' (bool)", rid)
    user = data.get("user")
    if user is not None and (not isinstance(user, str) or not USER_RE.match(user)):
        raise RequestError("user must be 1-32 letters, digits, '_', '.', '@' or '-'", rid)
    for key, tp in fields.items():
        value = data.get(key)
        kinds: tuple[type, ...] = (int, float) if tp is float else (tp,)
        if not isinstance(value, kinds) or (tp is not bool and isinstance(value, bool)):
            raise RequestError(f"{name.value} needs {key!r} ({tp.__name__})", rid)
        if isinstance(value, float) and not math.isfinite(value):
            raise RequestError(f"{name.value} needs a finite {key!r}", rid)
    if name is CommandName.RECIPE_LOAD:
        recipe = data["name"]
        if not RECIPE_NAME_RE.match(recipe) or ".." in recipe:
            raise RequestError(
                "recipe name must be 1-64 letters, digits, '_', '.' or '-' (no path)", rid
            )
        return Command(name, recipe=recipe, request_id=rid, user=user)
    if name is CommandName.BUNDLES:
        return Command(name, on=bool(data["on"]), request_id=rid, user=user)
    if name is CommandName.ACK:
        alarm = str(data["alarm"]).lower()
        if not ALARM_NAME_RE.match(alarm):
            raise RequestError("ack needs an alarm number, code or 'all'", rid)
        return Command(name, alarm=alarm, request_id=rid, user=user)
    if name is CommandName.SET:
        pairs: list[tuple[str, str]] = []
        for key in CONTEXT_KEYS:
            if key not in data:
                continue
            value = data[key]
            if not isinstance(value, str):
                raise RequestError(f"set needs {key!r} as a string", rid)
            problem = context_problem(value)
            if problem is not None:
                raise RequestError(f"set {key}: {problem}", rid)
            pairs.append((key, value))
        if not pairs:
            raise RequestError(f"set needs at least one of {', '.join(CONTEXT_KEYS)}", rid)
        return Command(name, request_id=rid, user=user, context=tuple(pairs))
    if name is CommandName.MODE:
        mode = str(data["mode"]).lower()
        if mode not in UNIT_MODES:
            raise RequestError(
                f"unknown unit mode {mode[:20]!r} (one of {', '.join(UNIT_MODES)})", rid
            )
        return Command(name, mode=mode, request_id=rid, user=user)
    if name is CommandName.JOG:
        axis = str(data["axis"])
        if axis not in ("x", "y", "z"):
            raise RequestError(f"unknown axis {axis[:10]!r} (one of x, y, z)", rid)
        return Command(name, axis=axis, mm=float(data["mm"]), request_id=rid, user=user)
    if name is CommandName.SPEED:
        return Command(name, mm_s=float(data["mm_s"]), request_id=rid, user=user)
    return Command(name, request_id=rid, user=user, view=view)


def encode_reply(reply: Mapping[str, Any]) -> bytes:
    """One reply line: JSON (non-finite floats become null), UTF-8, newline-ended."""
    return (json.dumps(_jsonable(reply), separators=(",", ":"), default=str) + "\n").encode()


def _jsonable(value: Any, depth: int = 0) -> Any:
    if depth > 32:
        return str(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, depth + 1) for v in value]
    return value


Handler = Callable[[Command], Mapping[str, Any]]


def error_reply(text: str, request_id: str | int | None = None) -> dict[str, Any]:
    reply: dict[str, Any] = {"ok": False, "error": text}
    if request_id is not None:
        reply["id"] = request_id
    return reply


# -- between the server thread and the cyclic task ------------------------------------


class PendingCommand:
    """A command on its way to the cell and, later, the cell's answer."""

    def __init__(self, command: Command) -> None:
        self.command = command
        self._lock = threading.Lock()
        self._claimed = False
        self._cancelled = False
        self._done = threading.Event()
        self._reply: Mapping[str, Any] = {}

    def claim(self) -> bool:
        """The cell takes the command; ``False`` when the server withdrew it."""
        with self._lock:
            if self._cancelled:
                return False
            self._claimed = True
            return True

    def cancel(self) -> bool:
        """The server withdraws the command; ``False`` when the cell already took it."""
        with self._lock:
            if self._claimed:
                return False
            self._cancelled = True
            return True

    def reply(self, result: Mapping[str, Any]) -> None:
        """The cell's answer (must contain ``"ok"``); never blocks."""
        self._reply = result
        self._done.set()

    def wait(self, timeout_s: float) -> Mapping[str, Any] | None:
        """The answer, or ``None`` after ``timeout_s`` seconds."""
        return self._reply if self._done.wait(timeout_s) else None


class CommandQueue:
    """Commands for the cell: the server submits, the cyclic task polls."""

    def __init__(self, maxsize: int = 16) -> None:
        self._queue: queue.Queue[PendingCommand] = queue.Queue(maxsize=maxsize)

    def submit(self, command: Command) -> PendingCommand | None:
        """Queue ``command``; ``None`` when the queue is full."""
        pending = PendingCommand(command)
        try:
            self._queue.put_nowait(pending)
        except queue.Full:
            return None
        return pending

    def poll(self) -> PendingCommand | None:
        """The next command for the cell (already claimed), or ``None``; never blocks."""
        while True:
            try:
                pending = self._queue.get_nowait()
            except queue.Empty:
                return None
            if pending.claim():
                return pending

    def depth(self) -> int:
        return self._queue.qsize()


RECIPE_LOAD_ANSWER_S = 30.0
"""How long a taken ``recipe_load`` may take to be parsed, validated and answered."""


class CellHandler:
    """The handler the daemon gives :class:`ControlServer`.

    ``status`` is answered from ``snapshots`` at once (``{"ok": true, **snapshot}``,
    plus ``snapshot_age_s``); other commands go through ``commands`` to the cell,
    which has ``timeout_s`` seconds to take and answer each.
    """

    def __init__(
        self,
        commands: CommandQueue,
        snapshots: SnapshotBox,
        timeout_s: float = 1.0,
        on_command: Callable[[Command, Mapping[str, Any]], None] | None = None,
        last_inspection: Callable[[], Mapping[str, Any]] | None = None,
    ) -> None:
        self.commands = commands
        self.snapshots = snapshots
        self.timeout_s = timeout_s
        self.on_command = on_command
        """Called with every command but the reads and its reply (to record it)."""
        self.last_inspection = last_inspection
        """Answers ``last_inspection`` in the server's thread (the cell is not asked)."""

    def __call__(self, command: Command) -> Mapping[str, Any]:
        if command.name is CommandName.STATUS:
            snap = self.snapshots.latest()
            if not snap:
                return error_reply("the cell has not published a status yet")
            if not command.view:
                snap = {k: v for k, v in snap.items() if k != "view"}
            return {"ok": True, **snap, "snapshot_age_s": self.snapshots.age_s()}
        if command.name is CommandName.ALARMS:
            snap = self.snapshots.latest()
            if not snap:
                return error_reply("the cell has not published a status yet")
            alarms = snap.get("alarms") or {}
            return {
                "ok": True,
                "alarms": list(alarms.get("shown", [])),
                "active": alarms.get("active", 0),
                "unacknowledged": alarms.get("unacknowledged", 0),
            }
        if command.name is CommandName.LAST_INSPECTION:
            if self.last_inspection is None:
                return error_reply("no camera images here")
            return self.last_inspection()
        reply = self._execute(command)
        if self.on_command is not None:
            self.on_command(command, reply)
        return reply

    def _execute(self, command: Command) -> Mapping[str, Any]:
        pending = self.commands.submit(command)
        if pending is None:
            return error_reply("the cell is busy (command queue full); not executed")
        reply = pending.wait(self.timeout_s)
        if reply is not None:
            return reply
        if pending.cancel():
            return error_reply(
                f"the cell did not take the command within {self.timeout_s} s; not executed"
            )
        # Taken: a recipe load is parsed and validated before its answer (seconds
        # for a large file), other commands are answered by the next scan.
        answer_s = (
            RECIPE_LOAD_ANSWER_S if command.name is CommandName.RECIPE_LOAD else self.timeout_s
        )
        reply = pending.wait(answer_s)
        if reply is not None:
            return reply
        return error_reply(
            f"the cell took the command but did not answer within {self.timeout_s + answer_s} s"
        )


# -- the server ------------------------------------------------------------------------


@dataclass
class _Conn:
    sock: socket.socket
    inbuf: bytearray
    outbuf: bytearray
    last_active_s: float
    close_after_write: bool = False
    line_started_s: float | None = None
    """When the first byte of the unfinished request line in ``inbuf`` arrived."""


@dataclass(frozen=True)
class ServerStats:
    """Counters of the control server."""

    connections: int  # open now
    accepted: int
    requests: int
    errors: int  # error replies sent (malformed, unknown, too large, handler failures)
    dropped: int  # connections closed by the server (too many, idle, too large, not reading)


class ControlServer:
    """Serves the control protocol on a Unix socket from its own thread.

    Args:
        path: the socket file; its directory is created (mode 0750) if missing.
        group: group name that owns the socket (mode 0660); ``""`` keeps the
            process's group.
        handler: called from the server thread with each parsed :class:`Command`;
            returns the reply mapping (``{"ok": ...}``). Exceptions become an error
            reply.
        max_request_bytes: longest request line accepted.
        max_clients: connections served at once; more are told so and closed.
        idle_timeout_s: a connection that sends no request this long is closed.
        request_deadline_s: a request line not finished this long after its first
            byte gets an error reply and the connection is closed.
        max_reply_backlog_bytes: unread reply bytes after which a client is dropped.

    :meth:`start` raises :class:`ControlServerError` when the socket cannot be made.
    """

    def __init__(
        self,
        path: str | Path,
        group: str,
        handler: Handler,
        *,
        max_request_bytes: int = MAX_REQUEST_BYTES,
        max_clients: int = 8,
        idle_timeout_s: float = 30.0,
        max_reply_backlog_bytes: int = 1 << 20,
        request_deadline_s: float = REQUEST_DEADLINE_S,
    ) -> None:
        self.path = Path(path)
        self.group = group
        self.handler = handler
        self.max_request_bytes = max_request_bytes
        self.max_clients = max_clients
        self.idle_timeout_s = idle_timeout_s
        self.request_deadline_s = request_deadline_s
        self.max_reply_backlog_bytes = max_reply_backlog_bytes
        self._listener: socket.socket | None = None
        self._inode: int | None = None
        self._sel: selectors.BaseSelector | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._conns: dict[int, _Conn] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._accepted = 0
        self._requests = 0
        self._errors = 0
        self._dropped = 0

    # -- life cycle ---------------------------------------------------------------

    def start(self) -> None:
        """Create the socket and start serving; raise :class:`ControlServerError`."""
        if self._thread is not None:
            return
        gid = self._group_id()
        self._prepare_directory(gid)
        self._remove_stale_socket()
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(str(self.path))
            os.chmod(self.path, SOCKET_MODE)
            if gid is not None:
                os.chown(self.path, -1, gid)
            listener.listen(16)
            listener.setblocking(False)
        except OSError as exc:
            listener.close()
            with contextlib.suppress(OSError):
                if self._is_socket(self.path):
                    self.path.unlink()
            raise ControlServerError(
                f"{self.path}: cannot create the control socket: {exc}"
            ) from None
        self._inode = os.stat(self.path).st_ino
        self._listener = listener
        self._sel = selectors.DefaultSelector()
        self._sel.register(listener, selectors.EVENT_READ, "listen")
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="control-socket", daemon=True)
        self._thread.start()
        log.info("control socket listening on %s", self.path)

    def prepare_directory(self) -> None:
        """The group exists and the socket folder exists or is made (mode 0750, the
        group's). Raise :class:`ControlServerError`."""
        self._prepare_directory(self._group_id())

    def preflight(self) -> None:
        """What :meth:`start` needs, checked without binding: the group exists, the
        socket folder exists or can be made, and no controller listens on the path (a
        stale socket is removed). Raise :class:`ControlServerError`."""
        self.prepare_directory()
        self._remove_stale_socket()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop serving, close every connection and remove the socket file."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for conn in list(self._conns.values()):
            self._close(conn)
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        with contextlib.suppress(OSError):
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                self.path.unlink()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> ControlServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stats(self) -> ServerStats:
        return ServerStats(
            len(self._conns), self._accepted, self._requests, self._errors, self._dropped
        )

    # -- set-up -------------------------------------------------------------------

    def _group_id(self) -> int | None:
        if not self.group:
            return None
        try:
            return grp.getgrnam(self.group).gr_gid
        except KeyError:
            raise ControlServerError(
                f"{self.path}: socket group {self.group!r} does not exist"
            ) from None

    def _prepare_directory(self, gid: int | None) -> None:
        folder = self.path.parent
        if folder.is_dir():
            return
        try:
            folder.mkdir(parents=True, mode=DIRECTORY_MODE)
            if gid is not None:
                os.chown(folder, -1, gid)
        except FileExistsError:
            pass
        except OSError as exc:
            raise ControlServerError(
                f"{folder}: cannot create the socket directory: {exc}"
            ) from None

    @staticmethod
    def _is_socket(path: Path) -> bool:
        try:
            return stat.S_ISSOCK(os.lstat(path).st_mode)
        except FileNotFoundError:
            return False

    def _remove_stale_socket(self) -> None:
        if not os.path.lexists(self.path):
            return
        if not self._is_socket(self.path):
            raise ControlServerError(f"{self.path}: exists and is not a socket; not touching it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(str(self.path))
        except OSError as exc:
            if exc.errno not in (errno.ECONNREFUSED, errno.ENOENT):
                raise ControlServerError(
                    f"{self.path}: cannot probe the old socket: {exc}"
                ) from None
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()  # stale: left by a process that died
            return
        finally:
            probe.close()
        raise ControlServerError(f"{self.path}: another controller is listening on it")

    # -- the loop ------------------------------------------------------------------

    def _serve(self) -> None:
        assert self._sel is not None
        while not self._stop.is_set():
            try:
                events = self._sel.select(
                    timeout=min(0.5, self.idle_timeout_s / 2, self.request_deadline_s / 4)
                )
            except OSError:
                if self._stop.is_set():
                    return
                raise
            for key, mask in events:
                if key.data == "listen":
                    self._accept()
                elif key.data == "wake":
                    with contextlib.suppress(OSError):
                        self._wake_r.recv(64)
                else:
                    conn = self._conns.get(key.fd)
                    if conn is None:
                        continue
                    try:
                        if mask & selectors.EVENT_READ:
                            self._read(conn)
                        if mask & selectors.EVENT_WRITE and conn.sock.fileno() >= 0:
                            self._write(conn)
                    except OSError:
                        self._close(conn)
            self._expire_idle()

    def _accept(self) -> None:
        assert self._listener is not None and self._sel is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE and the like: keep serving the others
                log.warning("control socket accept failed: %s", exc)
                return
            self._accepted += 1
            sock.setblocking(False)
            if len(self._conns) >= self.max_clients:
                self._errors += 1
                self._dropped += 1
                with contextlib.suppress(OSError):
                    sock.send(encode_reply(error_reply(TOO_MANY_CLIENTS)))
                sock.close()
                continue
            conn = _Conn(sock, bytearray(), bytearray(), time.monotonic())
            self._conns[sock.fileno()] = conn
            self._sel.register(sock, selectors.EVENT_READ, "conn")

    def _read(self, conn: _Conn) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        if not data:
            self._close(conn)
            return
        if conn.close_after_write:
            return  # ignore anything after a fatal error
        now = time.monotonic()
        if conn.line_started_s is None:
            conn.line_started_s = now
        conn.inbuf += data
        while True:
            nl = conn.inbuf.find(b"\n")
            if nl < 0:
                break
            line = bytes(conn.inbuf[:nl])
            del conn.inbuf[: nl + 1]
            # The rest of this read starts the next line (its deadline runs from now).
            conn.line_started_s = now if conn.inbuf else None
            if len(line) > self.max_request_bytes:
                self._fatal(conn, f"request too large (more than {self.max_request_bytes} bytes)")
                return
            line = line.strip()
            if line:  # a request; blank lines do not keep a connection alive
                conn.last_active_s = now
                self._queue_reply(conn, self._respond(line))
                if conn.sock.fileno() < 0 or conn.close_after_write:
                    return
        if len(conn.inbuf) > self.max_request_bytes:
            self._fatal(conn, f"request too large (more than {self.max_request_bytes} bytes)")

    def _respond(self, line: bytes) -> bytes:
        self._requests += 1
        try:
            command = parse_request(line)
        except RequestError as exc:
            self._errors += 1
            return encode_reply(error_reply(str(exc), exc.request_id))
        try:
            reply = dict(self.handler(command))
        except Exception as exc:
            log.exception("control handler failed on %s", command.name.value)
            self._errors += 1
            return encode_reply(error_reply(f"internal error: {exc}", command.request_id))
        if "ok" not in reply:
            reply["ok"] = False
            reply.setdefault("error", "the handler gave no ok field")
        if not reply["ok"]:
            self._errors += 1
        if command.request_id is not None:
            reply["id"] = command.request_id
        try:
            return encode_reply(reply)
        except (TypeError, ValueError) as exc:
            self._errors += 1
            return encode_reply(error_reply(f"internal error: reply not JSON: {exc}"))

    def _fatal(self, conn: _Conn, text: str) -> None:
        self._errors += 1
        self._dropped += 1
        conn.inbuf.clear()
        conn.close_after_write = True
        self._queue_reply(conn, encode_reply(error_reply(text)))

    def _queue_reply(self, conn: _Conn, data: bytes) -> None:
        conn.outbuf += data
        if len(conn.outbuf) > self.max_reply_backlog_bytes:
            self._dropped += 1
            self._close(conn)  # it does not read its replies
            return
        self._write(conn)

    def _write(self, conn: _Conn) -> None:
        assert self._sel is not None
        while conn.outbuf:
            try:
                sent = conn.sock.send(conn.outbuf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._close(conn)
                return
            del conn.outbuf[:sent]
        if conn.outbuf:
            self._sel.modify(conn.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, "conn")
        elif conn.close_after_write:
            self._close(conn)
        else:
            self._sel.modify(conn.sock, selectors.EVENT_READ, "conn")

    def _expire_idle(self) -> None:
        now = time.monotonic()
        for conn in list(self._conns.values()):
            started = conn.line_started_s
            if conn.close_after_write:
                if now - conn.last_active_s > self.idle_timeout_s:
                    self._close(conn)  # its error reply could not be delivered
            elif started is not None and now - started > self.request_deadline_s:
                conn.last_active_s = now
                self._fatal(
                    conn,
                    f"request not finished within {self.request_deadline_s:g} s of its first byte",
                )
            elif now - conn.last_active_s > self.idle_timeout_s:
                self._dropped += 1
                self._close(conn)

    def _close(self, conn: _Conn) -> None:
        fd = conn.sock.fileno()
        if fd >= 0:
            self._conns.pop(fd, None)
            if self._sel is not None:
                with contextlib.suppress(KeyError, ValueError, OSError):
                    self._sel.unregister(conn.sock)
        conn.sock.close()


# -- the client ------------------------------------------------------------------------


class ControlClientError(RuntimeError):
    """No daemon on the socket, or no (valid) reply from it."""


def request(path: str | Path, payload: Mapping[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to the control socket at ``path``; return the reply.

    Raises :class:`ControlClientError` when nothing listens there, the daemon does
    not answer within ``timeout_s`` seconds, or the reply is not a JSON object. A
    daemon that refuses the connection (:data:`TOO_MANY_CLIENTS`) answers and closes
    at once, maybe before the request is sent: its reply is still read and returned.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except OSError as exc:
            raise ControlClientError(
                f"no controller listening on {path}: {exc.strerror or exc}"
            ) from None
        buf = bytearray()
        try:
            # Closed by the daemon (too many clients): what it said is still readable.
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                sock.sendall(json.dumps(dict(payload)).encode() + b"\n")
            while b"\n" not in buf:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except TimeoutError:
            raise ControlClientError(f"{path}: no reply within {timeout_s} s") from None
        except OSError as exc:
            if b"\n" not in buf:
                raise ControlClientError(f"{path}: {exc}") from None
    finally:
        sock.close()
    line = bytes(buf).split(b"\n", 1)[0]
    if not line:
        raise ControlClientError(f"{path}: the controller closed the connection without a reply")
    try:
        reply = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ControlClientError(f"{path}: reply is not JSON: {exc}") from None
    if not isinstance(reply, dict):
        raise ControlClientError(f"{path}: reply is not a JSON object")
    return reply
