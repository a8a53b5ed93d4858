"""``controller hmi serve``: the operator's web page, in its own process.

``controller run`` starts it (:class:`controller.hmi.child.HmiChild`) when the cell
file's ``hmi.port`` is set; it serves plain HTTP on ``hmi.address`` (loopback by
default) and talks to the daemon only through the control socket, as ``cellctl``
does. The scan process never sees it.

==========================  ============================================================
``GET /``                   the page (``static/index.html``, ``app.js``, ``style.css``)
``GET /api/layout``         the machine as the page draws it, the recipes, who is logged in
``GET /api/status``         the latest status (as ``cellctl status --json``)
``GET /api/events``         Server-Sent Events: every new status (20 Hz)
``GET /api/last-inspection``  the last inspected object's LED images (JPEG, base64)
                            with its detections drawn, as the daemon draws them
``POST /api/login``         ``{"user", "password"}`` -> a login cookie
``POST /api/logout``
``POST /api/command``       ``{"cmd": "start" | ... , "mode"?, "name"?, "alarm"?}``;
                            needs a login (``ack`` with ``alarm``: a number, code or ``all``)
==========================  ============================================================

Reads need no login; every write does (401 without a login, 403 from another
origin). A command goes to the daemon with ``"user"``, which records it with the
user's name. Passwords are checked against the users file (scrypt,
:mod:`controller.hmi.users`).
"""

from __future__ import annotations

import argparse
import http.server
import json
import logging
import os
import re
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.schema import ConfigError
from controller.hmi.link import RECIPE_TIMEOUT_S, ControlLink, StatusPoller
from controller.hmi.users import Credential, UsersFileError, check_login, load_users
from controller.hmi.view import CLASS_COLOURS

log = logging.getLogger("controller.hmi")

STATIC = Path(__file__).with_name("static")
FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}
MAX_BODY = 4096
MAX_STREAMS = 32
"""Live pages served at once; more get 503 (each is one thread of this process)."""
COOKIE = "hmi_login"
COMMANDS = (
    "start",
    "stop",
    "hold",
    "unhold",
    "reset",
    "clear",
    "abort",
    "mode",
    "recipe_load",
    "ack",
)
LOGIN_FAIL_DELAY_S = 0.5
LOGIN_FAILS = 5
LOGIN_LOCK_S = 60.0
"""More than LOGIN_FAILS wrong logins from one address within LOGIN_LOCK_S: that
address may not try again until LOGIN_LOCK_S after the last one (429)."""
EXIT_CONFIG = 2


@dataclass
class Login:
    user: str
    expires_s: float


class Hmi:
    """The state the request handlers share."""

    def __init__(
        self, cell: CellConfig, link: ControlLink, users: dict[str, Credential], login_s: float
    ) -> None:
        self.cell = cell
        self.link = link
        self.poller = StatusPoller(link)
        self.users = users
        self.login_s = login_s
        self._logins: dict[str, Login] = {}
        self._fails: dict[str, list[float]] = {}
        self._lock = threading.Lock()
        self.streams = 0
        self._images: tuple[int, bytes] | None = None
        """The last ``last_inspection`` reply the daemon gave: (object id, JSON)."""
        self._images_lock = threading.Lock()

    def locked_out(self, address: str) -> bool:
        now = time.monotonic()
        with self._lock:
            recent = [t for t in self._fails.get(address, []) if now - t < LOGIN_LOCK_S]
            if recent:
                self._fails[address] = recent
            else:
                self._fails.pop(address, None)
            return len(recent) >= LOGIN_FAILS

    def login(self, user: str, password: str, address: str = "") -> str | None:
        if not check_login(self.users, user, password):
            with self._lock:
                self._fails.setdefault(address, []).append(time.monotonic())
            return None
        token = secrets.token_urlsafe(32)
        with self._lock:
            now = time.monotonic()
            for t in [t for t, s in self._logins.items() if s.expires_s < now]:
                del self._logins[t]
            self._logins[token] = Login(user, now + self.login_s)
        return token

    def logout(self, token: str | None) -> None:
        with self._lock:
            self._logins.pop(token or "", None)

    def user_of(self, token: str | None) -> str | None:
        if not token:
            return None
        with self._lock:
            s = self._logins.get(token)
            if s is None or s.expires_s < time.monotonic():
                self._logins.pop(token, None)
                return None
            return s.user

    def last_inspection(self) -> bytes:
        """The daemon's ``last_inspection`` reply; asked again only when the status
        names another object (every page shares one copy)."""
        view = self.poller.latest_reply.get("view") or {}
        want = (view.get("last_inspection") or {}).get("object_id")
        with self._images_lock:
            if self._images is not None and want is not None and self._images[0] == want:
                return self._images[1]
            reply = self.link.call({"cmd": "last_inspection"}, timeout_s=10.0)
            data = json.dumps(reply, separators=(",", ":")).encode()
            oid = reply.get("object_id")
            if reply.get("ok") and isinstance(oid, int):
                self._images = (oid, data)
            return data

    def layout(self) -> dict[str, Any]:
        c = self.cell
        lay = c.layout
        recipes_dir = c.resolve("config/recipes")
        recipes = sorted(p.stem for p in recipes_dir.glob("*.yaml")) if recipes_dir.is_dir() else []
        return {
            "cell": c.name,
            "barrier_x_mm": 0.0,
            "camera_x_mm": lay.camera_x_mm,
            "window_start_x_mm": lay.window_start_x_mm,
            "window_end_x_mm": lay.window_end_x_mm,
            "diverter_x_mm": lay.diverter_x_mm,
            "belt_width_mm": lay.belt_width_mm,
            "axes": {
                name: {"min_mm": a.min_mm, "max_mm": a.max_mm, "offset_mm": a.offset_mm}
                for name, a in c.axes.items()
            },
            "tool_radius_mm": c.tool.radius_mm,
            "stations": stations_layout(c),
            "class_colours": dict(CLASS_COLOURS),
            "recipes": recipes,
            "logins": bool(self.users),
        }


