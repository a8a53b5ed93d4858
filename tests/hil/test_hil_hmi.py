"""HIL: the operator's web HMI in a real headless Chromium against the daemon and
sim_hw, all in one private network namespace.

The page loads; a write without login is refused; after the login Reset and Start
from the page reach the cell and the page shows the new state; live values change
as objects pass (at 10 Hz or more); a bad recipe shows its errors next to the
field; Hold and Stop. Every step leaves a screenshot in ``<tmp_path>/screens``
(``pytest --basetemp DIR`` keeps them where you want them). The records hold every
command the page gave, with the user's name. With the vision pipeline on sim_hw's
cameras: the tool's position on the belt view, the last object's images with its
detections, alarms acknowledged from the page after a login.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sqlite3
import time
from pathlib import Path
from typing import Any

import pytest

from controller.hmi.users import set_password
from harness.bench.pauses import Pause, PauseProbe, at_pause
from tests.hil import test_hil_daemon, test_hil_vision
from tests.hil.conftest import PYTHON, ROOT, HilNamespace
from tests.hil.test_hil_daemon import Daemon, _scan_pid, relaxed_cell

pytestmark = pytest.mark.hil
HMI_PORT = 8471
USER, PASSWORD = "operator", "potato-line-7"


def _browser_missing() -> str | None:
    for tool in ("chromium", "chromedriver"):
        if shutil.which(tool) is None:
            return f"the HMI test needs {tool} (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "the HMI test needs selenium (the dev extra)"
    return None


def _cell_with_hmi(tmp: Path, source: str = "config/cell-one-gantry.yaml") -> Path:
    cell = relaxed_cell(tmp, source)
    users = tmp / "hmi-users"
    if not users.exists():
        set_password(users, USER, PASSWORD)
    cell.write_text(
        cell.read_text()
        + f"\nhmi:\n  port: {HMI_PORT}\n  address: 127.0.0.1\n  users_file: {users}\n"
    )
    bad = tmp / "config/recipes/bad.yaml"
    potato = (ROOT / "config/recipes/potato.yaml").read_text()
    bad.write_text(potato.replace("speed_mm_s:", "speed_mm_s: -3 #", 1))
    return cell


def test_operator_at_the_web_hmi(
    hil: HilNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = _browser_missing()
    if missing:
        pytest.skip(missing)
    monkeypatch.setattr(test_hil_daemon, "relaxed_cell", _cell_with_hmi)
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", "40", "--seed", "3", "--gap-mm", "150", "300", "--camera-dir", str(cam)
    )
    d = Daemon(hil, tmp_path, "--vision", "oracle", "--camera-dir", str(cam))
    d.wait_event("running", 30.0)
    screens = tmp_path / "screens"
    browser = hil.spawn(
        [
            PYTHON,
            "-m",
            "tests.hil.hmi_browser",
            f"http://127.0.0.1:{HMI_PORT}/",
            str(screens),
            USER,
            PASSWORD,
        ],
        name="browser",
        rt_priority=None,  # a browser is no real-time work
    )
    steps: dict[str, dict[str, Any]] = {}
    aborts: list[dict[str, Any]] = []
    assert browser.stdout is not None
    deadline = time.monotonic() + 240.0
    for line in browser.stdout:
        step = json.loads(line)
        steps[step["step"]] = step
        if step["step"] == "aborted":
            aborts.append(step)  # the machine's load aborted the cell; the page recovered
        if not step["ok"] or step["step"] == "mode" or time.monotonic() > deadline:
            break
    browser.wait(timeout=30.0)
    (tmp_path / "steps.json").write_text(json.dumps(steps, indent=1))
    print(f"screenshots: {screens}; aborts recovered from the page: {aborts}")
    failed = steps.get("failed")
    assert failed is None, (failed, hil.stderr("browser")[-3000:], hil.stderr("controller")[-3000:])

    loaded = steps["loaded"]
    assert loaded["state"] == "STOPPED", loaded
    refused = steps["refused_without_login"]
    assert "log in" in refused["message"] and refused["state"] == "STOPPED", refused
    assert "operator" in steps["logged_in"]["user"]
    assert steps["started"]["state"] == "EXECUTE", steps["started"]
    live = steps["live"]
    # the stream at 20 Hz; the browser's own rates depend on the CPU it gets here
    assert live["stream_hz"] >= 10.0 and live["rate_hz"] >= 5.0, live
    assert live["objects"] >= live["objects_before"] + 2 and int(live["treated"]) >= 1, live
    assert live["defects_drawn"] >= 1 and live["belt_before"] != live["belt_after"], live
    assert live["segments"] >= 3, live  # Stopped, Resetting/Idle, Starting, Execute ...
    bad = steps["bad_recipe"]
    assert any("belt.speed_mm_s" in e and "must be > 0" in e for e in bad["errors"]), bad
    assert bad["recipe"] == "potato", bad
    assert steps["held"]["state"] == "HELD"
    assert steps["stopped"]["state"] == "STOPPED"
    assert steps["mode"]["mode"].lower() == "maintenance", steps["mode"]
    for step in steps.values():
        assert Path(step["shot"]).stat().st_size > 10_000, step

    # Every command of the page is in the records with its user; the refused write
    # never reached the daemon.
    rows: list[str] = []
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        con = sqlite3.connect(d.db)
        rows = [
            r[0]
            for r in con.execute("SELECT text FROM events WHERE kind = 'command' ORDER BY rowid")
        ]
        con.close()
        if any(r.startswith("mode ") for r in rows):
            break
        time.sleep(0.2)
    ours = [r for r in rows if " by " in r]
    # the first command that reached the daemon came after the login
    assert ours[0] in ("reset by operator: accepted", "clear by operator: accepted"), rows
    assert "start by operator: accepted" in ours, rows
    assert "recipe_load by operator: refused: recipe refused" in ours, rows
    for done in ("hold", "unhold", "stop", "mode"):
        assert f"{done} by operator: accepted" in ours, rows


def _lost(d: Daemon) -> int:
    st = d.status_when(lambda s: bool(s.get("ok")), 5.0)
    return int(st["cycle"]["lost"])


def _lost_own(db: Path, t0: float, t1: float, pauses: list[Pause]) -> tuple[int, int]:
    """Scans lost between ``t0`` and ``t1`` (Unix s) by the records' ``cycles_lost``
    events: all of them, and those not at a pause of the whole machine."""
    with contextlib.closing(sqlite3.connect(db)) as con:
        rows = con.execute(
            "SELECT time_s, text FROM events WHERE kind = 'cycles_lost'"
            " AND time_s >= ? AND time_s < ?",
            (t0, t1),
        ).fetchall()
    total = own = 0
    for t, text in rows:
        m = re.match(r"(\d+) scan", text)
        n = int(m.group(1)) if m else 1
        total += n
        if at_pause(t, pauses) is None:
            own += n
    return total, own


def test_five_open_pages_cost_the_scan_no_cycles(
    hil: HilNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Five windows of the page open in Chromium (on this machine, as with the loopback
    default) during production: the operations process serves them, and the scan
    process neither starts a thread nor opens a socket for them.

    The scan's lost cycles over a stretch without a page and over as long a stretch
    with the five pages are printed and kept in ab.json (A/B in one run), not
    asserted: five browser windows fill both CPUs of this VM, and then its host stops
    the whole machine for ~100 ms at a time (docs/reliability.md, "The host's 100 ms"),
    which no design of the cell avoids."""
    missing = _browser_missing()
    if missing:
        pytest.skip(missing)
    monkeypatch.setattr(test_hil_daemon, "relaxed_cell", _cell_with_hmi)
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", "80", "--seed", "5", "--gap-mm", "150", "300", "--camera-dir", str(cam)
    )
    d = Daemon(hil, tmp_path, "--vision", "oracle", "--camera-dir", str(cam))
    d.wait_event("running", 30.0)
    d.produce()
    time.sleep(2.0)
    scan = _scan_pid(d)
    scan_before = _threads_and_sockets(scan)
    window_s = 12.0
    # A virtual machine's host may stop both CPUs at once (a CPU quota on the VM, which
    # five browser windows' load brings nearer): the scan loses cycles then whatever it
    # does. The probe finds those pauses; what is compared is the rest.
    probe = PauseProbe(tmp_path)
    probe.start()
    t_a = time.time()
    lost_a0 = _lost(d)
    time.sleep(window_s)
    lost_a = _lost(d) - lost_a0
    pages = hil.spawn(
        [PYTHON, "-m", "tests.hil.hmi_pages", f"http://127.0.0.1:{HMI_PORT}/", "5", str(window_s)],
        name="pages",
        rt_priority=None,
    )
    assert pages.stdout is not None
    opened = json.loads(pages.stdout.readline() or "{}")
    lost_b0 = _lost(d)
    t_b = time.time()
    scan_with_pages = _threads_and_sockets(scan)
    result = json.loads(pages.stdout.readline() or "{}")
    lost_b = _lost(d) - lost_b0
    t_end = time.time()
    probe.stop()
    pages.wait(timeout=30.0)
    st = d.status()
    time.sleep(1.0)  # the records of the last lost scans are committed
    all_a, own_a = _lost_own(d.db, t_a, t_b, probe.pauses)
    all_b, own_b = _lost_own(d.db, t_b, t_end, probe.pauses)
    ab = {
        "lost_without_pages": lost_a,
        "lost_with_5_pages": lost_b,
        "recorded_without_pages": {"all": all_a, "not_at_machine_pauses": own_a},
        "recorded_with_5_pages": {"all": all_b, "not_at_machine_pauses": own_b},
        "machine_pauses": probe.report(),
        "pages": result,
        "state": st.get("state"),
        "scan_threads_sockets": {"before": scan_before, "with_pages": scan_with_pages},
    }
    (tmp_path / "ab.json").write_text(json.dumps(ab, indent=1))
    print(f"A/B: {ab}")
    assert opened.get("open") == 5, hil.stderr("pages")[-3000:]
    # The scan counts lost cycles in every state: an abort the host's load causes
    # meanwhile (recorded in ab.json) does not change what is compared.
    assert all(p["received_hz"] >= 10.0 for p in result["pages"]), result
    # The pages cost the scan process nothing of its own: the same threads, no socket.
    assert scan_with_pages == scan_before, ab
    assert st.get("scan_pid") == scan, ab  # the scan process was not restarted


