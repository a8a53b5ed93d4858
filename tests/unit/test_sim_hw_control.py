"""sim_hw's control channel checks every argument and never dies of a command."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from controller.configuration.cell import CellConfig, load_cell
from drivers.lockstep import LockstepHub
from sim_hw.control import ControlServer, apply_command, send_command
from sim_hw.plant import SimPlant

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config/cell-one-gantry.yaml")


@pytest.fixture
def plant(cell: CellConfig) -> SimPlant:
    p = SimPlant(cell, LockstepHub().connect("p"))
    p.step(1_000_000)  # powered: a trip sends its EMCY
    return p


@pytest.mark.parametrize(
    ("line", "argument"),
    [
        ("trip axis_x 0x1FFFFFFFF", "CODE"),
        ("trip axis_x -1", "CODE"),
        ("trip axis_x twelve", "CODE"),
        ("trip axis_x 0x2310 forever", "FLAG"),
        ("trip belt_encoder", "not a drive"),
        ("trip", "NODE"),
        ("clear io", "not a drive"),
        ("drop axis_x -3", "COUNT"),
        ("drop axis_x 1e9", "COUNT"),
        ("drop axis_x", "COUNT"),
        ("delay axis_x 99999999", "CYCLES"),
        ("encoder jump 0x1FFFFFFFFF", "COUNTS"),
        ("encoder jump", "COUNTS"),
        ("encoder spin", "encoder"),
        ("barrier chatter inf", "HALF_PERIOD_MS"),
        ("barrier chatter nan", "HALF_PERIOD_MS"),
        ("barrier chatter -2", "HALF_PERIOD_MS"),
        ("barrier stick maybe", "STATE"),
        ("estop ajar", "STATE"),
        ("guard", "STATE"),
        ("errorframes 100000000", "COUNT"),
        ("silence axis_x loud", "STATE"),
        ("powercycle nowhere", "unknown node"),
        ("status now", "unexpected argument"),
    ],
)
def test_bad_arguments_are_answered_naming_them(plant: SimPlant, line: str, argument: str) -> None:
    before = plant.status()
    reply = apply_command(plant, line)
    assert reply["ok"] is False
    assert argument in reply["error"], reply
    assert plant.status() == before  # nothing changed


def test_good_arguments_still_work(plant: SimPlant) -> None:
    assert apply_command(plant, "trip axis_x 0xFFFF persistent")["ok"]
    assert plant.nodes["axis_x"].sm.fault_cause_active  # type: ignore[attr-defined]
    assert apply_command(plant, "trip axis_y persistent")["ok"]
    assert apply_command(plant, "clear axis_x")["ok"]
    assert apply_command(plant, "delay axis_z 0")["ok"]
    assert apply_command(plant, "encoder jump -2000")["ok"]
    assert apply_command(plant, "barrier stick real")["ok"]
    assert apply_command(plant, "guard open")["ok"] and not plant.guard_closed


def test_server_answers_a_bad_trip_and_keeps_serving(plant: SimPlant, tmp_path: Path) -> None:
    sock = tmp_path / "sim.sock"
    server = ControlServer(sock, plant)
    stop = threading.Event()
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            while not stop.is_set():
                server.poll()
                time.sleep(0.001)
        except BaseException as exc:  # the test fails on it below
            errors.append(exc)

    t = threading.Thread(target=serve)
    t.start()
    try:
        reply = send_command(sock, "trip axis_x 0x1FFFFFFFF")
        assert not reply["ok"] and "CODE" in reply["error"]
        assert send_command(sock, "status")["ok"]
    finally:
        stop.set()
        t.join(timeout=5)
        server.close()
    assert not errors
