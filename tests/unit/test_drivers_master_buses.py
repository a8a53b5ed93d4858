"""CellMaster and the simulated plant on two python-can ``virtual`` buses (distinct
channels): one SYNC per bus each cycle, every node's frames on its own bus only, and
supervision per bus with the bus named in the fault."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import yaml

from controller.configuration.cell import CellConfig, load_cell
from drivers.bus import open_bus
from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveState
from drivers.canopen.image import FaultKind, FieldImage
from drivers.canopen.master import CellMaster
from drivers.units import NS_PER_S
from sim_hw.plant import SimPlant
from sim_hw.runner import run_realtime
from tests.unit.test_drivers_master import enable_command

ROOT = Path(__file__).resolve().parents[2]
GANTRY = ("axis_x", "axis_y", "axis_z")


def two_bus_cell(tmp_path: Path) -> CellConfig:
    """The one-gantry cell with the belt drive, encoder and I/O module on bus ``line``
    and the gantry on bus ``gantry``, each a virtual bus of its own channel."""
    data = yaml.safe_load((ROOT / "config" / "cell-one-gantry.yaml").read_text())
    del data["bus"]
    tag = f"{os.getpid()}-{tmp_path.name}"
    data["buses"] = [
        {"name": "line", "interface": "virtual", "channel": f"line-{tag}"},
        {"name": "gantry", "interface": "virtual", "channel": f"gantry-{tag}"},
    ]
    for node in data["nodes"]:
        node["bus"] = "gantry" if node["name"] in GANTRY else "line"
        node["eds"] = str(ROOT / node["eds"])
    data["cameras"]["calibration_file"] = str(ROOT / data["cameras"]["calibration_file"])
    f = tmp_path / "config" / "cell.yaml"
    f.parent.mkdir(parents=True)
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_cell(f)


class TwoBuses:
    """Master and plant on the cell's virtual buses, and a listener on each."""

    def __init__(self, cell: CellConfig) -> None:
        self.cell = cell
        self.master_buses = [open_bus(b) for b in cell.all_buses]
        self.plant_buses = [open_bus(b) for b in cell.all_buses]
        self.taps = [open_bus(b) for b in cell.all_buses]
        self.plant = SimPlant(cell, self.plant_buses)
        self.master = CellMaster(cell, self.master_buses)
        self.now = 0
        self.period_ns = cell.cycle.period_us * 1000

    def wait(self, seconds: float) -> None:
        self.now += max(1, round(seconds * NS_PER_S))
        self.plant.step(self.now)

    def start(self) -> None:
        self.master.start_up(lambda: self.now, self.wait)

    def cycles(self, n: int) -> list[FieldImage]:
        images = []
        for _ in range(n):
            img = self.master.read(self.now)
            images.append(img)
            self.master.write(enable_command(img), self.now)
            self.wait(self.period_ns / NS_PER_S)
        return images

    def tapped(self, k: int) -> list[can.Message]:
        out = []
        while (msg := self.taps[k].recv(0.0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        for bus in (*self.master_buses, *self.plant_buses, *self.taps):
            bus.shutdown()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[TwoBuses]:
    r = TwoBuses(two_bus_cell(tmp_path))
    yield r
    r.close()


def test_the_master_starts_every_node_on_its_own_bus_and_syncs_each_bus(rig: TwoBuses) -> None:
    rig.start()
    for k in range(2):
        rig.tapped(k)  # the start-up's frames
    images = rig.cycles(300)
    assert not [f for img in images for f in img.faults]
    assert images[-1].all_axes_enabled
    assert images[-1].bus.ok
    ids = {n.name: n.node_id for n in rig.cell.nodes}
    on_bus = [{ids[n.name] for n in rig.cell.nodes_on(k)} for k in range(2)]
    for k in range(2):
        frames = rig.tapped(k)
        syncs = [m for m in frames if m.arbitration_id == o.SYNC_COB_ID]
        assert len(syncs) == 300  # one SYNC per cycle on each bus
        senders = set()
        for m in frames:
            base, nid = m.arbitration_id & 0x780, m.arbitration_id & 0x7F
            if base in (0x180, 0x200, 0x700) and nid != rig.cell.master.node_id:
                senders.add(nid)
        assert senders == on_bus[k], (k, senders)
    # The plant's drives followed: every axis enabled, the belt at speed.
    assert all(rig.plant.axis_state(a) is DriveState.OPERATION_ENABLED for a in rig.plant.axes)
    assert rig.plant.belt_velocity_mm_s > 0


def test_a_silent_bus_is_a_fault_naming_it_and_its_nodes(rig: TwoBuses) -> None:
    rig.start()
    rig.cycles(200)
    for name in GANTRY:
        rig.plant.silence_node(name)
    images = rig.cycles(200)
    faults = [f for img in images for f in img.faults]
    silent = [f for f in faults if f.kind is FaultKind.BUS_SILENT]
    assert len(silent) == 1 and silent[0].text.endswith("on bus gantry"), silent
    lost = [f for f in faults if f.kind in (FaultKind.TPDO_MISSING, FaultKind.HEARTBEAT_LOST)]
    assert {f.device for f in lost} == set(GANTRY)
    assert all(f.text.endswith("on bus gantry") for f in lost), lost
    # The other bus goes on: the belt and the I/O module stay online.
    last = images[-1]
    assert last.belt.online and last.io.online
    assert set(last.bus.nodes_lost) == set(GANTRY)
    assert not last.bus.ok


def test_error_frames_are_counted_on_the_bus_they_came_on(rig: TwoBuses) -> None:
    rig.start()
    rig.cycles(50)
    rig.plant.send_error_frames(2, bus=0)
    faults = [f for img in rig.cycles(3) for f in img.faults]
    errors = [f for f in faults if f.kind is FaultKind.BUS_ERROR]
    assert [f.text for f in errors] == ["2 error frame(s) on the bus line"]


def test_the_master_needs_one_bus_per_bus_of_the_cell(tmp_path: Path) -> None:
    cell = two_bus_cell(tmp_path)
    bus = open_bus(cell.all_buses[0])
    try:
        with pytest.raises(ValueError, match="2 buses, the master was given 1"):
            CellMaster(cell, bus)
        with pytest.raises(ValueError, match="2 buses, the plant was given 1"):
            SimPlant(cell, bus)
    finally:
        bus.shutdown()


def test_sim_hw_real_time_loop_serves_every_bus(tmp_path: Path) -> None:
    """sim_hw's loop in its thread, the master starting up against it in real time: every
    node answers on its own bus (python-can virtual buses have no file descriptor, so the
    loop polls them in turn)."""
    cell = two_bus_cell(tmp_path)
    plant_buses = [open_bus(b) for b in cell.all_buses]
    master_buses = [open_bus(b) for b in cell.all_buses]
    plant = SimPlant(cell, plant_buses)
    stop = threading.Event()
    loop = threading.Thread(target=run_realtime, args=(plant, plant_buses), kwargs={"stop": stop})
    loop.start()
    try:
        master = CellMaster(cell, master_buses)
        report = master.start_up(time.monotonic_ns, time.sleep)
        assert {n.name for n in report.nodes} == {n.name for n in cell.nodes}
        assert len(report.bus_loads) == 2
        assert all(n > 0 for n in plant.status()["frames_rx_per_bus"])  # type: ignore[union-attr]
    finally:
        stop.set()
        loop.join(timeout=5.0)
        for bus in (*plant_buses, *master_buses):
            bus.shutdown()
    assert not loop.is_alive()
