"""``controller bench bus``: load measured from a recorded lockstep trace."""

from __future__ import annotations

import argparse
from pathlib import Path

from harness.bench.bus import configure, measure, measure_buses, record_lockstep

ROOT = Path(__file__).resolve().parents[2]


def test_bus_load_of_the_cell_from_a_trace(tmp_path: Path) -> None:
    trace = tmp_path / "trace.log"
    record_lockstep(str(ROOT / "config/cell-one-gantry.yaml"), trace, 0.4)
    result = measure(trace, 1_000_000)
    assert result["cycle_us"] == 2000.0
    assert result["frames_per_cycle_by_id"]["0x080"] == 1.0
    assert result["load_exact"] <= result["load_worst_case_stuffing"] < 0.6
    assert result["meets_target"]


def test_each_bus_of_the_shipped_cell_measured_on_its_own(tmp_path: Path) -> None:
    trace = tmp_path / "trace.log"
    record_lockstep(str(ROOT / "config/cell.yaml"), trace, 0.2)
    result = measure_buses(trace, {}, 1_000_000)
    buses = result["buses"]
    assert sorted(buses) == ["can0", "can1", "can2", "can3"]
    for figures in buses.values():
        assert figures["cycle_us"] == 4000.0  # the shipped cycle
        assert figures["frames_per_cycle_by_id"]["0x080"] == 1.0  # one SYNC per bus
        assert figures["meets_target"]
    # The first bus carries the belt, encoder and I/O module besides its gantry.
    assert buses["can0"]["bits_per_cycle_worst"] > buses["can1"]["bits_per_cycle_worst"]
    assert result["load_worst_case_stuffing"] == buses["can0"]["load_worst_case_stuffing"] < 0.6
    assert result["meets_target"]


def test_cli_options() -> None:
    parser = argparse.ArgumentParser()
    configure(parser)
    args = parser.parse_args(["--trace", "x.log", "--json"])
    assert args.trace == "x.log" and args.json
