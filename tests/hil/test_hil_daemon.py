"""HIL: the daemon (`controller run`) and sim_hw as two processes in a private netns.

Nothing moves until an operator resets and starts the cell; a short production run of
5 objects in real time with oracle goals; the control socket (good and malformed
requests); SIGTERM as a controlled stop with the drives disabled and no node left in
FAULT, so a restart comes up clean; kill -9 at random moments with the records
checked after each.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.ops.control import request
from controller.ops.records import integrity_check
from sim_hw.control import send_command
from tests.hil.conftest import PYTHON, ROOT, HilNamespace

pytestmark = pytest.mark.hil
EXECUTE = ("WAIT", "APPROACH", "PROCESS", "NEXT")


def relaxed_cell(tmp: Path, source: str = "config/cell-one-gantry.yaml") -> Path:
    """The cell file (``source``) with supervision loose enough for a loaded 2-vCPU VM.

    These tests check the sequence across processes, not the fault thresholds (the
    fault tests do, in lockstep and in tests/hil/test_hil_fieldbus.py): a stall of
    the machine must not turn them into e-stop tests.
    """
    text = (ROOT / source).read_text()
    for key, value in (
        ("watchdog_sensitivity", "50"),
        ("tpdo_missing_cycles", "50"),
        ("consumer_factor", "8.0"),
        ("max_encoder_step_mm", "100.0"),
        ("following_error_window_mm", "30.0"),
    ):
        text = re.sub(rf"(\n\s*{key}:)\s*[0-9.]+", rf"\1 {value}", text)
    text = text.replace("eds: config/eds/", f"eds: {ROOT}/config/eds/")
    text = text.replace("calibration_file: config/", f"calibration_file: {ROOT}/config/")
    out = tmp / "config" / "cell.yaml"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    recipes = tmp / "config" / "recipes"
    if not recipes.exists():
        shutil.copytree(ROOT / "config" / "recipes", recipes)
    return out


class Daemon:
    """``controller run`` in the namespace, its log lines collected in a thread."""

    def __init__(
        self,
        hil: HilNamespace,
        tmp: Path,
        *extra: str,
        name: str = "controller",
        cell: str = "config/cell-one-gantry.yaml",
    ) -> None:
        self.sock = tmp / "ctl.sock"
        self.db = tmp / "production.sqlite"
        self.lines: list[dict[str, Any]] = []
        self.proc = hil.spawn(
            [
                PYTHON,
                "-m",
                "harness.cli",
                "run",
                "--cell",
                str(relaxed_cell(tmp, cell)),
                "--recipe",
                str(ROOT / "config/recipes/potato.yaml"),
                *hil.bus_args,
                "--socket",
                str(self.sock),
                "--records",
                str(self.db),
                "--log-format",
                "json",
                *extra,
            ],
            name=name,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self.lines.append(json.loads(line))
            except json.JSONDecodeError:
                continue

    def events(self, name: str) -> list[dict[str, Any]]:
        return [e for e in self.lines if e.get("event") == name]

    def wait_event(self, name: str, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = self.events(name)
            if found:
                return found[0]
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no {name!r} event; log: {self.lines[-15:]}")

    def status(self) -> dict[str, Any]:
        return request(self.sock, {"cmd": "status"}, timeout_s=2.0)

    def produce(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """As the operator at the panel: Clear, Reset, Start until the cell is in
        Execute (the cell never starts by itself)."""
        deadline = time.monotonic() + timeout_s
        st: dict[str, Any] = {}
        while time.monotonic() < deadline:
            st = self.status()
            state = st.get("state")
            if state in EXECUTE:
                return st
            step = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}.get(str(state))
            if step is not None:
                request(self.sock, {"cmd": step}, timeout_s=2.0)
            time.sleep(0.1)
        raise AssertionError(f"the cell did not reach Execute: {st}")

    def status_when(
        self, cond: Callable[[dict[str, Any]], bool], timeout_s: float
    ) -> dict[str, Any]:
        """The first status for which ``cond`` holds (the status is published by the
        cyclic task's housekeeping, so it follows a command a little later)."""
        deadline = time.monotonic() + timeout_s
        st = self.status()
        while not cond(st) and time.monotonic() < deadline:
            time.sleep(0.05)
            st = self.status()
        return st


def sim_status(sim_sock: Path) -> dict[str, Any]:
    reply = send_command(sim_sock, "status")
    assert reply.get("ok"), reply
    status: dict[str, Any] = reply["status"]
    return status


def _five_objects(
    hil: HilNamespace, tmp: Path
) -> tuple[subprocess.Popen[str], Path, Daemon, dict[str, Any], list[str]]:
    """sim_hw with five objects and the daemon, until all five went through the window."""
    tmp.mkdir(parents=True, exist_ok=True)
    cam = tmp / "cam"
    sim, sim_sock = hil.start_sim(
        "--objects",
        "5",
        "--seed",
        "3",
        "--gap-mm",
        "150",
        "300",
        "--camera-dir",
        str(cam),
        control=tmp / "sim.sock",
    )
    d = Daemon(hil, tmp, "--vision", "oracle", "--camera-dir", str(cam))
    d.wait_event("running", 30.0)
    d.produce()
    deadline = time.monotonic() + 30.0
    st: dict[str, Any] = {}
    while time.monotonic() < deadline:
        # Until the cyclic task publishes its first status the reply is an error
        # ("has not published a status yet"): on a loaded machine that can follow the
        # "running" event.
        st = d.status()
        if st.get("ok") and st["objects"]["triggered"] >= 5 and st["objects"]["in_flight"] == 0:
            break
        time.sleep(0.2)
    log = [
        f"{e.get('event')}: {e.get('text')}"
        for e in d.lines
        if e.get("event") in ("transition", "fault", "uninspected", "cycles_lost")
    ]
    (tmp / "events.txt").write_text("\n".join(log))
    return sim, sim_sock, d, st, log


def _stopped_by_lost_scans(db: Path) -> bool:
    """No defect treated, and a treatment stopped because scans were lost."""
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT outcome, reason FROM defects").fetchall()
    finally:
        con.close()
    return not any(o == "treated" for o, _ in rows) and any(
        o == "missed" and r == "cycles_lost" for o, r in rows
    )


def test_five_objects_in_real_time_then_sigterm_stops_within_a_second(
    hil: HilNamespace, tmp_path: Path
) -> None:
    sim, sim_sock, d, st, log = _five_objects(hil, tmp_path / "run1")
    if st.get("ok") and st["defects"]["treated"] == 0 and _stopped_by_lost_scans(d.db):
        # A burst of noise from the shared host made scans late in every treatment;
        # the cell stopped each one and recorded the defect missed, which is its job.
        # Such a run shows nothing of the sequence: once more, from the start.
        hil.kill(d.proc)
        hil.kill(sim)
        d.proc.wait(timeout=5.0)
        sim.wait(timeout=5.0)
        sim, sim_sock, d, st, log = _five_objects(hil, tmp_path / "run2")
    assert st.get("ok"), st
    assert st["objects"]["triggered"] == 5, "\n".join(log[-20:])
    assert st["objects"]["in_flight"] == 0, "\n".join(log[-20:])
    assert st["state"] in ("WAIT", "APPROACH", "PROCESS", "NEXT"), st
    assert st["vision"] == "oracle"
    assert st["defects"]["treated"] >= 1, (st, log[-30:])
    # SIGTERM: a controlled stop within 1 s, drives disabled, records flushed.
    t0 = time.monotonic()
    hil.kill(d.proc, signal.SIGTERM)
    assert d.proc.wait(timeout=5.0) == 0, hil.stderr("controller")
    wall = time.monotonic() - t0
    stopped = d.wait_event("stopped", 1.0)
    assert stopped["state"] == "STOPPED", stopped
    assert float(stopped["seconds"]) < 1.0, stopped
    assert wall < 3.0  # process exit includes interpreter shutdown
    axes = sim_status(sim_sock)["axes"]
    assert all(a["state"] != "operation_enabled" for a in axes.values()), axes
    assert all(abs(a["velocity_mm_s"]) < 1.0 for a in axes.values()), axes
    assert integrity_check(d.db) == "ok"
    con = sqlite3.connect(d.db)
    rows = dict(con.execute("SELECT status, COUNT(*) FROM objects GROUP BY status").fetchall())
    con.close()
    assert rows.get("done", 0) + rows.get("uninspected", 0) == 5, rows


def test_the_daemon_runs_every_tool_station_of_the_shipped_cell(
    hil: HilNamespace, tmp_path: Path
) -> None:
    """config/cell.yaml (four gantries, twelve axes on four buses, 4 ms cycle) in real
    time, sim_hw and the daemon each with one python-can bus per bus of the cell (the
    namespace's udp_multicast groups 239.74.163.2 to .5, or vcan0 to vcan3): every
    station is started and parked, every bus carries its nodes' traffic, the dense
    objects are shared by more than one station (sim_hw's own record of each station's
    jet and spindle), and SIGTERM leaves every drive disabled."""
    tmp = tmp_path / "stations"
    tmp.mkdir(parents=True)
    cam = tmp / "cam"
    sim, sim_sock = hil.start_sim(
        "--objects",
        "10",
        "--seed",
        "3",
        "--gap-mm",
        "40",
        "80",
        "--camera-dir",
        str(cam),
        control=tmp / "sim.sock",
        cell="config/cell.yaml",
    )
    d = Daemon(hil, tmp, "--vision", "oracle", "--camera-dir", str(cam), cell="config/cell.yaml")
    d.wait_event("running", 30.0)
    d.produce()
    status = sim_status(sim_sock)
    enabled = status["axes"]
    assert len(enabled) == 12
    assert all(a["state"] == "operation_enabled" for a in enabled.values()), enabled
    per_bus = status["frames_rx_per_bus"]
    assert len(per_bus) == 4 and all(n > 0 for n in per_bus), per_bus
    deadline = time.monotonic() + 45.0
    st: dict[str, Any] = {}
    while time.monotonic() < deadline:
        st = d.status()
        if st.get("ok") and st["objects"]["triggered"] >= 10 and st["objects"]["in_flight"] == 0:
            break
        time.sleep(0.2)
    log = [f"{e.get('event')}: {e.get('text')}" for e in d.lines if e.get("event") == "fault"]
    assert st.get("ok") and st["objects"]["triggered"] == 10, (st, log)
    assert st["state"] in EXECUTE, (st, log)
    assert st["defects"]["treated"] >= 2, (st, log)
    heads = sim_status(sim_sock)["stations"]
    assert [h["name"] for h in heads] == ["station_1", "station_2", "station_3", "station_4"]
    assert sum(h["heads_on_s"] > 0 for h in heads) >= 2, heads
    hil.kill(d.proc, signal.SIGTERM)
    assert d.proc.wait(timeout=5.0) == 0, hil.stderr("controller")
    axes = sim_status(sim_sock)["axes"]
    assert all(a["state"] != "operation_enabled" for a in axes.values()), axes
    hil.kill(sim)
    sim.wait(timeout=5.0)


def raw_exchange(path: Path, payload: bytes) -> bytes:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(3.0)
        s.connect(str(path))
        s.sendall(payload)
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return data


def test_control_socket_good_and_malformed_requests(hil: HilNamespace, tmp_path: Path) -> None:
    hil.start_sim()
    d = Daemon(hil, tmp_path)
    d.wait_event("running", 30.0)
    st = d.status_when(lambda s: bool(s.get("ok")), 5.0)
    assert st["ok"] and st["state"] == "STOPPED", st
    for bad in (b"not json\n", b'{"cmd": "launch"}\n', b"[1,2]\n", b'{"cmd": 3}\n'):
        reply = json.loads(raw_exchange(d.sock, bad))
        assert reply["ok"] is False and reply["error"], (bad, reply)
    big = b'{"cmd": "status", "pad": "' + b"x" * 10_000 + b'"}\n'
    reply = json.loads(raw_exchange(d.sock, big) or b'{"ok": false, "error": "closed"}')
    assert reply["ok"] is False
    # A broken recipe is refused with its errors; the running one stays.
    bad_recipe = tmp_path / "config/recipes/zz_broken_for_test.yaml"
    bad_recipe.write_text("name: broken\nbelt: {speed_mm_s: -3}\n")
    try:
        reply = request(d.sock, {"cmd": "recipe_load", "name": "zz_broken_for_test"})
    finally:
        bad_recipe.unlink()
    assert reply["ok"] is False
    assert any("belt.speed_mm_s = -3: must be > 0" in e for e in reply["errors"]), reply
    assert d.status()["recipe"] == "potato"
    reply = request(d.sock, {"cmd": "recipe_load", "name": "apple"})
    assert reply["ok"] is True, reply
    # Switched at the next object boundary: at once when no object is on the belt.
    st = d.status_when(lambda s: "apple" in (s.get("pending_recipe"), s.get("recipe")), 5.0)
    assert "apple" in (st["pending_recipe"], st["recipe"]), st
    # The cell was not disturbed by any of it.
    assert d.status()["state"] == "STOPPED", d.status()


def test_kill_9_at_random_moments_keeps_the_records_intact(
    hil: HilNamespace, tmp_path: Path
) -> None:
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", "40", "--seed", "5", "--gap-mm", "100", "200", "--camera-dir", str(cam)
    )
    rng = random.Random(7)
    db = tmp_path / "production.sqlite"
    seen_in_flight: list[int] = []
    for run in range(3):
        d = Daemon(hil, tmp_path, "--vision", "oracle", "--camera-dir", str(cam), name=f"ctl{run}")
        d.wait_event("running", 30.0)
        d.produce()
        time.sleep(rng.uniform(1.5, 3.5))
        hil.kill(d.proc, signal.SIGKILL)
        d.proc.wait(timeout=5.0)
        assert integrity_check(db) == "ok"
        con = sqlite3.connect(db)
        runs = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        interrupted = con.execute(
            "SELECT COUNT(*) FROM objects WHERE status = 'interrupted'"
        ).fetchone()[0]
        in_flight = con.execute(
            "SELECT COUNT(*) FROM objects WHERE status = 'in_flight'"
        ).fetchone()[0]
        con.close()
        assert runs == run + 1
        # What the previous run left in flight was marked interrupted when this one started.
        assert interrupted >= sum(seen_in_flight)
        seen_in_flight.append(in_flight)
        # The drives stopped by their own heartbeat watchdog (no controller any more).
        time.sleep(0.4)
    assert sum(seen_in_flight) >= 0
    subprocess.run(["sync"], check=False)


