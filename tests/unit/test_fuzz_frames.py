"""Random CAN frames into the master's receive path: never a crash, and a fault only
where a frame means one.

The master is in its cyclic phase on a lockstep hub with nothing but a fuzzing
endpoint: every cycle that endpoint puts random frames on the bus (ids near the
cell's COB-IDs and anywhere in the 11- and 29-bit ranges, any length, random
payloads, error frames, remote frames), then the cycle's ``read()`` runs and must
return an image. Faults are checked against what the frames mean:

* instantaneous faults (EMCY, node reset, bus error) need a frame of this cycle
  that carries them: an EMCY from a cell node with a non-zero code, a boot-up
  heartbeat, an error frame; and each such frame does produce its fault;
* faults from decoded process data (drive fault, following error, encoder jump or
  freeze) need a TPDO of that node with a valid length to have arrived;
* missing TPDOs, lost heartbeats and a silent bus are expected (nothing else talks).

``FUZZ_FRAMES`` (environment) sets the frame count of the seeded storm; the CI
default is small, the benchmark run uses 100000.
"""

from __future__ import annotations

import os
import random
from collections.abc import Iterable
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.configuration.cell import CellConfig, load_cell
from drivers.canopen import objects as o
from drivers.canopen.image import FaultKind, FieldImage
from drivers.canopen.master import CellMaster
from drivers.lockstep import LockstepBus, LockstepHub

ROOT = Path(__file__).resolve().parents[2]
PERIOD_NS = 2_000_000
TIME_BASED = {FaultKind.TPDO_MISSING, FaultKind.HEARTBEAT_LOST, FaultKind.BUS_SILENT}
FROM_TPDO = {
    FaultKind.DRIVE_FAULT,
    FaultKind.FOLLOWING_ERROR,
    FaultKind.ENCODER_JUMP,
    FaultKind.ENCODER_FROZEN,
}
STORM_FRAMES = int(os.environ.get("FUZZ_FRAMES", "30000"))


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config" / "cell-one-gantry.yaml")


class Rig:
    """A master in its cyclic phase and a fuzzing endpoint on one lockstep hub."""

    def __init__(self, cell: CellConfig) -> None:
        self.cell = cell
        self.hub = LockstepHub()
        self.bus = self.hub.connect("master")
        self.fuzz: LockstepBus = self.hub.connect("fuzz")
        self.master = CellMaster(cell, self.bus)
        self.master._start_cyclic()  # as after start-up, without the SDO exchange
        self.ids = {n.name: n.node_id for n in cell.nodes}
        self.by_id = {n.node_id: n.name for n in cell.nodes}
        self.tpdo_len = {
            n.node_id: node.tpdo.codec.size
            for n in cell.nodes
            if (node := self.master.nodes[n.name]).tpdo is not None
        }
        self.valid_tpdo_seen: set[str] = set()
        self.cycles = 0
        self.frames = 0

    def cob_ids(self) -> list[int]:
        ids = [o.SYNC_COB_ID, o.NMT_COB_ID]
        for nid in self.by_id:
            ids += [o.EMCY_BASE + nid, o.HEARTBEAT_BASE + nid, o.SDO_TX_BASE + nid]
            ids += [base + nid for base in o.TPDO_BASES]
        return ids

    def cycle(self, frames: Iterable[can.Message]) -> FieldImage:
        sent = list(frames)
        for msg in sent:
            self.fuzz.send(msg)
        self.frames += len(sent)
        self.cycles += 1
        self.hub.time_ns += PERIOD_NS
        img = self.master.read(self.hub.time_ns)
        self.check(sent, img)
        return img

    def check(self, sent: list[can.Message], img: FieldImage) -> None:
        emcy: list[tuple[str, int]] = []
        boot: set[str] = set()
        errors = 0
        for m in sent:
            if m.is_error_frame:
                errors += 1
                continue
            if m.is_extended_id or m.is_remote_frame:
                continue  # not a CANopen frame of this cell
            cob, data = m.arbitration_id, bytes(m.data)
            nid = cob & 0x7F
            name = self.by_id.get(nid)
            if name is None:
                continue
            base = cob - nid
            if base == o.EMCY_BASE:
                code = int.from_bytes(data[:2].ljust(2, b"\0"), "little")
                if code != o.EMCY_ERROR_RESET:
                    emcy.append((name, code))
            elif base == o.HEARTBEAT_BASE and data and data[0] & 0x7F == o.NmtState.BOOT_UP:
                boot.add(name)
            elif base == o.TPDO_BASES[0] and len(data) >= self.tpdo_len.get(nid, 99):
                self.valid_tpdo_seen.add(name)
        got_emcy = [(f.device, f.code) for f in img.faults if f.kind is FaultKind.EMCY]
        assert sorted(got_emcy) == sorted(emcy)
        got_boot = {f.device for f in img.faults if f.kind is FaultKind.NODE_RESET}
        assert got_boot == boot
        bus_errors = [f for f in img.faults if f.kind is FaultKind.BUS_ERROR]
        assert (len(bus_errors) == 1) == (errors > 0)
        if errors:
            assert bus_errors[0].value == errors
        for f in img.faults:
            if f.kind in FROM_TPDO:
                assert f.device in self.valid_tpdo_seen, f
            else:
                assert f.kind in TIME_BASED | {
                    FaultKind.EMCY,
                    FaultKind.NODE_RESET,
                    FaultKind.BUS_ERROR,
                }, f
        assert img.cycle == self.master.cycle


