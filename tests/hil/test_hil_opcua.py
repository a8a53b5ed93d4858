"""HIL: a plant's OPC UA client (a real asyncua client, its own process) reads the
PackTags at 10 Hz and commands a 60-object run of the daemon with sim_hw by PackML's
handshake (CntrlCmd, MachSpeed, Parameter, then CmdChangeRequest): Start, Hold,
Unhold, Stop, Reset and a belt speed change are acted on as cellctl's are, refused
with cellctl's words where cellctl refuses; anonymous writes and calls and a wrong
password are refused, the refused login is recorded; at the end the counters equal
the records and the OEE terms follow from them. (The scan's lost cycles with and
without the client are a benchmark: ``controller bench opcua``.)"""

from __future__ import annotations

import io
import json
import re
import signal
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.ops import cellctl
from controller.ops.control import ControlClientError, request
from controller.ops.opcua import hash_password
from harness.bench.opcua_client import TAGS
from tests.hil.conftest import PYTHON, ROOT, HilNamespace
from tests.hil.test_hil_daemon import EXECUTE, relaxed_cell

pytestmark = pytest.mark.hil
OPCUA_PORT = 48403
OBJECTS = 60
CELL_NAME = "potato-cell-sim"
COL = {".".join(t): i + 1 for i, t in enumerate(TAGS)}  # reads: [t_s, values...]


