"""One scan of the cell: read the field, run the cell logic, write the field.

    image = master.read(now_ns)             # FieldImage: TPDOs, EMCY, heartbeats
    inputs = adapter(image, faults)         # CellInputs (machine frame M)
    outputs = cell.update(inputs)           # CellOutputs
    master.write(builder(outputs), t_ns)    # SYNC, RPDOs, heartbeat

:class:`Scan` is that sequence, written once. The daemon's scan process
(:mod:`controller.ops.scan_process`) and the lockstep run (:mod:`harness.simulate`)
both run it as their scheduler's ``scan`` task; they differ only in the clock the
write is stamped with and in what the harness looks at between the inputs and the
update (its operator and its vision stand-in).
"""

from __future__ import annotations

from collections.abc import Callable

from controller.cell.controller import CellController
from controller.cell.fieldbus_adapter import CommandBuilder, InputAdapter
from controller.cell.io import CellInputs
from controller.configuration.cell import CellConfig
from controller.runtime.scheduler import SchedulerFault
from drivers.canopen.master import CellMaster

FaultSource = Callable[[], list[SchedulerFault]]
"""The scheduler's faults since the last scan (``Scheduler.drain_faults``)."""
InputsHook = Callable[[CellInputs], None]
WriteClock = Callable[[], int]


def _no_faults() -> list[SchedulerFault]:
    return []


class Scan:
    """The scan body: ``master.read`` -> inputs -> ``cell.update`` -> ``master.write``.

    Args:
        cell: the machine (axis offsets and I/O bits of the adapter and builder).
        master: the CANopen master, started up.
        ctrl: the cell logic.
        faults: the scheduler's faults, handed to the cell as readable text.
        write_clock: the time the write is stamped with; None: the scan's own time
            (lockstep). In real time the SYNC goes out when it really does (a late
            scan sends it late), and the master measures the encoder's travel and the
            belt velocity between real SYNCs; a SYNC sent more than half a period
            late gives the cell its outputs' slot (``outputs_sent_late``); outputs a
            whole period late or more are not sent (``CellMaster.skip_write``).
        before_update: called with the inputs before the cell sees them (the harness
            steps its operator and its vision stand-in's clock there).
    """

    def __init__(
        self,
        cell: CellConfig,
        master: CellMaster,
        ctrl: CellController,
        *,
        faults: FaultSource | None = None,
        write_clock: WriteClock | None = None,
        before_update: InputsHook | None = None,
    ) -> None:
        self.master = master
        self.ctrl = ctrl
        self.adapter = InputAdapter(cell)
        self.builder = CommandBuilder(cell)
        self._faults: FaultSource = faults if faults is not None else _no_faults
        self._write_clock = write_clock
        self._before_update = before_update
        self._period_ns = cell.cycle.period_us * 1000
        self._half_period_ns = self._period_ns // 2
        self.writes_skipped = 0
        """Scans whose outputs were not sent (held up a period or more before the write)."""

    @property
    def t0_ns(self) -> int | None:
        """Time that is ``t_s = 0`` of the cell (None: the first scan's)."""
        return self.adapter.t0_ns

    @t0_ns.setter
    def t0_ns(self, value: int | None) -> None:
        self.adapter.t0_ns = value

    def __call__(self, now_ns: int) -> CellInputs:
        """One scan at ``now_ns`` (ns on the scan's clock); returns its inputs."""
        master = self.master
        img = master.read(now_ns)
        drained = self._faults()
        text = tuple(f"{f.task}: {f.kind.value}: {f.detail}" for f in drained) if drained else ()
        inputs = self.adapter(img, text)
        hook = self._before_update
        if hook is not None:
            hook(inputs)
        out = self.ctrl.update(inputs)
        clock = self._write_clock
        if clock is None:
            master.write(self.builder(out), now_ns)
            return inputs
        sent_ns = clock()
        if sent_ns - now_ns >= self._period_ns:
            # Held up between the read and the write for a whole period or more: these
            # outputs are for a slot that has passed and the drives went on along their
            # last step meanwhile. Sent now they would step back; nothing goes out, and
            # the next scan counts the slots lost and bridges them.
            master.skip_write(now_ns)
            self.writes_skipped += 1
            return inputs
        master.write(self.builder(out), sent_ns)
        # A SYNC sent more than half a period into its slot reaches the drives nearer
        # to the next one: the cell's outputs took that slot, which is then no gap.
        if sent_ns - now_ns >= self._half_period_ns:
            self.ctrl.outputs_sent_late(1)
        return inputs
