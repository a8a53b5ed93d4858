"""Cell files with several CAN buses: ``buses`` and each node's ``bus``, their checks, the
bus-load check per bus, and the command line's channels for every bus."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from controller.configuration.cell import load_cell, with_bus
from drivers.canopen.layout import estimate_bus_load, estimate_bus_loads
from drivers.config import BusInterface, bus_channels
from sim_hw.machine import load_machine
from sim_hw.machine import with_bus as machine_with_bus
from tests.unit.test_config_cell import SHOWN, cell_data, make_project, messages

ROOT = Path(__file__).resolve().parents[2]
GANTRY = ("axis_x", "axis_y", "axis_z")


def two_buses(data: dict[str, Any]) -> dict[str, Any]:
    """The one-gantry cell with its gantry on bus ``gantry`` and the belt drive, the
    encoder and the I/O module on bus ``line``."""
    del data["bus"]
    data["buses"] = [
        {"name": "line", "interface": "socketcan", "channel": "can0", "bitrate": 1000000},
        {"name": "gantry", "interface": "socketcan", "channel": "can1", "bitrate": 1000000},
    ]
    for node in data["nodes"]:
        node["bus"] = "gantry" if node["name"] in GANTRY else "line"
    return data


@pytest.fixture
def cell_file(tmp_path: Path) -> Path:
    return make_project(tmp_path) / "config" / "cell-one-gantry.yaml"


def test_two_buses_load_with_each_node_on_its_own(cell_file: Path) -> None:
    assert messages(cell_file, two_buses(cell_data(cell_file))) == []
    cell = load_cell(cell_file)
    assert [b.name for b in cell.all_buses] == ["line", "gantry"]
    assert cell.bus == cell.all_buses[0]
    assert {n.name for n in cell.nodes_on(1)} == set(GANTRY)
    assert {n.name for n in cell.nodes_on(0)} == {"belt_drive", "belt_encoder", "io"}


def test_the_single_bus_form_stays_one_bus_for_every_node(cell_file: Path) -> None:
    cell = load_cell(cell_file)
    assert cell.all_buses == (cell.bus,)
    assert len(cell.nodes_on(0)) == len(cell.nodes)
    # The estimate of the one bus is that of all the nodes.
    assert estimate_bus_loads(cell) == [estimate_bus_load(cell)]


def test_the_load_of_each_bus_counts_only_its_own_nodes(cell_file: Path) -> None:
    one = load_cell(cell_file)
    messages(cell_file, two_buses(cell_data(cell_file)))
    two = load_cell(cell_file)
    line, gantry = estimate_bus_loads(two)
    whole = estimate_bus_load(one)
    # Each bus carries its own SYNC and master heartbeat, the rest is split.
    assert line.load < whole.load and gantry.load < whole.load
    sync_and_master_hb = line.bits_per_cycle + gantry.bits_per_cycle - whole.bits_per_cycle
    assert 55 <= sync_and_master_hb < 60  # one more SYNC (55 bits) and master heartbeat


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (
            lambda d: d["nodes"][0].update(bus="spare"),
            "nodes[0].bus = spare: unknown bus (buses: line, gantry)",
        ),
        (
            lambda d: d["nodes"][0].pop("bus"),
            "nodes[0].bus: missing: one of the buses line, gantry",
        ),
        (
            lambda d: d["buses"].append(
                {"name": "spare", "interface": "socketcan", "channel": "can2"}
            ),
            "buses[2] = spare: no node is on this bus (nodes[].bus)",
        ),
        (
            lambda d: d["buses"][1].update(channel="can0"),
            "buses[1].channel = can0: already the channel of buses[0] (one python-can channel"
            " per bus)",
        ),
        (
            lambda d: d["buses"][1].update(name="line"),
            "buses[1].name = line: must be unique",
        ),
        (
            lambda d: d["buses"][1].pop("name"),
            "buses[1].name: must be given (the nodes name their bus)",
        ),
        (
            lambda d: d.update(bus={"interface": "socketcan", "channel": "can7"}),
            "buses: give either bus (one bus) or buses, not both",
        ),
    ],
)
def test_bus_mistakes_are_refused_naming_the_key(cell_file: Path, edit: Any, expected: str) -> None:
    data = two_buses(cell_data(cell_file))
    edit(data)
    msgs = messages(cell_file, data)
    assert any(m.startswith(f"{SHOWN}: {expected}") for m in msgs), msgs


def test_a_cell_file_without_any_bus_is_refused(cell_file: Path) -> None:
    data = cell_data(cell_file)
    del data["bus"]
    msgs = messages(cell_file, data)
    assert any("bus: missing: bus (one bus) or buses (several)" in m for m in msgs), msgs


def test_a_node_naming_another_bus_than_the_one_bus_is_refused(cell_file: Path) -> None:
    data = cell_data(cell_file)
    data["nodes"][2]["bus"] = "can1"
    msgs = messages(cell_file, data)
    assert any(
        m.startswith(f"{SHOWN}: nodes[2].bus = can1: must name the cell's bus") for m in msgs
    )


def test_the_load_check_names_the_overloaded_bus(cell_file: Path) -> None:
    data = two_buses(cell_data(cell_file))
    data["buses"][1]["bitrate"] = 500000  # the gantry's three axes need ~70 % of it
    msgs = messages(cell_file, data)
    assert len(msgs) == 1, msgs
    assert msgs[0].startswith(f"{SHOWN}: cycle.period_us = 2000: the worst-case load of bus gantry")
    assert "line" not in msgs[0]


def test_the_shipped_cell_keeps_every_bus_below_60_percent() -> None:
    cell = load_cell(ROOT / "config" / "cell.yaml")
    period_s = cell.cycle.period_us * 1e-6
    loads = estimate_bus_loads(cell)
    assert len(loads) == len(cell.all_buses) > 1
    assert all(e.load < 0.6 for e in loads), [e.load for e in loads]
    # On one bus the same nodes would be beyond it.
    assert sum(e.bits_per_cycle for e in loads) / (period_s * 1_000_000) > 0.6


def test_channels_for_every_bus_from_the_command_line() -> None:
    assert bus_channels(None, 3) == [None, None, None]
    assert bus_channels("239.74.163.2", 3) == ["239.74.163.2", "239.74.163.3", "239.74.163.4"]
    assert bus_channels("vcan0", 2) == ["vcan0", "vcan1"]
    assert bus_channels("vcan3,can7", 2) == ["vcan3", "can7"]
    assert bus_channels("can", 1) == ["can"]
    with pytest.raises(ValueError, match="3 channels for a cell of 2 buses"):
        bus_channels("a,b,c", 2)
    with pytest.raises(ValueError, match="one channel per bus"):
        bus_channels("can", 2)
    with pytest.raises(ValueError, match=r"pass \.255"):
        bus_channels("239.74.163.254", 3)


def test_the_override_maps_every_bus_in_the_cell_and_in_sim_hw() -> None:
    path = ROOT / "config" / "cell.yaml"
    cell = with_bus(load_cell(path), "udp_multicast", "239.74.163.2")
    machine = machine_with_bus(load_machine(path), "udp_multicast", "239.74.163.2")
    for buses in (cell.all_buses, machine.all_buses):
        assert [b.channel for b in buses] == [f"239.74.163.{k}" for k in range(2, 6)]
        assert all(b.interface is BusInterface.UDP_MULTICAST for b in buses)
        assert [b.name for b in buses] == ["can0", "can1", "can2", "can3"]
    assert cell.bus == cell.all_buses[0]
    assert [n.bus for n in machine.nodes] == [n.bus for n in cell.nodes]
