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

from controller.ops.control import ControlClientError, request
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
        try:
            st = request(sock, {"cmd": "status"}, timeout_s=2.0)
        except ControlClientError:  # not listening yet
            st = {}
        if st.get("ok") and cond(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"status never matched: {st}")


def produce(sock: Path, timeout_s: float = 30.0) -> None:
    """Clear, Reset, Start until the cell is in Execute (refusals while a cause persists
    are retried, as an operator would)."""
    deadline = time.monotonic() + timeout_s
    st: dict[str, Any] = {}
    while time.monotonic() < deadline:
        st = wait_status(sock, lambda st: True, 5.0)
        if st["state"] in EXECUTE:
            return
        step = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}.get(str(st["state"]))
        if step is not None:
            request(sock, {"cmd": step}, timeout_s=2.0)
        time.sleep(0.1)
    raise AssertionError(f"the cell did not reach Execute: {st}")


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
        notify.wait(r"^Stopped \(STOPPED\), production, recipe potato", 40.0)
        assert notify.ready
        # production until a few objects went through and some are on the belt (a
        # loaded machine may fault the bus meanwhile: the cell aborts, as it should;
        # then as an operator would, Clear, Reset, Start again)
        for _ in range(4):
            produce(sock)
            notify.wait(r"^Execute \((WAIT|APPROACH|PROCESS|NEXT)\), production", 5.0)
            st = wait_status(
                sock,
                lambda st: (
                    st["state"] == "ABORTED"
                    or (
                        st["objects"]["done"] + st["objects"]["uninspected"] >= 2
                        and st["objects"]["in_flight"] >= 1
                    )
                ),
                60.0,
            )
            if st["state"] in EXECUTE:
                break
        else:
            raise AssertionError(f"no production: {st}")
        m = scrape(hil)
        for status in ("triggered", "done", "uninspected", "interrupted"):
            assert ("cell_objects_total", (("status", status),)) in m, status
        for outcome in ("seen", "treated", "missed", "ignored"):
            assert ("cell_defects_total", (("outcome", outcome),)) in m, outcome
        # a fault: the operator's Abort (fault code abort) is alarm 1009
        # (what a loaded machine raised meanwhile, lost scans, is acknowledged first,
        # so that the abort's alarm is the most urgent one)
        request(sock, {"cmd": "ack", "alarm": "all"}, timeout_s=2.0)
        assert request(sock, {"cmd": "abort"}, timeout_s=2.0)["ok"]
        line = notify.wait(r"^Aborted \(ABORTED\), production, recipe potato; ALARM ", 10.0)
        alarms = request(sock, {"cmd": "alarms"}, timeout_s=2.0)
        mine = [a for a in alarms["alarms"] if a["id"] == 1009]
        assert mine and mine[0]["state"] == "unack_active", alarms
        top = alarms["alarms"][0]["id"] == 1009  # no high alarm of the machine's load
        if top:
            assert "ALARM 1009 abort (medium, active, unacknowledged)" in line, line
        m = scrape(hil)
        labels = (("code", "abort"), ("id", "1009"), ("severity", "medium"))
        assert m[("cell_alarm", (*labels, ("state", "unack_active")))] == 1.0
        assert m[("cell_alarms_active", ())] >= 1.0
        acked = request(sock, {"cmd": "ack", "alarm": "1009"}, timeout_s=2.0)
        assert acked["ok"] and acked["acknowledged"][0]["state"] == "ack_active", acked
        if top:
            notify.wait(r"ALARM 1009 abort \(medium, active, acknowledged\)", 5.0)
        refused = request(sock, {"cmd": "ack", "alarm": "1009"}, timeout_s=2.0)
        assert refused == {
            "ok": False,
            "error": "alarm 1009 abort is ack_active: nothing to acknowledge",
        }
        assert request(sock, {"cmd": "clear"}, timeout_s=2.0)["ok"]
        wait_status(sock, lambda st: st["state"] == "STOPPED", 15.0)
        notify.wait(r"^Stopped \(STOPPED\), production, recipe potato($|; ALARM (?!1009))", 5.0)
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


OPCUA_PORT = 48401