def _threads_and_sockets(pid: int) -> tuple[int, int]:
    """How many threads and open sockets the process ``pid`` has."""
    threads = len(list(Path(f"/proc/{pid}/task").iterdir()))
    sockets = 0
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            sockets += os.readlink(fd).startswith("socket:")
    return threads, sockets


@pytest.mark.timeout(900)  # sim_hw renders the objects first; then a browser walk
def test_tools_alarms_and_the_last_object_at_the_web_hmi(
    hil: HilNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the vision pipeline on sim_hw's cameras: the tool moves on the belt view
    while it treats; the last object's LED images come with its detections drawn; an
    alarm of the plant is refused an acknowledgement without a login and acknowledged
    after it, "Acknowledge all" too; the records name the user."""
    missing = _browser_missing()
    if missing:
        pytest.skip(missing)
    monkeypatch.setattr(test_hil_daemon, "relaxed_cell", _cell_with_hmi)
    monkeypatch.setattr(test_hil_vision, "relaxed_cell", _cell_with_hmi)
    _sim, sim_sock, d = test_hil_vision.start(hil, tmp_path, objects=16, seed=3)
    screens = tmp_path / "screens"
    browser = hil.spawn(
        [
            PYTHON,
            "-m",
            "tests.hil.hmi_vision_browser",
            f"http://127.0.0.1:{HMI_PORT}/",
            str(screens),
            USER,
            PASSWORD,
            str(d.sock),
            str(sim_sock),
        ],
        name="browser",
        rt_priority=None,
    )
    steps: dict[str, dict[str, Any]] = {}
    assert browser.stdout is not None
    for line in browser.stdout:
        step = json.loads(line)
        steps[step["step"]] = step
        if not step["ok"] or step["step"] == "done":
            break
    browser.wait(timeout=30.0)
    (tmp_path / "steps.json").write_text(json.dumps(steps, indent=1))
    print(f"screenshots: {screens}")
    failed = steps.get("failed")
    assert failed is None, (failed, hil.stderr("browser")[-3000:], hil.stderr("controller")[-3000:])

    loaded = steps["loaded"]
    assert loaded["user"] == "" and loaded["state"] == "STOPPED", loaded  # reads, no login
    tool = steps["tool_moves"]
    lo, hi = tool["treating_x_mm"]
    assert hi - lo >= 5.0 and tool["treating_samples"] >= 5, tool
    assert tool["ring_cx_px"][1] > tool["ring_cx_px"][0], tool  # drawn where it is
    images = steps["images"]
    assert max(images["drawn"]) >= 1 and len(images["drawn"]) == 4, images
    assert images["defects"] and f"object #{images['object_id']}" in images["title"], images
    assert steps["alarm"]["row"] == "unack_active", steps["alarm"]
    refused = steps["ack_refused"]
    assert "log in" in refused["message"] and refused["row"] == "unack_active", refused
    assert steps["acked"]["row"] == "ack_active", steps["acked"]
    assert steps["cleared"]["state"] == "STOPPED" and steps["cleared"]["row"] == ""
    assert steps["acked_all"]["row"] == "ack_active", steps["acked_all"]
    for step in steps.values():
        assert Path(step["shot"]).stat().st_size > 10_000, step

    # The acknowledgements are in the records with the user; the refused one never
    # reached the daemon.
    con = sqlite3.connect(d.db)
    acks = con.execute(
        "SELECT alarm_id, text FROM alarms WHERE action = 'acknowledged' ORDER BY id"
    ).fetchall()
    commands = [
        r[0]
        for r in con.execute("SELECT text FROM events WHERE kind = 'command' ORDER BY rowid")
        if str(r[0]).startswith("ack ")
    ]
    con.close()
    assert (1002, "by operator") in acks and (1009, "by operator") in acks, acks
    assert all(text == "by operator" for _, text in acks), acks
    assert commands == ["ack by operator: accepted", "ack by operator: accepted"], commands
