"""Cell file validation: field rules, cross-field rules, references between sections."""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.schema import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SHOWN = "config/cell-one-gantry.yaml"
EDS_FILES = ("sim_axis.eds", "sim_belt_drive.eds", "sim_encoder.eds", "sim_io.eds")


def make_project(tmp_path: Path) -> Path:
    """A copy of config/cell-one-gantry.yaml under tmp_path/config with dummy EDS files."""
    cfg = tmp_path / "config"
    (cfg / "eds").mkdir(parents=True)
    shutil.copy(ROOT / "config" / "cell-one-gantry.yaml", cfg / "cell-one-gantry.yaml")
    for eds in EDS_FILES:
        (cfg / "eds" / eds).write_text("[FileInfo]\n")
    return tmp_path


@pytest.fixture
def cell_file(tmp_path: Path) -> Path:
    return make_project(tmp_path) / "config" / "cell-one-gantry.yaml"


def cell_data(cell_file: Path) -> dict[str, Any]:
    data = yaml.safe_load(cell_file.read_text())
    assert isinstance(data, dict)
    return data


def messages(cell_file: Path, data: dict[str, Any]) -> list[str]:
    cell_file.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        load_cell(cell_file, SHOWN)
    except ConfigError as exc:
        return [str(i) for i in exc.issues]
    return []


def test_shipped_cell_loads(cell_file: Path) -> None:
    cell = load_cell(cell_file)
    assert isinstance(cell, CellConfig)
    assert cell.axis_names == ("x", "y", "z")
    assert cell.cycle.period_us == 2000
    assert cell.node("axis_x").node_id == 1
    assert cell.resolve("config/eds/sim_io.eds").is_file()
    assert Path(cell.base_dir) == cell_file.parent.parent.resolve()


def test_missing_eds_is_reported(cell_file: Path) -> None:
    (cell_file.parent / "eds" / "sim_io.eds").unlink()
    data = cell_data(cell_file)
    assert messages(cell_file, data) == [
        f"{SHOWN}: nodes[5].eds = config/eds/sim_io.eds: file not found"
    ]


CASES: list[tuple[str, Any, list[str]]] = [
    (
        "cycle.housekeeping_period_us",
        101000,
        [
            "cycle.housekeeping_period_us = 101000: must be a whole multiple of"
            " cycle.period_us = 2000"
        ],
    ),
    ("cycle.period_us", 100, ["cycle.period_us = 100: must be >= 250"]),
    ("cycle.realtime.fifo_priority", 100, ["cycle.realtime.fifo_priority = 100: must be <= 99"]),
    (
        "cycle.realtime.cpu_affinity",
        [1, "a"],
        ["cycle.realtime.cpu_affinity[1] = a: must be an integer"],
    ),
    ("axes.x.min_mm", 800.0, ["axes.x.min_mm = 800.0: must be < max_mm = 700.0"]),
    ("axes.y.park_mm", 400.0, ["axes.y.park_mm = 400.0: must lie within [0.0, 300.0]"]),
    ("axes.z.counts_per_mm", 0, ["axes.z.counts_per_mm = 0: must be > 0"]),
    (
        "layout.window_start_x_mm",
        40.0,
        [
            "layout.window_start_x_mm = 40.0: must be > camera_x_mm = 50.0 (downstream of the"
            " cameras)"
        ],
    ),
    (
        "layout.window_end_x_mm",
        450.0,
        ["layout.window_end_x_mm = 450.0: must be > window_start_x_mm = 450.0"],
    ),
    (
        "bus.interface",
        "pcan",
        ["bus.interface = pcan: must be one of socketcan, virtual, udp_multicast, lockstep"],
    ),
    ("master.node_id", 0, ["master.node_id = 0: must be >= 1"]),
    ("ops.metrics_port", 70000, ["ops.metrics_port = 70000: must be <= 65535"]),
    ("ops.records_queue", 5, ["ops.records_queue = 5: must be >= 10"]),
    ("io.inputs.estop_ok", 0, ["io.inputs = [0, 0, 2]: bits must be distinct"]),
    ("io.outputs.spindle", 8, ["io.outputs.spindle = 8: must be <= 7"]),
    ("io.outputs.raking_led", 8, ["io.outputs.raking_led = 8: must be <= 7"]),
    (
        "io.outputs.raking_led",
        2,
        [
            "io.outputs.raking_led = 2: bit already used by io.outputs.led (output bits must"
            " be distinct)"
        ],
    ),
    (
        "io.outputs.diverter",
        6,
        [
            "io.outputs.diverter = 6: bit already used by io.outputs.raking_led (output bits"
            " must be distinct)"
        ],
    ),
    ("belt.drive", "axis_x", ["belt.drive = axis_x: must name a node with role belt_drive"]),
]


@pytest.mark.parametrize(("path", "value", "expected"), CASES, ids=[c[0] for c in CASES])
def test_cell_rule(cell_file: Path, path: str, value: Any, expected: list[str]) -> None:
    data = cell_data(cell_file)
    *parents, last = path.split(".")
    node = data
    for key in parents:
        node = node[key]
    node[last] = value
    assert messages(cell_file, data) == [f"{SHOWN}: {e}" for e in expected]


def test_raking_led_output_is_required_and_separate_from_the_leds(cell_file: Path) -> None:
    cell = load_cell(cell_file)
    outs = cell.io.outputs
    assert outs.raking_led == 6
    bits = [bit for _name, bit in outs.bits()]
    assert len(set(bits)) == len(bits) == 7
    data = cell_data(cell_file)
    del data["io"]["outputs"]["raking_led"]
    assert messages(cell_file, data) == [f"{SHOWN}: io.outputs.raking_led: missing required key"]
    del data["io"]["outputs"]
    assert messages(cell_file, data) == [f"{SHOWN}: io.outputs: missing required key"]