def opcua_client_script(endpoint: str, tmp: Path) -> str:
    """A plant client in the daemon's namespace: reads the PackTags at 10 Hz while it
    commands the cell as a user over Sign&Encrypt, and tries as anonymous."""
    return f"""
import asyncio, json, sys, time
from pathlib import Path
from asyncua import Client, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID
from controller.ops.opcua import NAMESPACE

EP = {endpoint!r}
TMP = Path({str(tmp)!r})

async def tag(c, *path):
    idx = await c.get_namespace_index(NAMESPACE)
    return await c.nodes.objects.get_child([f"{{idx}}:{{p}}" for p in ("potato-cell-sim", *path)])

async def main():
    out = {{"reads": []}}
    key, cert = TMP / "client-key.pem", TMP / "client-cert.der"
    await cert_gen.setup_self_signed_certificate(
        key, cert, "urn:test:client", "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH],
        {{"commonName": "test client"}})
    for _ in range(240):  # the server builds its address space for seconds
        anon = Client(EP)
        try:
            await anon.connect()
            break
        except Exception:
            await asyncio.sleep(0.5)
    try:
        state = await tag(anon, "Status", "StateCurrent")
        try:
            await state.write_value(ua.Variant(6, ua.VariantType.Int32))
            out["anonymous_write"] = "accepted"
        except ua.UaStatusCodeError as exc:
            out["anonymous_write"] = type(exc).__name__
        execute, command = await tag(anon, "Command", "Execute"), await tag(anon, "Command")
        try:
            await command.call_method(execute, ua.Variant(1, ua.VariantType.Int32))
            out["anonymous_call"] = "accepted"
        except ua.UaStatusCodeError as exc:
            out["anonymous_call"] = type(exc).__name__
    finally:
        await anon.disconnect()
    user = Client(EP)
    user.application_uri = "urn:test:client"
    user.set_user("operator")
    user.set_password("s3cret")
    await user.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key),
                            mode=ua.MessageSecurityMode.SignAndEncrypt)
    async with user:
        command, execute = await tag(user, "Command"), await tag(user, "Command", "Execute")
        tags = [await tag(user, "Status", n) for n in
                ("StateCurrent", "UnitModeCurrent", "MachSpeed", "CurMachSpeed")]
        tags += [await tag(user, "Admin", n) for n in ("ProdProcessedCount", "ProdDefectiveCount")]
        stop = asyncio.Event()

        async def poll():
            t0 = time.monotonic()
            next_t = t0
            while not stop.is_set():
                out["reads"].append(list(await user.read_values(tags)))
                next_t += 0.1
                await asyncio.sleep(max(next_t - time.monotonic(), 0.0))
            out["seconds"] = time.monotonic() - t0

        poller = asyncio.create_task(poll())
        answers = out["commands"] = []
        loop = asyncio.get_running_loop()
        while True:  # stdin read off the loop: the 10 Hz reads go on meanwhile
            number = int(await loop.run_in_executor(None, sys.stdin.readline))
            if number < 0:
                break
            ok, text = await command.call_method(execute, ua.Variant(number, ua.VariantType.Int32))
            answers.append([number, ok, text])
            print(json.dumps([number, ok, text]), flush=True)
        stop.set()
        await poller
    print(json.dumps(out), flush=True)

asyncio.run(main())
"""


