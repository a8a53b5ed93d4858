"""sim_hw nodes: the shortcuts of the cyclic path change nothing on the bus."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.configuration.cell import CellConfig, load_cell
from drivers.canopen.cia402 import DriveRequest
from drivers.canopen.image import AxisCommand, BeltCommand, FieldCommand, Outputs
from harness.lockstep import LockstepRig
from sim_hw.devices import AxisDrive, BeltDrive, Encoder, IoModule
from sim_hw.node import SimNode, Value, _write_hooks

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config/cell-one-gantry.yaml")


def _run(cell: CellConfig, trace: Path, *, tick_always: bool) -> None:
    rig = LockstepRig(cell, trace_path=trace)
    if tick_always:
        for node in rig.plant.nodes.values():
            node.tick_every_step = True
    rig.start_up()
    m = rig.master
    for i in range(1500):
        img = m.read(rig.now_ns)
        # Cycles 600-899: the master sends nothing (its heartbeat stops, the drives'
        # and the I/O module's consumers time out), then it resets the faults.
        if not 600 <= i < 900:
            req = DriveRequest.FAULT_RESET if 900 <= i < 910 else DriveRequest.ENABLE
            axes = {
                n: AxisCommand(a.position_mm + 0.002 * (i % 200), req) for n, a in img.axes.items()
            }
            m.write(
                FieldCommand(axes, BeltCommand(300.0, req), Outputs(led=i % 50 < 25)), rig.now_ns
            )
        rig.advance_cycle()
    rig.close()


def test_skipped_ticks_give_the_trace_of_ticking_every_step(
    cell: CellConfig, tmp_path: Path
) -> None:
    _run(cell, tmp_path / "skip.log", tick_always=False)
    _run(cell, tmp_path / "always.log", tick_always=True)
    skip = (tmp_path / "skip.log").read_bytes()
    assert skip == (tmp_path / "always.log").read_bytes()
    # The consumers timed out while the master was silent: EMCY 0x8130 (heartbeat).
    assert b"#3081" in skip


def test_write_hooks_only_where_on_write_is_declared_with_them() -> None:
    assert _write_hooks(AxisDrive) == AxisDrive.write_hooks
    assert _write_hooks(BeltDrive) == BeltDrive.write_hooks
    assert _write_hooks(IoModule) == IoModule.write_hooks
    assert _write_hooks(Encoder) is None
    assert _write_hooks(SimNode) is None

    class Observed(AxisDrive):
        def on_write(self, index: int, sub: int, value: Value) -> None:
            super().on_write(index, sub, value)

    assert _write_hooks(Observed) is None
