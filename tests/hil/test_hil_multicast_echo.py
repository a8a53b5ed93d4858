"""HIL: on udp_multicast a bus does not receive its own frames back (counted once)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.hil.conftest import MULTICAST_GROUP, PYTHON, HilNamespace

pytestmark = pytest.mark.hil

SCRIPT = """
import json, sys, time
import can
from controller.configuration.cell import BusConfig, BusInterface
from drivers.bus import TraceRecorder, open_bus
from drivers.busload import frame_bits_worst

cfg = BusConfig(BusInterface.UDP_MULTICAST, sys.argv[1])
master, device = open_bus(cfg), open_bus(cfg)
trace = TraceRecorder(sys.argv[2])
t = 0
for k in range(20):
    msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    master.send(msg)
    trace.record(msg, t, rx=False)
    if k % 2 == 0:
        device.send(can.Message(arbitration_id=0x181, data=bytes([k]) * 4, is_extended_id=False))
    t += 2_000_000
deadline = time.monotonic() + 1.0
got_master, got_device = [], []
while time.monotonic() < deadline:
    m = master.recv(0.01)
    if m is not None:
        got_master.append(m.arbitration_id)
        trace.record(m, t, rx=True)
    d = device.recv(0.0)
    if d is not None:
        got_device.append(d.arbitration_id)
trace.close()
master.shutdown()
device.shutdown()
print(json.dumps({"master": got_master, "device": got_device}))
"""


def test_own_frames_are_not_received_again(hil: HilNamespace, tmp_path: Path) -> None:
    trace = tmp_path / "trace.log"
    proc = hil.spawn(
        [PYTHON, "-c", SCRIPT, MULTICAST_GROUP, str(trace)], name="echo", rt_priority=None
    )
    assert proc.stdout is not None
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, hil.stderr("echo")
    got = json.loads(out.strip().splitlines()[-1])
    assert got["master"] == [0x181] * 10  # the device's frames, not its own SYNCs
    assert got["device"] == [0x080] * 20
    lines = trace.read_text().splitlines()
    assert sum(line.endswith(" T") for line in lines) == 20
    assert sum(line.endswith(" R") for line in lines) == 10


GROUPS_SCRIPT = """
import json, sys, time
import can
from controller.configuration.cell import BusConfig, BusInterface
from drivers.bus import open_bus

groups = sys.argv[1:]
# Two processes' ends of each bus: a sender and a listener per group, all on one port.
senders = [open_bus(BusConfig(BusInterface.UDP_MULTICAST, g)) for g in groups]
listeners = [open_bus(BusConfig(BusInterface.UDP_MULTICAST, g)) for g in groups]
for k, bus in enumerate(senders):
    bus.send(can.Message(arbitration_id=0x100 + k, data=b"", is_extended_id=False))
heard = [[] for _ in groups]
deadline = time.monotonic() + 0.5
while time.monotonic() < deadline:
    for k, bus in enumerate(listeners):
        m = bus.recv(0.0)
        if m is not None:
            heard[k].append(m.arbitration_id)
    time.sleep(0.001)
for bus in senders + listeners:
    bus.shutdown()
print(json.dumps(heard))
"""


def test_each_bus_hears_only_its_own_group(hil: HilNamespace, tmp_path: Path) -> None:
    """A cell of several buses on the namespace's groups (239.74.163.2, .3, .4): python-can
    binds them all to one port, yet no bus hears another's frames."""
    base = MULTICAST_GROUP.rsplit(".", 1)[0]
    groups = [f"{base}.{2 + k}" for k in range(3)]
    proc = hil.spawn([PYTHON, "-c", GROUPS_SCRIPT, *groups], name="groups", rt_priority=None)
    assert proc.stdout is not None
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, hil.stderr("groups")
    heard = json.loads(out.strip().splitlines()[-1])
    assert heard == [[0x100], [0x101], [0x102]]
