"""``python -m sim_hw --omit-node NAME``: another device takes that node's place."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from controller.configuration.cell import BusConfig, BusInterface, CellConfig, load_cell
from drivers.bus import open_bus
from drivers.canopen.master import CellMaster, StartupError
from drivers.lockstep import LockstepHub
from drivers.units import NS_PER_S
from sim_hw.__main__ import main, third_party_eds_path
from sim_hw.plant import SimPlant

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    c = load_cell(ROOT / "config/cell-one-gantry.yaml")
    return dataclasses.replace(c, bus=BusConfig(BusInterface.LOCKSTEP, "lockstep"))


def test_omitted_node_is_not_played(cell: CellConfig) -> None:
    plant = SimPlant(cell, LockstepHub().connect("p"), omit_nodes=["axis_y"])
    assert "axis_y" not in plant.nodes and "y" not in plant.axes
    assert set(plant.nodes) == {n.name for n in cell.nodes} - {"axis_y"}
    assert plant.omitted == {"axis_y"}
    assert "y" not in plant.status()["axes"]  # type: ignore[operator]


def test_omitting_an_unknown_node_is_refused(cell: CellConfig) -> None:
    with pytest.raises(ValueError, match="axis_w"):
        SimPlant(cell, LockstepHub().connect("p"), omit_nodes=["axis_w"])
    err = main(["--cell", str(ROOT / "config/cell-one-gantry.yaml"), "--omit-node", "axis_w"])
    assert err == 2


def _master_with(cell: CellConfig, plants: list[tuple[str, frozenset[str], Path | None]]) -> None:
    now = [0]
    hub = LockstepHub(lambda: now[0])
    everything = {n.name for n in cell.nodes}
    sims = []
    for name, plays, eds in plants:
        axis_eds = dict.fromkeys(plays, eds) if eds is not None else None
        sims.append(
            SimPlant(cell, hub.connect(name), omit_nodes=everything - plays, axis_eds=axis_eds)
        )

    def wait(s: float) -> None:
        now[0] += max(1, round(s * NS_PER_S))
        for p in sims:
            p.step(now[0])

    master = CellMaster(cell, open_bus(cell.bus, hub=hub))
    master.start_up(lambda: now[0], wait)


def test_another_device_takes_the_omitted_axis_place(cell: CellConfig) -> None:
    everything = frozenset(n.name for n in cell.nodes)
    eds = third_party_eds_path(ROOT)
    other = eds if eds.is_file() else None
    # sim_hw without axis_y, and a second simulator (the vendor's EDS if present) as axis_y.
    _master_with(
        cell,
        [("sim_hw", everything - {"axis_y"}, None), ("vendor", frozenset({"axis_y"}), other)],
    )
    # Without the second device axis_y is missing: start-up names it.
    with pytest.raises(StartupError) as err:
        _master_with(cell, [("sim_hw", everything - {"axis_y"}, None)])
    assert err.value.node == "axis_y"
