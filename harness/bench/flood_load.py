"""Load generators of ``controller bench flood``, run as their own process.

    python -m harness.bench.flood_load socket PATH RATE SECONDS
    python -m harness.bench.flood_load scrape PORT RATE SECONDS
    python -m harness.bench.flood_load idle PORT COUNT SECONDS

``socket``: ``{"cmd": "status"}`` requests on the control socket, each on a new
connection, at up to RATE per second; ``scrape``: HTTP GETs of ``/metrics`` on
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
    sent = answered = failed = 0
    t0 = time.monotonic()
    limit = int(rate * seconds)
    while sent < limit and time.monotonic() - t0 < seconds:
        due = t0 + sent / rate
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        sent += 1
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(1.0)
                s.connect(path)
                s.sendall(b'{"cmd": "status"}\n')
                data = b""
                while not data.endswith(b"\n"):
                    chunk = s.recv(65536)
                    if not chunk:
                        break
                    data += chunk
            answered += bool(data)
        except OSError:
            failed += 1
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
    for _ in range(count):
        try:
            conns.append(socket.create_connection(("127.0.0.1", port), timeout=1.0))
        except OSError:
            failed += 1
    time.sleep(seconds)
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