def test_node_references(cell_file: Path) -> None:
    data = cell_data(cell_file)
    data["nodes"][1]["node_id"] = 1
    data["nodes"][2]["node_id"] = 127
    del data["axes"]["z"]
    data["axes"]["w"] = dict(data["axes"]["y"])
    assert messages(cell_file, data) == [
        f"{SHOWN}: nodes[0].node_id = 1: must be unique",
        f"{SHOWN}: nodes[1].node_id = 1: must be unique",
        f"{SHOWN}: nodes[2].node_id = 127: must differ from master.node_id",
        f"{SHOWN}: axes.w = w: must be one of x, y, z, tilt",
        f"{SHOWN}: axes.z: missing required axis",
    ]


def test_base_dir_cannot_be_set_from_the_file(cell_file: Path) -> None:
    data = cell_data(cell_file)
    data["base_dir"] = "/"
    msgs = messages(cell_file, data)
    assert len(msgs) == 1
    assert msgs[0].startswith(f"{SHOWN}: base_dir: unknown key (")


def _stations_file(tmp_path: Path) -> Path:
    project = make_project(tmp_path)
    f = project / "config" / "cell.yaml"
    shutil.copy(ROOT / "config" / "cell.yaml", f)
    return f


def test_the_shipped_cell_has_stations_in_belt_order_with_their_own_axes(tmp_path: Path) -> None:
    cell = load_cell(_stations_file(tmp_path))
    st = cell.tool_stations
    assert [s.name for s in st] == ["station_1", "station_2", "station_3", "station_4"]
    for a, b in itertools.pairwise(st):
        assert a.window_end_x_mm <= b.window_start_x_mm
    axes = [n for s in st for n in s.axes.names()]
    assert sorted(axes) == sorted(cell.axes)
    heads = [b for s in st for b in (s.water_jet, s.spindle)]
    assert len(set(heads)) == len(heads)
    assert cell.layout.diverter_x_mm is not None
    assert cell.layout.diverter_x_mm > st[-1].window_end_x_mm
    # The one-gantry layout is one implicit station on x, y, z.
    one = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    (only,) = one.tool_stations
    assert only.axes.names() == ("x", "y", "z")
    assert (only.window_start_x_mm, only.window_end_x_mm) == (450.0, 1050.0)


def test_overlapping_station_windows_are_refused_naming_the_key(tmp_path: Path) -> None:
    f = _stations_file(tmp_path)
    data = cell_data(f)
    data["stations"][1]["window_start_x_mm"] = 1000.0  # station_1 ends at 1050
    msgs = messages(f, data)
    assert any(
        m.startswith(f"{SHOWN}: stations[1].window_start_x_mm = 1000")
        and "overlaps stations[0]" in m
        for m in msgs
    ), msgs


def test_touching_windows_are_accepted_but_a_travel_into_the_neighbour_is_not(
    tmp_path: Path,
) -> None:
    f = _stations_file(tmp_path)
    data = cell_data(f)
    data["stations"][1]["window_start_x_mm"] = 1050.0  # touches station_1's end
    data["stations"][1]["window_end_x_mm"] = 1750.0
    msgs = messages(f, data)
    # station_1's X travel reaches 40 mm beyond 1050: into the neighbour's window now
    assert any(
        m.startswith(f"{SHOWN}: axes.x.max_mm") and "reaches into stations[1]'s window" in m
        for m in msgs
    ), msgs
    data["axes"]["x"]["max_mm"] = 640.0  # travel 410..1050: ends where the neighbour starts
    data["axes"]["x2"]["min_mm"] = 0.0
    data["axes"]["x2"]["offset_mm"] = 1050.0
    data["axes"]["x2"]["max_mm"] = 700.0
    data["axes"]["x2"]["park_mm"] = 10.0
    assert messages(f, data) == []


def test_a_station_needs_axes_of_its_own(tmp_path: Path) -> None:
    f = _stations_file(tmp_path)
    data = cell_data(f)
    data["stations"][2]["axes"]["y"] = "y2"
    data["stations"][3]["axes"]["z"] = "z9"
    data["stations"][0]["water_jet"] = 7
    msgs = messages(f, data)
    assert any("stations[2].axes.y = y2: axis already used by stations[1]" in m for m in msgs)
    assert any("stations[3].axes.z = z9: must name an axis of axes" in m for m in msgs)
    assert any("axes.y3 = y3: belongs to no station" in m for m in msgs)
    assert any(
        "stations[1].water_jet = 7: bit already used by stations[0].water_jet" in m for m in msgs
    ), msgs


def test_a_cycle_the_bus_cannot_carry_is_refused(tmp_path: Path) -> None:
    f = _stations_file(tmp_path)
    data = cell_data(f)
    # every node on the first bus: twelve axes at 4 ms load it 79 %
    data["buses"] = data["buses"][:1]
    for node in data["nodes"]:
        node["bus"] = data["buses"][0]["name"]
    data["cycle"]["period_us"] = 4000
    data["cycle"]["housekeeping_period_us"] = 100000
    msgs = messages(f, data)
    assert any(
        m.startswith(f"{SHOWN}: cycle.period_us = 4000: the worst-case load of bus")
        and "must stay below 60%" in m
        for m in msgs
    ), msgs
