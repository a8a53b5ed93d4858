"""The operations process and the scan process meet only through shared memory.

The scan side (:class:`controller.ops.scan_process.ScanSide`) is built here on a
virtual bus without starting its scheduler; one housekeeping round
(:meth:`ScanSide.exchange`) takes what the operations side (:class:`Blocks`) put in
the rings and answers, as in the daemon.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controller.cell.statemachine import CellState
from controller.configuration.cell import load_cell, with_bus
from controller.configuration.recipe import load_recipe
from controller.goals import InspectionStatus, ObjectInspection
from controller.ipc import records as rec
from controller.ipc.recipe import encode_recipe
from controller.ops.daemon import Blocks
from controller.ops.scan_process import ScanSide, ScanSpec
from drivers.bus import open_bus
from drivers.canopen.master import CellMaster

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def sides() -> Iterator[tuple[Blocks, ScanSide]]:
    cell = with_bus(
        load_cell(ROOT / "config/cell-one-gantry.yaml"), "virtual", f"exchange-{os.getpid()}"
    )
    recipe = load_recipe(ROOT / "config/recipes/potato.yaml")
    blocks = Blocks.create(f"test{os.getpid()}")
    bus = open_bus(cell.bus)
    spec = ScanSpec(cell, recipe, blocks.names, "oracle", None, "kv", os.getppid())
    side = ScanSide(spec, [bus], CellMaster(cell, bus), None)
    try:
        yield blocks, side
    finally:
        side.planner.close()
        side.close_blocks()
        bus.shutdown()
        blocks.close()


def replies(blocks: Blocks) -> list[rec.CommandReply]:
    out = []
    for payload in blocks.events.drain(1000):
        item = rec.decode(payload)
        if isinstance(item, rec.CommandReply):
            out.append(item)
    return out


def test_commands_reach_the_cell_and_come_back_answered(sides: tuple[Blocks, ScanSide]) -> None:
    blocks, side = sides
    for rid, code in enumerate((rec.CommandCode.START, rec.CommandCode.RESET, 99), start=1):
        assert blocks.commands.put_record(rec.COMMAND, rec.CommandRecord(int(code), rid))
    side.exchange()
    got = replies(blocks)
    assert [(r.request_id, r.result) for r in got] == [
        (1, rec.ReplyResult.REFUSED),
        (2, rec.ReplyResult.OK),
        (3, rec.ReplyResult.UNKNOWN),
    ]
    assert got[0].text == "cannot start in state STOPPED (reset first)"
    assert got[1].state == rec.PackMLState.STOPPED  # the reset is taken at the next scan
    st = rec.STATUS.unpack(blocks.status.read() or b"")
    assert st.substate == "STOPPED" and st.state == rec.PackMLState.STOPPED
    assert st.last_request_id == 3 and st.counters["commands"] == 3


def test_a_recipe_arrives_as_a_record_and_switches_by_its_generation(
    sides: tuple[Blocks, ScanSide],
) -> None:
    blocks, side = sides
    apple = load_recipe(ROOT / "config/recipes/apple.yaml")
    assert blocks.recipes.put(encode_recipe(apple, 7))
    blocks.commands.put_record(
        rec.COMMAND,
        rec.CommandRecord(int(rec.CommandCode.RECIPE), 1, recipe="apple", recipe_generation=7),
    )
    blocks.commands.put_record(
        rec.COMMAND,
        rec.CommandRecord(int(rec.CommandCode.RECIPE), 2, recipe="apple", recipe_generation=8),
    )
    side.exchange()
    got = replies(blocks)
    assert got[0].result == rec.ReplyResult.OK
    assert got[1].result == rec.ReplyResult.REFUSED and "not received" in got[1].text
    assert side.ctrl.snapshot()["pending_recipe"] == "apple"


def test_captures_go_out_and_inspections_come_in_with_their_surface(
    sides: tuple[Blocks, ScanSide],
) -> None:
    blocks, side = sides
    from controller.cell.sequencer import CaptureRecord, Exposure

    cap = CaptureRecord(
        5,
        10.0,
        1000,
        Exposure(60.0, 6000, 0.1),
        Exposure(70.0, 7000, 0.12),
        Exposure(80.0, 8000, 0.14),
        500.0,
        "potato",
    )
    side.on_capture(cap)  # the cell's capture callback
    side.exchange()
    got = [rec.CAPTURE.unpack(p) for p in blocks.captures.drain(10)]
    assert [(c.object_id, c.led.counts, c.recipe) for c in got] == [(5, 7000, "potato")]
    pts = np.arange(30, dtype=np.float64).reshape(10, 3)
    ref = blocks.surface.put(pts)
    insp = ObjectInspection(5, InspectionStatus.OK, (), source="oracle")
    assert blocks.inspections.put_record(rec.INSPECTION, rec.InspectionMessage(insp, ref))
    side.exchange()
    taken = side.source.poll()
    assert [i.object_id for i in taken] == [5]
    assert taken[0].surface_mm is not None and np.array_equal(taken[0].surface_mm, pts)


def test_a_full_event_ring_drops_and_counts_and_the_scan_goes_on(
    sides: tuple[Blocks, ScanSide],
) -> None:
    blocks, side = sides
    capacity = blocks.events.pending()  # 0: nothing read yet
    assert capacity == 0
    for _ in range(3000):  # more than the ring holds; nobody reads meanwhile
        side.ctrl.note_recipe_refused("x", ["refused"])  # one event each
    side.exchange()
    st = rec.STATUS.unpack(blocks.status.read() or b"")
    assert st.counters["events_dropped"] > 0
    assert side.events.dropped == st.counters["events_dropped"]
    kept = len(blocks.events.drain(1 << 16))
    assert kept + side.events.dropped == 3000
    assert side.ctrl.sm.state is CellState.STOPPED


def test_a_speed_command_sets_the_belt_setpoint_or_is_refused_with_its_reason(
    sides: tuple[Blocks, ScanSide],
) -> None:
    blocks, side = sides
    speed = int(rec.CommandCode.SPEED)
    for rid, mm_s in enumerate((320.0, 900.0, 100.0), start=1):
        assert blocks.commands.put_record(rec.COMMAND, rec.CommandRecord(speed, rid, value=mm_s))
    side.exchange()
    got = replies(blocks)
    assert [(r.request_id, r.result) for r in got] == [
        (1, rec.ReplyResult.OK),
        (2, rec.ReplyResult.REFUSED),
        (3, rec.ReplyResult.REFUSED),
    ]
    assert got[1].text == "speed 900 mm/s outside [200, 500] (recipe potato)"
    assert got[2].text == "speed 100 mm/s outside [200, 500] (recipe potato)"
    st = rec.STATUS.unpack(blocks.status.read() or b"")
    assert st.belt_set_mm_s == 320.0 and side.ctrl.speed_mm_s == 320.0
    # Not while the cell aborts (nor stops): the reason names the state.
    side.ctrl.request_abort()
    side.ctrl.sm.state = CellState.ABORTED
    assert blocks.commands.put_record(rec.COMMAND, rec.CommandRecord(speed, 4, value=300.0))
    side.exchange()
    assert [r.text for r in replies(blocks)] == ["cannot change the belt speed in state ABORTED"]
    assert side.ctrl.speed_mm_s == 320.0
