"""The shipped cell on its four CAN buses at its 4 ms cycle, in lockstep.

config/cell.yaml puts each station's gantry on a bus of its own (the belt drive, the
encoder and the I/O module share the first): one SYNC per bus every cycle, each node's
PDOs on its own bus only, every bus below 60 % load, and a short production in which
every station treats without a fault. The trace is one file whose channel column names
the bus of each frame.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import can
import pytest

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import load_recipe
from drivers.canopen import objects as o
from harness.simulate import LockstepRun, RunResult

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config" / "cell.yaml")


@pytest.fixture(scope="module")
def run10(
    cell: CellConfig, tmp_path_factory: pytest.TempPathFactory
) -> tuple[LockstepRun, RunResult]:
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    out = tmp_path_factory.mktemp("buses")
    lr = LockstepRun(cell, recipe, 10, 3, out, gap_mm=(40.0, 120.0))
    return lr, lr.run()


def test_the_shipped_cell_puts_each_gantry_on_a_bus_of_its_own(cell: CellConfig) -> None:
    assert len(cell.all_buses) > 1
    stations = {st.name: {cell.axes[a].node for a in st.axes.names()} for st in cell.tool_stations}
    bus_of = {n.name: n.bus for n in cell.nodes}
    for name, nodes in stations.items():
        assert len({bus_of[n] for n in nodes}) == 1, name  # a gantry on one bus


def test_ten_objects_with_every_station_treating_and_no_fault(
    run10: tuple[LockstepRun, RunResult],
) -> None:
    _lr, res = run10
    rep = res.report
    assert rep["faults"] == [], rep["faults"]
    assert rep["objects"] == 10
    per = rep["stations"]
    assert len(per) == 4
    assert all(s["treated"] > 0 for s in per), per
    d = rep["defects"]
    assert d["false_treatments"] == 0
    assert d["removed"] == d["treated"] > 0
    assert rep["objects_shipped_defective"] == 0
    te = rep["tracking_error_mm"]
    assert te["rms"] <= 0.3 and te["max"] <= 1.0


def test_every_bus_stays_below_60_percent(
    run10: tuple[LockstepRun, RunResult], cell: CellConfig
) -> None:
    loads = run10[1].report["bus_load_pct_per_bus"]
    assert sorted(loads) == sorted(b.name for b in cell.all_buses)
    assert all(v is not None and 0 < v < 60.0 for v in loads.values()), loads
    assert run10[1].report["bus_load_pct"] == max(loads.values())


def test_the_trace_names_each_frames_bus_and_keeps_every_node_on_its_own(
    run10: tuple[LockstepRun, RunResult], cell: CellConfig
) -> None:
    lr, _res = run10
    bus_of_id = {n.node_id: n.bus for n in cell.nodes}
    syncs: dict[str, list[float]] = defaultdict(list)
    seen: dict[int, set[str]] = defaultdict(set)
    for f in can.LogReader(str(lr.out / "trace.log")):
        channel = str(f.channel)
        cob = f.arbitration_id
        if cob == o.SYNC_COB_ID:
            syncs[channel].append(f.timestamp)
            continue
        base, nid = cob & 0x780, cob & 0x7F
        if nid in bus_of_id and base in (0x180, 0x200, 0x580, 0x600, 0x700):
            seen[nid].add(channel)
    names = [b.name for b in cell.all_buses]
    assert sorted(syncs) == sorted(names)
    # One SYNC per bus per cycle: the same count and the same times on every bus.
    first = syncs[names[0]]
    assert len(first) > 1000
    for name in names[1:]:
        assert syncs[name] == first, name
    # Every node's PDOs, SDOs and heartbeats went over its own bus and no other.
    for nid, channels in seen.items():
        assert channels == {bus_of_id[nid]}, (nid, channels)
    assert set(seen) == set(bus_of_id)