def stations_layout(cell: CellConfig) -> list[dict[str, Any]]:
    """Each tool station as the page draws it: its working window (machine X) and its
    tool's reach (X and Y, machine frame, mm), upstream first. The status's
    ``stations`` has the tools' positions in the same order."""
    out: list[dict[str, Any]] = []
    for st in cell.tool_stations:
        reach = {}
        for key, name in zip(("x", "y", "z"), st.axes.names(), strict=True):
            a = cell.axes[name]
            reach[key] = [a.min_mm + a.offset_mm, a.max_mm + a.offset_mm]
        out.append(
            {
                "name": st.name,
                "window_start_x_mm": st.window_start_x_mm,
                "window_end_x_mm": st.window_end_x_mm,
                "reach_mm": reach,
                "tool_radius_mm": cell.tool.radius_mm,
            }
        )
    return out


def _cookie(header: str | None) -> str | None:
    for part in (header or "").split(";"):
        name, _, value = part.strip().partition("=")
        if name == COOKIE:
            return value
    return None


ERROR_RE = re.compile(
    r"^(?P<file>[^:]*): (?P<field>[A-Za-z0-9_.\[\]]+)(?: = (?P<value>.*?))?: (?P<rule>.*)$"
)


def recipe_errors(errors: list[str]) -> list[dict[str, str]]:
    """``file: field = value: rule`` lines as ``{"field", "value", "rule", "text"}``."""
    out = []
    for text in errors:
        m = ERROR_RE.match(text)
        if m:
            out.append(
                {
                    "field": m["field"],
                    "value": m["value"] or "",
                    "rule": m["rule"],
                    "text": text,
                }
            )
        else:
            out.append({"field": "", "value": "", "rule": text, "text": text})
    return out