def test_an_opcua_client_reads_the_packtags_and_commands_like_cellctl(
    hil: HilNamespace, tmp_path: Path
) -> None:
    from controller.ops.opcua import hash_password

    users = tmp_path / "opcua-users"
    users.write_text(f"operator:{hash_password('s3cret', rounds=1000)}\n")
    cell = relaxed_cell(tmp_path)
    text = cell.read_text().replace(
        "metrics_port: 0",
        f"metrics_port: 0\n  opcua_port: {OPCUA_PORT}\n  opcua_users: {users}",
    )
    cell.write_text(text)
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", "6", "--seed", "3", "--gap-mm", "150", "300", "--camera-dir", str(cam)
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
    client: subprocess.Popen[str] | None = None
    try:
        wait_status(sock, lambda st: st["state"] == "STOPPED", 40.0)
        endpoint = f"opc.tcp://127.0.0.1:{OPCUA_PORT}/cell-controller/"
        err = (tmp_path / "client.err").open("w")
        client = subprocess.Popen(
            ["nsenter", f"--net={hil.netns}", "--", PYTHON, "-c",
             opcua_client_script(endpoint, tmp_path)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
            text=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        )  # fmt: skip
        assert client.stdin is not None and client.stdout is not None

        def send(number: int) -> list[Any]:
            assert client is not None and client.stdin and client.stdout
            client.stdin.write(f"{number}\n")
            client.stdin.flush()
            line = client.stdout.readline()
            assert line, (tmp_path / "client.err").read_text()
            answer: list[Any] = json.loads(line)
            return answer

        # Start while Stopped: refused with the words cellctl gets
        refused = request(sock, {"cmd": "start"}, timeout_s=2.0)
        assert not refused["ok"]
        assert send(2) == [2, False, refused["error"]]

        def to_execute() -> None:
            """As an operator at the SCADA: Clear, Reset, Start over OPC UA until the
            cell is in Execute (a loaded machine may fault the bus: the cell aborts and
            this is how a plant gets it going again)."""
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                state = request(sock, {"cmd": "status"}, timeout_s=2.0).get("state")
                if state in EXECUTE:
                    return
                number = {"ABORTED": 9, "STOPPED": 1, "IDLE": 2, "HELD": 5}.get(str(state))
                if number is not None:
                    answer = send(number)
                    cellctl_like = request(sock, {"cmd": "status"}, timeout_s=2.0)
                    assert answer[1] or answer[2], (answer, cellctl_like)
                time.sleep(0.3)
            raise AssertionError("the cell did not reach Execute")

        def produced(st: dict[str, Any]) -> bool:
            return st["state"] in EXECUTE or st["state"] == "ABORTED"

        to_execute()
        for _ in range(3):
            st = wait_status(sock, lambda st: st["objects"]["triggered"] >= 2 or
                             st["state"] == "ABORTED", 60.0)  # fmt: skip
            if st["state"] in EXECUTE:
                break
            to_execute()
        assert send(4)[1] is True  # Hold
        wait_status(sock, lambda st: st["state"] in ("HELD", "ABORTED"), 15.0)
        time.sleep(0.5)  # held a moment, long enough for the 10 Hz reads to see it
        to_execute()  # Unhold (and what a fault needs)
        for _ in range(3):
            st = wait_status(
                sock,
                lambda st: (
                    (st["objects"]["triggered"] >= 6 and st["objects"]["in_flight"] == 0)
                    or st["state"] == "ABORTED"
                ),
                90.0,
            )
            if st["state"] != "ABORTED":
                break
            to_execute()
        assert send(3)[1] is True  # Stop
        final = wait_status(sock, lambda st: st["state"] == "STOPPED", 15.0)
        time.sleep(0.5)  # a last read at 10 Hz after the counters settled
        client.stdin.write("-1\n")
        client.stdin.flush()
        result = json.loads(client.stdout.readline())
        assert client.wait(timeout=10.0) == 0
    finally:
        if client is not None and client.poll() is None:
            client.kill()
        hil.kill(proc, signal.SIGTERM)
        code = proc.wait(timeout=10.0)
    assert code == 0, hil.stderr("controller")
    assert result["anonymous_write"] == "BadUserAccessDenied", result
    assert result["anonymous_call"] == "BadUserAccessDenied", result
    reads = result["reads"]
    assert len(reads) >= 0.8 * 10 * result["seconds"], (len(reads), result["seconds"])  # 10 Hz
    states = {r[0] for r in reads}
    assert {2, 4, 6, 11} <= states, states  # Stopped, Idle, Execute, Held seen
    seen_names = [a for a in result["commands"] if a[1]]
    assert {1, 2, 4, 5, 3} <= {a[0] for a in seen_names}, result["commands"]
    last = reads[-1]
    assert last[0] == 2 and last[1] == 1  # Stopped, production
    assert last[2] == pytest.approx(final["belt"]["set_mm_s"])
    con = sqlite3.connect(db)
    try:
        processed = con.execute(
            "SELECT count(*) FROM objects WHERE status IN ('done', 'uninspected')"
        ).fetchone()[0]
        defective = con.execute(
            "SELECT count(*) FROM objects WHERE status = 'uninspected' OR"
            " (status = 'done' AND defects_missed > 0)"
        ).fetchone()[0]
    finally:
        con.close()
    assert (last[4], last[5]) == (processed, defective), (last, processed, defective)