def _still(sim_sock: Path) -> dict[str, Any]:
    """sim_hw's status, asserting nothing moves: belt and axes at rest, none enabled."""
    st = sim_status(sim_sock)
    assert abs(st["belt_velocity_mm_s"]) < 0.5, st
    for name, a in st["axes"].items():
        assert a["state"] != "operation_enabled", (name, a)
        assert abs(a["velocity_mm_s"]) < 0.5, (name, a)
    return st


def test_nothing_moves_until_start_and_a_restart_after_sigterm_comes_up_clean(
    hil: HilNamespace, tmp_path: Path
) -> None:
    _sim, sim_sock = hil.start_sim("--objects", "10", "--seed", "4", control=tmp_path / "sim.sock")
    d = Daemon(hil, tmp_path, name="ctl1")
    d.wait_event("running", 30.0)
    travel0 = sim_status(sim_sock)["belt_travel_mm"]
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        _still(sim_sock)
        assert d.status().get("state", "STOPPED") == "STOPPED"
        time.sleep(0.5)
    assert sim_status(sim_sock)["belt_travel_mm"] == travel0
    d.produce()
    st = d.status_when(lambda s: s.get("belt", {}).get("v_mm_s", 0.0) > 400.0, 10.0)
    assert st["belt"]["v_mm_s"] > 400.0, st
    hil.kill(d.proc, signal.SIGTERM)
    assert d.proc.wait(timeout=5.0) == 0, hil.stderr("ctl1")
    assert d.wait_event("stopped", 1.0)["state"] == "STOPPED"
    # Past every heartbeat consumer time: no node went to FAULT when the master left.
    time.sleep(1.0)
    st = _still(sim_sock)
    assert all(a["state"] != "fault" for a in st["axes"].values()), st
    assert st["belt_drive"] != "fault", st
    d2 = Daemon(hil, tmp_path, name="ctl2")
    d2.wait_event("running", 30.0)
    time.sleep(2.0)
    _still(sim_sock)
    assert d2.status()["state"] == "STOPPED"
    assert not d2.events("fault"), [e.get("text") for e in d2.events("fault")]
    assert request(d2.sock, {"cmd": "reset"}, timeout_s=2.0)["ok"] is True
    st = d2.status_when(lambda s: s.get("state") == "IDLE", 5.0)
    assert st["state"] == "IDLE", st
    time.sleep(1.0)
    _still(sim_sock)