class Handler(http.server.BaseHTTPRequestHandler):
    server_version = "cell-hmi"
    sys_version = ""
    protocol_version = "HTTP/1.1"
    hmi: Hmi  # set on the class made by make_server

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s " + format, self.address_string(), *args)

    # -- replies ------------------------------------------------------------------

    def _send(
        self,
        status: int,
        body: bytes,
        ctype: str = "application/json",
        headers: dict[str, str] | None = None,
    ) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header(
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
        )
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any, headers: dict[str, str] | None = None) -> None:
        self._send(status, json.dumps(obj, separators=(",", ":")).encode(), headers=headers)

    # -- GET ----------------------------------------------------------------------

    def do_GET(self) -> None:
        path = urlsplit(self.path).path
        if path in FILES:
            name, ctype = FILES[path]
            self._send(HTTPStatus.OK, (STATIC / name).read_bytes(), ctype)
        elif path == "/api/layout":
            lay = self.hmi.layout()
            lay["user"] = self.hmi.user_of(_cookie(self.headers.get("Cookie")))
            self._json(HTTPStatus.OK, lay)
        elif path == "/api/status":
            _, data = self.hmi.poller.latest()
            self._send(HTTPStatus.OK, data)
        elif path == "/api/events":
            self._stream()
        elif path == "/api/last-inspection":
            self._send(HTTPStatus.OK, self.hmi.last_inspection())
        else:
            self._json(HTTPStatus.NOT_FOUND, {"ok": False, "error": "not found"})

    def _stream(self) -> None:
        hmi = self.hmi
        with hmi._lock:
            if hmi.streams >= MAX_STREAMS:
                full = True
            else:
                full = False
                hmi.streams += 1
        if full:
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"ok": False, "error": "too many pages"})
            return
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.close_connection = True
            self.wfile.write(b"retry: 1000\n\n")
            seq = -1
            while not hmi.poller.stopped:
                seq, data = hmi.poller.wait_newer(seq, 1.0)
                self.wfile.write(b"data: " + data + b"\n\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError):
            pass
        finally:
            with hmi._lock:
                hmi.streams -= 1

    # -- POST ---------------------------------------------------------------------

    def _same_origin(self) -> bool:
        """A write must come from this page: Origin (or Referer) names this host."""
        origin = self.headers.get("Origin") or self.headers.get("Referer")
        host = self.headers.get("Host")
        if not origin or not host:
            return False
        return urlsplit(origin).netloc == host

    def _body(self) -> dict[str, Any] | None:
        try:
            length = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            length = -1
        if not 0 <= length <= MAX_BODY:
            self._json(
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE, {"ok": False, "error": "body too large"}
            )
            return None
        if "application/json" not in (self.headers.get("Content-Type") or ""):
            self._json(
                HTTPStatus.UNSUPPORTED_MEDIA_TYPE, {"ok": False, "error": "send application/json"}
            )
            return None
        try:
            data = json.loads(self.rfile.read(length) or b"{}")
        except (ValueError, UnicodeDecodeError):
            data = None
        if not isinstance(data, dict):
            self._json(HTTPStatus.BAD_REQUEST, {"ok": False, "error": "body must be a JSON object"})
            return None
        return data

    def do_POST(self) -> None:
        path = urlsplit(self.path).path
        if path not in ("/api/login", "/api/logout", "/api/command"):
            self._json(HTTPStatus.NOT_FOUND, {"ok": False, "error": "not found"})
            return
        data = self._body()
        if data is None:
            return
        if not self._same_origin():
            self._json(HTTPStatus.FORBIDDEN, {"ok": False, "error": "refused: not from this page"})
            return
        token = _cookie(self.headers.get("Cookie"))
        if path == "/api/login":
            self._login(data)
        elif path == "/api/logout":
            self.hmi.logout(token)
            self._json(
                HTTPStatus.OK,
                {"ok": True},
                {"Set-Cookie": f"{COOKIE}=; Path=/; Max-Age=0; HttpOnly; SameSite=Strict"},
            )
        else:
            user = self.hmi.user_of(token)
            if user is None:
                log.warning("hmi command refused: not logged in (%s)", self.address_string())
                self._json(
                    HTTPStatus.UNAUTHORIZED,
                    {"ok": False, "error": "refused: log in to command the cell"},
                )
                return
            self._command(user, data)

    def _login(self, data: dict[str, Any]) -> None:
        user, password = data.get("user"), data.get("password")
        if not isinstance(user, str) or not isinstance(password, str):
            self._json(HTTPStatus.BAD_REQUEST, {"ok": False, "error": "user and password needed"})
            return
        address = self.client_address[0]
        if self.hmi.locked_out(address):
            self._json(
                HTTPStatus.TOO_MANY_REQUESTS,
                {"ok": False, "error": f"too many wrong logins; wait {LOGIN_LOCK_S:g} s"},
            )
            return
        token = self.hmi.login(user, password, address)
        if token is None:
            log.warning("hmi login refused for %r (%s)", user[:32], self.address_string())
            time.sleep(LOGIN_FAIL_DELAY_S)
            self._json(HTTPStatus.UNAUTHORIZED, {"ok": False, "error": "wrong user or password"})
            return
        log.info("hmi login %s (%s)", user, self.address_string())
        self._json(
            HTTPStatus.OK,
            {"ok": True, "user": user},
            {
                "Set-Cookie": f"{COOKIE}={token}; Path=/; Max-Age={int(self.hmi.login_s)};"
                " HttpOnly; SameSite=Strict"
            },
        )

    def _command(self, user: str, data: dict[str, Any]) -> None:
        cmd = data.get("cmd")
        if cmd not in COMMANDS:
            self._json(
                HTTPStatus.BAD_REQUEST,
                {"ok": False, "error": f"unknown command (one of {', '.join(COMMANDS)})"},
            )
            return
        payload: dict[str, Any] = {"cmd": cmd, "user": user}
        timeout_s = 5.0
        if cmd == "mode":
            payload["mode"] = data.get("mode")
        elif cmd == "recipe_load":
            payload["name"] = data.get("name")
            timeout_s = RECIPE_TIMEOUT_S
        elif cmd == "ack":
            payload["alarm"] = str(data.get("alarm", ""))
        reply = self.hmi.link.call(payload, timeout_s=timeout_s)
        if isinstance(reply.get("errors"), list):
            reply["fields"] = recipe_errors([str(e) for e in reply["errors"]])
        outcome = "ok" if reply.get("ok") else reply.get("error")
        log.info("hmi command %s by %s: %s", cmd, user, outcome)
        self._json(HTTPStatus.OK, reply)


class _Server(http.server.ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 32


def make_server(hmi: Hmi, address: str, port: int) -> http.server.ThreadingHTTPServer:
    handler = type("BoundHandler", (Handler,), {"hmi": hmi, "timeout": 30})
    if ":" in address:
        _Server.address_family = __import__("socket").AF_INET6
    return _Server((address, port), handler)


def _watch_parent(pid: int, stop: threading.Event, server: http.server.ThreadingHTTPServer) -> None:
    """The daemon that started this process is gone (even by kill -9): end too."""
    while not stop.wait(0.5):
        if os.getppid() != pid:
            log.warning("hmi: the controller (pid %d) is gone; ending", pid)
            stop.set()
            server.shutdown()
            return


# -- the command ------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default="config/cell.yaml", help="cell file (its hmi section)")
    parser.add_argument("--socket", help="control socket (default: the cell's ops.socket_path)")
    parser.add_argument("--address", help="override hmi.address")
    parser.add_argument("--port", type=int, help="override hmi.port")
    parser.add_argument(
        "--parent-pid", type=int, default=0, help="end when this process (the daemon) is gone"
    )


def _ordinary_scheduling() -> None:
    """Page traffic is no real-time work: leave a SCHED_FIFO inherited from the daemon
    (its threads, made later, follow)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def run(args: argparse.Namespace) -> int:
    _ordinary_scheduling()
    logging.basicConfig(
        level=logging.INFO,
        format="level=%(levelname)s logger=%(name)s %(message)s",
        stream=sys.stderr,
    )
    try:
        cell = load_cell(args.cell)
        users = load_users(cell.resolve(cell.hmi.users_file) if cell.hmi.users_file else "")
    except (ConfigError, UsersFileError) as exc:
        print(f"controller hmi: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    address = args.address or cell.hmi.address
    port = args.port if args.port is not None else cell.hmi.port
    if not port:
        print("controller hmi: no port (hmi.port is 0 in the cell file)", file=sys.stderr)
        return EXIT_CONFIG
    link = ControlLink(args.socket or cell.ops.socket_path)
    hmi = Hmi(cell, link, users, cell.hmi.login_s)
    try:
        server = make_server(hmi, address, port)
    except OSError as exc:
        text = f"cannot listen on {address}:{port}: {exc.strerror or exc}"
        print(f"controller hmi: {text}", file=sys.stderr)
        return EXIT_CONFIG
    hmi.poller.start()
    stop = threading.Event()
    if args.parent_pid:
        threading.Thread(
            target=_watch_parent, args=(args.parent_pid, stop, server), daemon=True
        ).start()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()
        threading.Thread(target=server.shutdown, daemon=True).start()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    bound = server.server_address[1]
    log.info("hmi listening on http://%s:%d/ (%d users)", address, bound, len(users))
    print(f"hmi listening on http://{address}:{server.server_address[1]}/", flush=True)
    try:
        server.serve_forever(poll_interval=0.25)
    finally:
        hmi.poller.stop()
        server.server_close()
        link.close()
    return 0
