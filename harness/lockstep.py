"""Controller master and simulated plant wired together in lockstep, in one thread.

:class:`LockstepRig` owns a virtual time line (integer ns), a
:class:`~drivers.lockstep.LockstepHub`, the plant on one endpoint and the master's
bus on another. It is the smallest harness for tests and benchmarks; the cell's
``controller simulate`` can use it or wire the same parts to its own virtual clock:

    rig = LockstepRig(cell, objects=objs, trace_path="trace.log")
    rig.start_up()
    for _ in range(n):
        image = rig.master.read(rig.now_ns)
        rig.master.write(command_from(image), rig.now_ns)
        rig.advance_cycle()          # virtual time += period, plant steps to it
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

from controller.configuration.cell import BusConfig, BusInterface, CellConfig
from drivers.bus import TraceRecorder, open_bus
from drivers.canopen.master import CellMaster, StartupReport
from drivers.lockstep import LockstepHub
from drivers.units import NS_PER_S, NS_PER_US
from sim_hw.objects import TuberSpec
from sim_hw.plant import SimPlant


def lockstep_cell(cell: CellConfig) -> CellConfig:
    """``cell`` with every bus a lockstep bus (channel ``lockstep``, or the bus's name
    when the cell has several)."""
    if not cell.buses:
        return dataclasses.replace(cell, bus=BusConfig(BusInterface.LOCKSTEP, "lockstep"))
    buses = tuple(
        dataclasses.replace(b, interface=BusInterface.LOCKSTEP, channel=b.name, options={})
        for b in cell.buses
    )
    return dataclasses.replace(cell, bus=buses[0], buses=buses)


class LockstepBuses:
    """One :class:`~drivers.lockstep.LockstepHub` per bus of a cell, each with the plant's
    endpoint and the master's.

    Args:
        cell: the machine (a cell of :func:`lockstep_cell`).
        now_ns: the virtual time the hubs stamp frames with.
    """

    def __init__(self, cell: CellConfig, now_ns: Callable[[], int]) -> None:
        self.hubs = [LockstepHub(now_ns) for _ in cell.all_buses]
        self.plant = [hub.connect("plant") for hub in self.hubs]
        """The plant's endpoint of each bus."""
        self.master = [
            open_bus(b, hub=hub) if b.interface is BusInterface.LOCKSTEP else hub.connect("master")
            for b, hub in zip(cell.all_buses, self.hubs, strict=True)
        ]
        """The master's endpoint of each bus."""

    def shutdown(self) -> None:
        for bus in (*self.master, *self.plant):
            bus.shutdown()


class LockstepRig:
    """Master + plant on a lockstep hub per bus with a virtual clock.

    Args:
        cell: the machine; its buses are replaced by lockstep buses.
        objects: tubers for the plant.
        trace_path: record every frame the master sends and receives there.
        axis_eds: per node name, an EDS the simulated device loads instead.
        encoder_initial_count: encoder count at belt travel 0.
        boot_delay_ns: devices power on this long after t = 0.
    """

    def __init__(
        self,
        cell: CellConfig,
        *,
        objects: Sequence[TuberSpec] = (),
        trace_path: str | Path | None = None,
        axis_eds: dict[str, Path] | None = None,
        encoder_initial_count: int = 0,
        boot_delay_ns: int = 0,
    ) -> None:
        self.cell = lockstep_cell(cell)
        self.now_ns = 0
        self.period_ns = cell.cycle.period_us * NS_PER_US
        self.buses = LockstepBuses(self.cell, self._now)
        self.hub = self.buses.hubs[0]
        self.plant_bus = self.buses.plant[0]
        self.plant = SimPlant(
            self.cell,
            self.buses.plant,
            objects=objects,
            axis_eds=axis_eds,
            encoder_initial_count=encoder_initial_count,
            boot_delay_ns=boot_delay_ns,
        )
        self.trace = TraceRecorder(trace_path) if trace_path is not None else None
        self.master_bus = self.buses.master[0]
        self.master = CellMaster(self.cell, self.buses.master, trace=self.trace)

    def _now(self) -> int:
        return self.now_ns

    def wait(self, seconds: float) -> None:
        """Advance virtual time by ``seconds`` and step the plant (the master's wait_fn)."""
        self.now_ns += max(1, round(seconds * NS_PER_S))
        self.plant.step(self.now_ns)

    def start_up(self) -> StartupReport:
        """Run the master's start-up on the virtual clock."""
        return self.master.start_up(self._now, self.wait)

    def advance_cycle(self) -> None:
        """Virtual time += one cycle period; the plant steps to it."""
        self.now_ns += self.period_ns
        self.plant.step(self.now_ns)

    def close(self) -> None:
        """Close the trace file and the endpoints."""
        if self.trace is not None:
            self.trace.close()
        self.buses.shutdown()
