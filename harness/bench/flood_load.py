"""Load generators of ``controller bench flood``, run as their own process.

    python -m harness.bench.flood_load socket PATH RATE SECONDS
    python -m harness.bench.flood_load scrape PORT RATE SECONDS
    python -m harness.bench.flood_load idle PORT COUNT SECONDS

``socket``: ``{"cmd": "status"}`` requests on one control-socket connection, each
sent when the last was answered, at up to RATE per second; ``scrape``: HTTP GETs of ``/metrics`` on
127.0.0.1:PORT; ``idle``: COUNT TCP connections to 127.0.0.1:PORT held open and
silent. Every loop is bounded by SECONDS (and by RATE x SECONDS requests); the
metrics port is only ever on loopback (inside the bench's network namespace). One
JSON line on stdout: requests sent, answered, failed.
"""

from __future__ import annotations

import json
import socket
import sys
import time


def _socket(path: str, rate: float, seconds: float) -> dict[str, int]:
    """One client on one connection, a request as soon as the last was answered (at
    most ``rate`` per second); it reconnects when the daemon closes the connection."""
    sent = answered = failed = 0
    t0 = time.monotonic()
    limit = int(rate * seconds)
    conn: socket.socket | None = None
    buf = b""
    while sent < limit and time.monotonic() - t0 < seconds:
        due = t0 + sent / rate
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        sent += 1
        try:
            if conn is None:
                conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                conn.settimeout(1.0)
                conn.connect(path)
                buf = b""
            conn.sendall(b'{"cmd": "status"}\n')
            while b"\n" not in buf:
                chunk = conn.recv(65536)
                if not chunk:
                    raise ConnectionError("closed")
                buf += chunk
            buf = buf.split(b"\n", 1)[1]
            answered += 1
        except OSError:
            failed += 1
            if conn is not None:
                conn.close()
            conn = None
    if conn is not None:
        conn.close()
    return {"sent": sent, "answered": answered, "failed": failed}


def _scrape(port: int, rate: float, seconds: float) -> dict[str, int]:
    sent = answered = failed = 0
    t0 = time.monotonic()
    limit = int(rate * seconds)
    request = b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n"
    while sent < limit and time.monotonic() - t0 < seconds:
        due = t0 + sent / rate
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        sent += 1
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0) as s:
                s.sendall(request)
                data = b""
                while True:
                    chunk = s.recv(65536)
                    if not chunk:
                        break
                    data += chunk
            answered += data.startswith(b"HTTP/1.")
        except OSError:
            failed += 1
    return {"sent": sent, "answered": answered, "failed": failed}


def _idle(port: int, count: int, seconds: float) -> dict[str, int]:
    conns: list[socket.socket] = []
    failed = 0
    t0 = time.monotonic()
    for _ in range(count):
        if time.monotonic() - t0 > seconds / 2:
            break
        try:
            conns.append(socket.create_connection(("127.0.0.1", port), timeout=0.5))
        except OSError:
            failed += 1
    time.sleep(max(0.0, seconds - (time.monotonic() - t0)))
    for c in conns:
        c.close()
    return {"sent": count, "answered": len(conns), "failed": failed}


def main(argv: list[str]) -> int:
    kind, target, amount, seconds = argv[0], argv[1], float(argv[2]), float(argv[3])
    seconds = min(seconds, 600.0)
    if kind == "socket":
        out = _socket(target, min(amount, 20_000.0), seconds)
    elif kind == "scrape":
        out = _scrape(int(target), min(amount, 5_000.0), seconds)
    elif kind == "idle":
        out = _idle(int(target), min(int(amount), 1000), seconds)
    else:
        print(json.dumps({"error": f"unknown load {kind!r}"}))
        return 2
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
