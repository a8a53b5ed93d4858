"""Independent check: the ``canopen`` package's BaseNode402 drives a sim_hw drive.

The plant runs in real time in a thread on python-can's ``virtual`` bus; canopen's
own SDO client configures the PDOs, its NMT master starts the node, its SYNC producer
triggers the TPDOs and BaseNode402 walks the CiA 402 states. Nothing of this project's
master is used, so passing proves sim_hw speaks the standard, not just our dialect.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from controller.configuration.cell import BusConfig, BusInterface, CellConfig, load_cell
from drivers.bus import open_bus
from sim_hw.__main__ import third_party_eds_path
from sim_hw.plant import SimPlant
from sim_hw.runner import run_realtime

ROOT = Path(__file__).resolve().parents[2]
SYNC_PERIOD_S = 0.01


@pytest.fixture
def rig(request: pytest.FixtureRequest) -> Iterator[tuple[SimPlant, canopen.Network, Path]]:
    channel = f"p402-{uuid.uuid4().hex[:8]}"
    cell: CellConfig = load_cell(ROOT / "config/cell-one-gantry.yaml")
    cell = dataclasses.replace(cell, bus=BusConfig(BusInterface.VIRTUAL, channel))
    eds = ROOT / "config/eds/sim_axis.eds"
    overrides: dict[str, Path] = {}
    if request.param == "third_party":
        eds = third_party_eds_path(ROOT)
        if not eds.is_file():
            pytest.skip(f"{eds} absent (../shared not mounted)")
        overrides = {"axis_x": eds}
    bus = open_bus(cell.bus)
    plant = SimPlant(cell, bus, axis_eds=overrides, boot_delay_ns=200_000_000)
    stop = threading.Event()
    thread = threading.Thread(target=run_realtime, args=(plant, bus), kwargs={"stop": stop})
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    thread.start()
    try:
        yield plant, network, eds
    finally:
        network.sync.stop()
        network.disconnect()
        stop.set()
        thread.join(timeout=5)
        bus.shutdown()


@pytest.mark.parametrize("rig", ["project", "third_party"], indirect=True)
def test_basenode402_walks_the_states(rig: tuple[SimPlant, canopen.Network, Path]) -> None:
    plant, network, eds = rig
    node = BaseNode402(1, str(eds))
    network.add_node(node)
    node.nmt.wait_for_bootup(5)
    assert node.sdo[0x1018][1].raw == node.object_dictionary[0x1018][1].default
    # Map statusword + position actual to TPDO1 (every SYNC), controlword + target to RPDO1.
    node.tpdo.read()
    node.rpdo.read()
    for pdo in list(node.tpdo.values()) + list(node.rpdo.values()):
        pdo.enabled = False
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6064)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(0x6040)
    node.rpdo[1].add_variable(0x607A)
    node.rpdo[1].trans_type = 255
    node.rpdo[1].enabled = True
    node.tpdo.save()
    node.rpdo.save()
    node.sdo[0x6060].raw = 8
    node.setup_402_state_machine(read_pdos=True)
    assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"
    assert node.is_op_mode_supported("CYCLIC SYNCHRONOUS POSITION")
    node.nmt.state = "OPERATIONAL"
    network.sync.start(SYNC_PERIOD_S)
    node.tpdo[1].wait_for_reception(1.0)
    assert node.state == "SWITCH ON DISABLED"
    node.rpdo[1][0x607A].raw = node.tpdo[1][0x6064].raw
    node.state = "OPERATION ENABLED"
    assert plant.axis_state("x").value == "operation_enabled"
    node.state = "SWITCHED ON"
    node.state = "READY TO SWITCH ON"
    node.state = "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    # A drive fault: EMCY received by canopen's consumer, then reset back to operation.
    plant.trip_drive_fault("axis_x", 0x2310)
    emcy = node.emcy.wait(0x2310, timeout=2.0)
    assert emcy is not None and emcy.code == 0x2310
    deadline = time.monotonic() + 2.0
    while not node.is_faulted() and time.monotonic() < deadline:
        node.check_statusword()
    assert node.is_faulted()
    node.reset_from_fault()
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"


def test_canopen_sdo_reads_strings_segmented() -> None:
    channel = f"sdo-{uuid.uuid4().hex[:8]}"
    cell = dataclasses.replace(
        load_cell(ROOT / "config/cell-one-gantry.yaml"),
        bus=BusConfig(BusInterface.VIRTUAL, channel),
    )
    bus = open_bus(cell.bus)
    plant = SimPlant(cell, bus)
    stop = threading.Event()
    thread = threading.Thread(target=run_realtime, args=(plant, bus), kwargs={"stop": stop})
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    thread.start()
    try:
        node = network.add_node(12, str(ROOT / "config/eds/sim_io.eds"))
        assert node.sdo[0x1008].raw == "sim digital I/O"
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo.download(0x6000, 1, b"\x01")  # inputs are read-only
    finally:
        network.disconnect()
        stop.set()
        thread.join(timeout=5)
        bus.shutdown()