def wait_status(sock: Path, cond: Callable[[dict[str, Any]], bool], timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    st: dict[str, Any] = {}
    while time.monotonic() < deadline:
        try:
            st = request(sock, {"cmd": "status"}, timeout_s=2.0)
        except ControlClientError:
            st = {}
        if st.get("ok") and cond(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"status never matched: {st}")


def run_cellctl(sock: Path, *argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = cellctl.main(["--socket", str(sock), *argv], out, err)
    return code, out.getvalue(), err.getvalue()


def same_words(text: str) -> str:
    """A refusal with the Execute substate it names made generic (the cell moves
    between WAIT, APPROACH, ... from one request to the next)."""
    return re.sub(r"\b(WAIT|APPROACH|PROCESS|NEXT)\b", "EXECUTE", text)


class Plant:
    """The client process: one JSON command line in, one answer line out."""

    def __init__(self, hil: HilNamespace, tmp: Path) -> None:
        password = tmp / "plant-password"
        password.write_text("s3cret\n")
        self.err = (tmp / "client.err").open("w")
        self.proc = subprocess.Popen(
            ["nsenter", f"--net={hil.netns}", "--", PYTHON, "-m", "harness.bench.opcua_client",
             "--endpoint", f"opc.tcp://127.0.0.1:{OPCUA_PORT}/cell-controller/",
             "--work", str(tmp), "--cell", CELL_NAME, "--user", "operator",
             "--password-file", str(password), "--probe"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.err, text=True,
            cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        )  # fmt: skip
        self.tmp = tmp
        self.probe = self.line()["probe"]
        assert self.line() == {"reading": True}

    def line(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        text = self.proc.stdout.readline()
        assert text, (self.tmp / "client.err").read_text()[-3000:]
        out: dict[str, Any] = json.loads(text)
        return out

    def ask(self, **cmd: Any) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        answer: str = self.line()["answer"]
        return answer

    def end(self) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write('{"end": true}\n')
        self.proc.stdin.flush()
        result = self.line()
        assert self.proc.wait(timeout=20.0) == 0
        return result


def test_a_plant_client_reads_the_packtags_and_commands_like_cellctl(
    hil: HilNamespace, tmp_path: Path
) -> None:
    users = tmp_path / "opcua-users"
    users.write_text(f"operator:{hash_password('s3cret', rounds=1000)}\n")
    cell = relaxed_cell(tmp_path)
    cell.write_text(
        cell.read_text().replace(
            "metrics_port: 0",
            f"metrics_port: 0\n  opcua_port: {OPCUA_PORT}\n  opcua_users: {users}\n"
            f"  opcua_pki_dir: {tmp_path / 'pki'}",
        )
    )
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", str(OBJECTS), "--seed", "5", "--gap-mm", "150", "300",
        "--camera-dir", str(cam),
    )  # fmt: skip
    sock, db = tmp_path / "ctl.sock", tmp_path / "production.sqlite"
    proc = hil.spawn(
        [
            PYTHON, "-m", "harness.cli", "run", "--cell", str(cell),
            "--recipe", str(ROOT / "config/recipes/potato.yaml"), *hil.bus_args,
            "--socket", str(sock), "--records", str(db), "--log-format", "json",
            "--vision", "oracle", "--camera-dir", str(cam),
        ],
        name="controller",
    )  # fmt: skip
    threading.Thread(target=lambda: proc.stdout and proc.stdout.read(), daemon=True).start()
    plant: Plant | None = None
    refusals: list[tuple[str, str]] = []
    held = False

    def both_refuse(opc: dict[str, Any], *argv: str) -> None:
        """The same command by OPC UA and by cellctl, in the same state: both refused
        with the same reason."""
        assert plant is not None
        answer = plant.ask(**opc)
        code, _, err = run_cellctl(sock, *argv)
        assert code == cellctl.EXIT_REFUSED, (argv, err)
        words = err.strip().removeprefix(f"cellctl: {argv[0]}: ")
        assert same_words(answer) == same_words(f"refused: {words}"), (answer, err)
        refusals.append((answer, words))

    def to_execute() -> None:
        """As an operator at the SCADA: Clear, Reset, Start over OPC UA until the cell
        is in Execute (a loaded machine may fault the bus: the cell aborts and this is
        how a plant gets it going again)."""
        assert plant is not None
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            state = str(wait_status(sock, lambda st: True, 5.0)["state"])
            if state in EXECUTE:
                return
            number = {"ABORTED": 9, "STOPPED": 1, "IDLE": 2, "HELD": 5}.get(state)
            if number is not None:
                plant.ask(cntrl=number)
            time.sleep(0.3)
        raise AssertionError("the cell did not reach Execute")

    def produce_until(cond: Callable[[dict[str, Any]], bool], timeout_s: float) -> None:
        for _ in range(4):
            st = wait_status(sock, lambda st: cond(st) or st["state"] == "ABORTED", timeout_s)
            if st["state"] != "ABORTED":
                return
            to_execute()
        raise AssertionError("the cell kept aborting")

    def acted(answer: str) -> bool:
        """A command the cell took (``ok: STATE``), or refused only because a fault of
        the loaded machine aborted the cell meanwhile (then False: recover)."""
        if answer.startswith("ok: "):
            return True
        assert "ABORT" in answer, answer
        return False

    try:
        wait_status(sock, lambda st: st["state"] == "STOPPED", 40.0)
        plant = Plant(hil, tmp_path)
        # Stopped: Start refused by both; Reset by OPC UA makes it Idle
        both_refuse({"cntrl": 2}, "start")
        both_refuse({"speed": 900}, "speed", "900")
        answer = plant.ask(cntrl=1)
        assert answer == "ok: STOPPED" or not acted(answer)  # taken; Resetting follows
        st = wait_status(sock, lambda st: st["state"] in ("IDLE", "ABORTED"), 15.0)
        if st["state"] == "IDLE":
            both_refuse({"cntrl": 1}, "reset")
        # a new belt speed, then Start
        assert plant.ask(speed=400).startswith("ok: MachSpeed 400 mm/s (")
        st = wait_status(sock, lambda st: st["belt"]["set_mm_s"] == 400.0, 5.0)
        assert st["belt"]["range_mm_s"] == [200.0, 500.0]
        to_execute()  # Start over OPC UA (and what a fault of the loaded machine needs)
        both_refuse({"cntrl": 2}, "start")
        both_refuse({"cntrl": 5}, "unhold")
        produce_until(lambda st: st["objects"]["triggered"] >= OBJECTS // 3, 90.0)
        # Hold and Unhold
        if acted(plant.ask(cntrl=4)):
            st = wait_status(sock, lambda st: st["state"] in ("HELD", "ABORTED"), 20.0)
            held = st["state"] == "HELD"
            if held:
                both_refuse({"cntrl": 4}, "hold")
                time.sleep(0.5)  # held long enough for the 10 Hz reads to see it
        to_execute()  # Unhold (and what a fault needs)
        # the speed back to the recipe's by the Parameter array (ID 1)
        assert plant.ask(parameter=[1, 500]).startswith("ok: MachSpeed 500 mm/s")
        produce_until(
            lambda st: st["objects"]["triggered"] >= OBJECTS and st["objects"]["in_flight"] == 0,
            150.0,
        )
        for _ in range(3):
            if acted(plant.ask(cntrl=3)):  # Stop
                break
            to_execute()
        final = wait_status(sock, lambda st: st["state"] == "STOPPED", 20.0)
        code, out, _ = run_cellctl(sock, "stop")  # stopping a stopped cell: fine for both
        assert code == 0 and out.split() == ["state:", "STOPPED"]
        assert plant.ask(cntrl=3) == "ok: STOPPED"
        time.sleep(1.0)  # the last reads after the counters settled
        result = plant.end()
    finally:
        if plant is not None and plant.proc.poll() is None:
            plant.proc.kill()
        hil.kill(proc, signal.SIGTERM)
        code = proc.wait(timeout=15.0)
    assert code == 0, hil.stderr("controller")[-3000:]

    # security: anonymous clients read only; a wrong password is refused and recorded
    assert plant.probe == {
        "anonymous_write_status": "BadUserAccessDenied",
        "anonymous_write_command": "BadUserAccessDenied",
        "anonymous_call": "BadUserAccessDenied",
        "wrong_password": "BadUserAccessDenied",
    }
    con = sqlite3.connect(db)
    try:
        login = con.execute("SELECT text FROM events WHERE kind = 'opcua_login_refused'")
        assert [r[0] for r in login] == ["OPC UA login refused for user 'operator'"]
        processed, defective = con.execute(
            "SELECT count(*), coalesce(sum(status = 'uninspected' OR defects_missed > 0), 0)"
            " FROM objects WHERE status IN ('done', 'uninspected')"
        ).fetchone()
        per_class = {
            (c, o): n
            for c, o, n in con.execute("SELECT class, outcome, count(*) FROM defects GROUP BY 1, 2")
        }
        diverted = con.execute("SELECT count(*) FROM events WHERE kind = 'diverted'").fetchone()[0]
        by_opcua = [
            r[0]
            for r in con.execute("SELECT text FROM events WHERE kind = 'command' ORDER BY id")
            if "@opcua" in r[0]
        ]
    finally:
        con.close()

    reads = result["reads"]
    last = reads[-1]

    def tag(row: list[Any], name: str) -> Any:
        return row[COL[name]]

    # the states the commands led to, seen by the 10 Hz reads
    states = {tag(r, "Status.StateCurrent") for r in reads}
    assert {2, 6} <= states, states  # Stopped, Execute (Idle is short, and may be missed)
    assert 11 in states or not held, states  # Held (unless a fault aborted the hold)
    speeds = [tag(r, "Status.MachSpeed") for r in reads]
    assert 400.0 in speeds and speeds[-1] == 500.0
    measured = [tag(r, "Status.CurMachSpeed") for r in reads]
    assert any(abs(v - 400.0) < 10.0 for v in measured)  # the belt ran at the new setpoint
    params = tag(last, "Status.Parameter")
    assert params[0] == [1, "BeltSpeedSetpoint", "mm/s", 500.0]
    assert params[2:] == [[3, "BeltSpeedMin", "mm/s", 200.0], [4, "BeltSpeedMax", "mm/s", 500.0]]
    # the counters equal the records
    assert tag(last, "Status.StateCurrent") == 2 and tag(last, "Status.UnitModeCurrent") == 1
    assert processed >= OBJECTS // 2  # (objects in the cell at an abort may be left)
    assert (tag(last, "Admin.ProdProcessedCount"), tag(last, "Admin.ProdDefectiveCount")) == (
        processed,
        defective,
    )
    assert tag(last, "Admin.ProdDivertedCount") == diverted
    names = tag(last, "Admin.DefectClass.Name")
    for outcome in ("treated", "missed", "ignored"):
        got = dict(zip(names, tag(last, f"Admin.DefectClass.{outcome.capitalize()}"), strict=True))
        want = {c: n for (c, o), n in per_class.items() if o == outcome}
        assert {c: n for c, n in got.items() if n} == want, outcome
    treated = sum(n for (_, o), n in per_class.items() if o == "treated")
    assert tag(last, "Admin.DefectsTreated") == treated
    # OEE: nothing to divide by before the start; the terms move as the cell produces
    assert tag(reads[0], "Admin.OEE.Availability") is None
    availability = [tag(r, "Admin.OEE.Availability") for r in reads]
    assert len({a for a in availability if a is not None}) > 3
    a, p, q = (tag(last, f"Admin.OEE.{n}") for n in ("Availability", "Performance", "Quality"))
    assert 0.0 < a <= 1.0 and 0.0 < p <= 1.0
    assert q == pytest.approx((processed - defective) / processed, abs=1e-4)
    assert tag(last, "Admin.OEE.OEE") == pytest.approx(a * p * q, abs=1e-3)
    assert final["oee"]["processed"] == processed
    assert len(refusals) >= 6
    # each command of the plant is recorded with its user and outcome
    assert "reset by operator@opcua: accepted" in by_opcua
    assert "speed by operator@opcua: accepted" in by_opcua
    assert any(t.startswith("start by operator@opcua: refused: ") for t in by_opcua)
