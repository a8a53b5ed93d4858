"""HIL: controller (CellMaster) and sim_hw as two processes on one bus in a private netns."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from sim_hw.__main__ import third_party_eds_path
from sim_hw.control import send_command
from tests.hil.conftest import PYTHON, ROOT, HilNamespace

pytestmark = pytest.mark.hil
CONTROLLER = str(ROOT / "tests/hil/controller_side.py")


def controller(hil: HilNamespace, scenario: str, seconds: float, *extra: str) -> Any:
    return hil.spawn(
        [
            PYTHON,
            CONTROLLER,
            *hil.bus_args,
            "--scenario",
            scenario,
            "--seconds",
            str(seconds),
            *extra,
        ],
        name="controller",
    )


def collect(hil: HilNamespace, proc: Any, timeout_s: float) -> list[dict[str, Any]]:
    events = list(hil.events(proc, timeout_s))
    assert events, hil.stderr("controller")
    return events


def by(events: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] == name]


@pytest.mark.parametrize("third_party", [False, True], ids=["project_eds", "third_party_eds"])
def test_start_up_and_move(hil: HilNamespace, tmp_path: Path, third_party: bool) -> None:
    extra: tuple[str, ...] = ()
    if third_party:
        if not third_party_eds_path(ROOT).is_file():
            pytest.skip(f"{third_party_eds_path(ROOT)} absent (../shared not mounted)")
        extra = ("--third-party-eds",)
    hil.start_sim(*extra)
    trace = tmp_path / "trace.log"
    proc = controller(hil, "move", 4.0, "--trace", str(trace))
    events = collect(hil, proc, 30.0)
    assert proc.wait(timeout=10) == 0, hil.stderr("controller")
    assert by(events, "startup"), events
    enabled = by(events, "enabled")
    assert enabled and enabled[0]["s_since_start"] < 2.0
    assert by(events, "belt_at_speed")[0]["s_since_start"] < 2.0
    assert by(events, "move_done")
    # A stall of the machine (VM, load) may delay TPDOs and raise TPDO_MISSING or a
    # following error; faults of the devices themselves must never appear.
    device_faults = [
        f
        for f in by(events, "fault")
        if f["kind"] in ("emcy", "drive_fault", "heartbeat_lost", "node_reset", "soft_limit")
    ]
    assert not device_faults, device_faults
    summary = by(events, "summary")[0]
    assert summary["positions"] == pytest.approx({"x": 120.0, "y": 240.0, "z": 160.0}, abs=0.05)
    assert trace.stat().st_size > 0


def test_monitored_faults_across_processes(hil: HilNamespace) -> None:
    _, sock = hil.start_sim()
    proc = controller(hil, "hold", 4.0)
    events = []
    for ev in hil.events(proc, 30.0):
        events.append(ev)
        if ev["event"] == "enabled":
            assert send_command(sock, "trip axis_y 0x2310")["ok"]
            assert send_command(sock, "drop axis_z 5")["ok"]
            assert send_command(sock, "silence belt_encoder on")["ok"]
            assert send_command(sock, "errorframes 2")["ok"]
    proc.wait(timeout=10)
    faults = by(events, "fault")
    kinds = {(f["kind"], f["device"]) for f in faults}
    assert ("emcy", "axis_y") in kinds
    assert any(f["code"] == 0x2310 and "over-current" in f["text"] for f in faults)
    assert ("drive_fault", "axis_y") in kinds
    assert ("tpdo_missing", "axis_z") in kinds
    assert ("heartbeat_lost", "belt_encoder") in kinds
    assert ("bus_error", "bus") in kinds


def test_killed_controller_drives_stop_by_their_watchdog(hil: HilNamespace) -> None:
    _, sock = hil.start_sim()
    proc = controller(hil, "hold", 30.0)
    for ev in hil.events(proc, 20.0):
        if ev["event"] == "belt_at_speed":
            break
    status = send_command(sock, "status")["status"]
    assert all(a["state"] == "operation_enabled" for a in status["axes"].values())
    assert status["belt_drive"] == "operation_enabled"
    hil.kill(proc)  # kill -9: no more SYNC, RPDO or heartbeat
    proc.wait(timeout=5)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        status = send_command(sock, "status")["status"]
        states = [a["state"] for a in status["axes"].values()] + [status["belt_drive"]]
        if all(state == "fault" for state in states):
            break
        time.sleep(0.05)
    assert all(a["state"] == "fault" for a in status["axes"].values()), status
    assert all(a["velocity_mm_s"] == 0.0 for a in status["axes"].values())
    assert status["belt_drive"] == "fault"