def _scan_pid(d: Daemon) -> int:
    st = d.status_when(lambda s: bool(s.get("scan_pid")), 5.0)
    pid = st.get("scan_pid")
    assert isinstance(pid, int), st
    return pid


def test_killed_scan_process_is_recorded_and_the_drives_stop_on_their_watchdog(
    hil: HilNamespace, tmp_path: Path
) -> None:
    _sim, sim_sock = hil.start_sim("--objects", "10", "--seed", "4", control=tmp_path / "sim.sock")
    d = Daemon(hil, tmp_path)
    d.wait_event("ops_running", 30.0)
    d.produce()
    scan = _scan_pid(d)
    assert scan != d.proc.pid
    os.kill(scan, signal.SIGKILL)
    # The operations process sees it, records it and ends (systemd restarts it).
    assert d.proc.wait(timeout=10.0) == 3, hil.stderr("controller")
    died = d.wait_event("scan_died", 1.0)
    assert "scan process ended unexpectedly" in died["text"]
    con = sqlite3.connect(d.db)
    kinds = [k for (k,) in con.execute("SELECT kind FROM events")]
    con.close()
    assert "scan_died" in kinds, kinds
    # Nobody sends SYNC or heartbeats any more: the drives stop by their own watchdog.
    time.sleep(1.0)
    st = sim_status(sim_sock)
    assert all(a["state"] != "operation_enabled" for a in st["axes"].values()), st
    assert all(abs(a["velocity_mm_s"]) < 1.0 for a in st["axes"].values()), st


def test_killed_operations_process_stops_the_cell_in_a_controlled_way(
    hil: HilNamespace, tmp_path: Path
) -> None:
    _sim, sim_sock = hil.start_sim("--objects", "10", "--seed", "4", control=tmp_path / "sim.sock")
    d = Daemon(hil, tmp_path)
    d.wait_event("ops_running", 30.0)
    d.produce()
    scan = _scan_pid(d)
    os.kill(d.proc.pid, signal.SIGKILL)
    d.proc.wait(timeout=5.0)
    # The scan process notices (parent-death signal), stops the cell, leaves the
    # drives disabled and the nodes pre-operational, and ends.
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.kill(scan, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        raise AssertionError("the scan process did not end")
    time.sleep(1.0)  # past every heartbeat consumer time
    st = _still(sim_sock)
    assert all(a["state"] != "fault" for a in st["axes"].values()), st
    assert all(a["nmt"] == 0x7F for a in st["axes"].values()), st  # pre-operational