def random_frame(rng: random.Random, known: list[int]) -> can.Message:
    kind = rng.random()
    if kind < 0.05:
        return can.Message(is_error_frame=True, arbitration_id=rng.randrange(0x800), data=b"")
    extended = kind < 0.15
    if extended:
        cob = rng.randrange(1 << 29)
    elif kind < 0.75:
        cob = rng.choice(known)
    else:
        cob = rng.randrange(0x800)
    remote = rng.random() < 0.05
    n = rng.randrange(9)
    data = b"" if remote else bytes(rng.randrange(256) for _ in range(n))
    return can.Message(
        arbitration_id=cob,
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=n,
        data=data,
    )


@st.composite
def frames(draw: st.DrawFn, known: list[int]) -> can.Message:
    kind = draw(st.sampled_from(["error", "known", "any", "extended", "remote"]))
    if kind == "error":
        return can.Message(is_error_frame=True, arbitration_id=0, data=b"")
    if kind == "extended":
        cob = draw(st.integers(0, (1 << 29) - 1))
    elif kind == "known":
        cob = draw(st.sampled_from(known))
    else:
        cob = draw(st.integers(0, 0x7FF))
    if kind == "remote":
        return can.Message(
            arbitration_id=cob, is_remote_frame=True, dlc=draw(st.integers(0, 8)), data=b""
        )
    data = draw(st.binary(min_size=0, max_size=8))
    return can.Message(arbitration_id=cob, is_extended_id=kind == "extended", data=data)


def test_random_frame_storm_never_crashes(cell: CellConfig) -> None:
    rig = Rig(cell)
    rng = random.Random(8)
    known = rig.cob_ids()
    while rig.frames < STORM_FRAMES:
        rig.cycle(random_frame(rng, known) for _ in range(rng.randrange(1, 40)))
    assert rig.frames >= STORM_FRAMES
    print(f"\nFUZZ frames={rig.frames} cycles={rig.cycles}")


_RIG = Rig(load_cell(ROOT / "config" / "cell-one-gantry.yaml"))
"""One master for every example: its state carries over, as on a long-running bus."""


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.lists(frames(_RIG.cob_ids()), max_size=12), min_size=1, max_size=12))
def test_random_frames_cycle_by_cycle(cycles: list[list[can.Message]]) -> None:
    for sent in cycles:
        _RIG.cycle(sent)


def test_a_short_or_remote_tpdo_is_not_a_tpdo(cell: CellConfig) -> None:
    """Frames on a TPDO's COB-ID without the mapped length do not feed supervision."""
    rig = Rig(cell)
    cob = o.TPDO_BASES[0] + rig.ids["axis_x"]
    missing = cell.master.tpdo_missing_cycles
    kinds: list[tuple[FaultKind, str]] = []
    for k in range(missing + 1):
        frame = (
            can.Message(arbitration_id=cob, is_remote_frame=True, data=b"")
            if k % 2
            else can.Message(arbitration_id=cob, data=b"\x27")
        )
        img = rig.cycle([frame])
        kinds += [(f.kind, f.device) for f in img.faults]
    assert (FaultKind.TPDO_MISSING, "axis_x") in kinds


def test_extended_id_frames_are_not_cell_frames(cell: CellConfig) -> None:
    """A 29-bit frame whose id equals a cell COB-ID (EMCY, boot-up) is someone else's."""
    rig = Rig(cell)
    nid = rig.ids["axis_y"]
    img = rig.cycle(
        [
            can.Message(arbitration_id=o.EMCY_BASE + nid, is_extended_id=True, data=b"\x10\x23"),
            can.Message(arbitration_id=o.HEARTBEAT_BASE + nid, is_extended_id=True, data=b"\0"),
        ]
    )
    assert not [f for f in img.faults if f.kind in (FaultKind.EMCY, FaultKind.NODE_RESET)]
