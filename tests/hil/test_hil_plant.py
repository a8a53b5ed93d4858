"""HIL: what a plant sees of a running daemon with sim_hw: systemd's STATUS= line, the
alarms (raised by a fault, acknowledged over the control socket, cleared by Clear),
the metrics the docs promise, and records that agree with their documentation after
a clean stop (Unix times, reason codes, no object left in flight)."""

from __future__ import annotations

import json
import re
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from controller.ops.control import request
from controller.ops.records import DEFECT_REASONS, EVENT_KINDS, OBJECT_REASONS, integrity_check
from tests.hil.conftest import PYTHON, ROOT, HilNamespace
from tests.hil.test_hil_daemon import EXECUTE, relaxed_cell

pytestmark = pytest.mark.hil
METRICS_PORT = 19741


class Notify:
    """systemd's side of sd_notify: a datagram socket whose STATUS= lines are kept."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.lines: list[str] = []
        self.ready = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            except OSError:
                return
            for line in msg.splitlines():
                if line == "READY=1":
                    self.ready = True
                elif line.startswith("STATUS="):
                    self.lines.append(line[len("STATUS=") :])

    def wait(self, pattern: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                if re.search(pattern, line):
                    return line
            time.sleep(0.05)
        raise AssertionError(f"no STATUS= matching {pattern!r}: {self.lines[-10:]}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def scrape(hil: HilNamespace) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """The daemon's metrics, read from inside its network namespace (loopback only)."""
    code = (
        "import json, urllib.request\n"
        "from prometheus_client.parser import text_string_to_metric_families as f\n"
        f"t = urllib.request.urlopen('http://127.0.0.1:{METRICS_PORT}/metrics', timeout=5)"
        ".read().decode()\n"
        "print(json.dumps([[s.name, sorted(s.labels.items()), s.value]"
        " for m in f(t) for s in m.samples]))\n"
    )
    out = subprocess.run(
        ["nsenter", f"--net={hil.netns}", "--", PYTHON, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        timeout=30,
    )
    return {(n, tuple(tuple(kv) for kv in labels)): v for n, labels, v in json.loads(out.stdout)}


def wait_status(sock: Path, cond: Any, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    st: dict[str, Any] = {}
    while time.monotonic() < deadline:
        st = request(sock, {"cmd": "status"}, timeout_s=2.0)
        if st.get("ok") and cond(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"status never matched: {st}")


def test_status_alarms_metrics_and_records_of_a_running_cell(
    hil: HilNamespace, tmp_path: Path
) -> None:
    cell = relaxed_cell(tmp_path)
    cell.write_text(cell.read_text().replace("metrics_port: 0", f"metrics_port: {METRICS_PORT}"))
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", "8", "--seed", "3", "--gap-mm", "150", "300", "--camera-dir", str(cam)
    )
    notify = Notify(tmp_path / "notify.sock")
    sock = tmp_path / "ctl.sock"
    db = tmp_path / "production.sqlite"
    t_start = time.time()
    proc = hil.spawn(
        [
            PYTHON, "-m", "harness.cli", "run", "--cell", str(cell),
            "--recipe", str(ROOT / "config/recipes/potato.yaml"), *hil.bus_args,
            "--socket", str(sock), "--records", str(db), "--log-format", "json",
            "--vision", "oracle", "--camera-dir", str(cam),
        ],
        name="controller",
        env={"NOTIFY_SOCKET": str(notify.path)},
    )  # fmt: skip
    threading.Thread(target=lambda: proc.stdout and proc.stdout.read(), daemon=True).start()
    try:
        notify.wait(r"^Stopped \(STOPPED\), production, recipe potato$", 40.0)
        assert notify.ready
        for step, state in (("reset", "IDLE"), ("start", None)):
            assert request(sock, {"cmd": step}, timeout_s=2.0)["ok"], step
            if state:
                wait_status(sock, lambda st, s=state: st["state"] == s, 10.0)
        wait_status(sock, lambda st: st["state"] in EXECUTE, 20.0)
        notify.wait(r"^Execute \((WAIT|APPROACH|PROCESS|NEXT)\), production", 5.0)
        # production until a few objects went through and some are on the belt
        wait_status(
            sock,
            lambda st: (
                st["objects"]["done"] + st["objects"]["uninspected"] >= 2
                and st["objects"]["in_flight"] >= 1
            ),
            60.0,
        )
        m = scrape(hil)
        for status in ("triggered", "done", "uninspected", "interrupted"):
            assert ("cell_objects_total", (("status", status),)) in m, status
        for outcome in ("seen", "treated", "missed", "ignored"):
            assert ("cell_defects_total", (("outcome", outcome),)) in m, outcome
        # a fault: the operator's Abort (fault code abort) is alarm 1009
        assert request(sock, {"cmd": "abort"}, timeout_s=2.0)["ok"]
        line = notify.wait(r"^Aborted \(ABORTED\).*ALARM 1009 abort", 10.0)
        assert "(medium, active, unacknowledged)" in line, line
        alarms = request(sock, {"cmd": "alarms"}, timeout_s=2.0)
        assert alarms["ok"] and alarms["alarms"][0]["id"] == 1009, alarms
        assert alarms["alarms"][0]["state"] == "unack_active"
        m = scrape(hil)
        labels = (("code", "abort"), ("id", "1009"), ("severity", "medium"))
        assert m[("cell_alarm", (*labels, ("state", "unack_active")))] == 1.0
        assert m[("cell_alarms_active", ())] >= 1.0
        acked = request(sock, {"cmd": "ack", "alarm": "1009"}, timeout_s=2.0)
        assert acked["ok"] and acked["acknowledged"][0]["state"] == "ack_active", acked
        notify.wait(r"ALARM 1009 abort \(medium, active, acknowledged\)", 5.0)
        refused = request(sock, {"cmd": "ack", "alarm": "1009"}, timeout_s=2.0)
        assert refused == {
            "ok": False,
            "error": "alarm 1009 abort is ack_active: nothing to acknowledge",
        }
        assert request(sock, {"cmd": "clear"}, timeout_s=2.0)["ok"]
        wait_status(sock, lambda st: st["state"] == "STOPPED", 15.0)
        notify.wait(r"^Stopped \(STOPPED\), production, recipe potato$", 5.0)
        st = request(sock, {"cmd": "status"}, timeout_s=2.0)
        assert all(a["code"] != "abort" for a in st["alarms"]["shown"]), st["alarms"]
        in_cell = st["objects"]["in_flight"]
    finally:
        hil.kill(proc, signal.SIGTERM)
        code = proc.wait(timeout=10.0)
        notify.close()
    t_end = time.time()
    assert code == 0, hil.stderr("controller")
    assert integrity_check(db) == "ok"
    con = sqlite3.connect(db)
    try:
        objects = con.execute("SELECT status, reason FROM objects").fetchall()
        defects = con.execute("SELECT outcome, reason, detail, time_s FROM defects").fetchall()
        kinds = {k for (k,) in con.execute("SELECT DISTINCT kind FROM events")}
        history = con.execute(
            "SELECT alarm_id, action, state FROM alarms WHERE code = 'abort' ORDER BY id"
        ).fetchall()
    finally:
        con.close()
    # nothing is left in flight after a clean stop; what was on the belt is interrupted
    assert not [o for o in objects if o[0] == "in_flight"], objects
    interrupted = [r for s, r in objects if s == "interrupted"]
    assert len(interrupted) >= in_cell >= 0, (objects, in_cell)
    assert set(interrupted) <= {"daemon_stopped"}, objects
    assert all(r in OBJECT_REASONS for s, r in objects if r), objects
    assert defects, "no defect recorded"
    for outcome, reason, _detail, t in defects:
        assert t_start <= t <= t_end, (t, t_start, t_end)  # Unix seconds
        if outcome == "treated":
            assert reason == ""
        else:
            assert reason in DEFECT_REASONS and not re.search(r"\d", reason), reason
    assert kinds <= set(EVENT_KINDS), kinds
    assert history == [
        (1009, "raised", "unack_active"),
        (1009, "acknowledged", "ack_active"),
        (1009, "cleared", "normal"),
    ]
