"""``controller bench bus``: bus load of the cell measured from a recorded CAN trace.

    controller bench bus --trace FILE [--bitrate 1000000] --json
    controller bench bus --record FILE [--seconds 2]     # record a lockstep run first

The load is the bits on the wire between the first and the last SYNC of the trace
(the cyclic phase; start-up SDO traffic comes before the first SYNC) divided by that
time and the bit rate. Bits are counted twice: with the stuff bits each frame really
needs (exact CRC-15 and stuffing) and with worst-case stuffing. Prints one JSON object.

A trace of a cell of several buses names each frame's bus in its channel column: every
bus is measured on its own (``buses``: the figures of each, at its bit rate from the
cell file), and the top level gives the highest load and whether every bus meets the
target.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any, Final

import can

from drivers.busload import (
    ERROR_FRAME_BITS,
    LOAD_WARN,
    frame_bits_exact,
    frame_bits_worst,
)
from drivers.canopen.objects import SYNC_COB_ID

DEFAULT_CELL: Final = "config/cell.yaml"
DEFAULT_SECONDS: Final = 2.0
BELT_MM_S: Final = 300.0
TOP_IDS: Final = 16


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trace", help="canutils .log / .asc / .blf trace to measure")
    parser.add_argument("--record", help="record a lockstep run of the cell to this file first")
    parser.add_argument(
        "--seconds",
        type=float,
        default=DEFAULT_SECONDS,
        help="length of the recorded run (s of virtual time)",
    )
    parser.add_argument("--cell", default=DEFAULT_CELL)
    parser.add_argument("--bitrate", type=int, help="bit/s (default: the cell's)")
    parser.add_argument("--json", action="store_true", help="print JSON (the only format)")


def record_lockstep(cell_path: str, trace: Path, seconds: float) -> float:
    """Run the cell (master + sim_hw) in lockstep, belt running and a 3-axis move.

    Returns how many times faster than real time the cyclic part ran (master read and
    write, hub, plant; with the trace being written).
    """
    import time

    from controller.configuration.cell import load_cell
    from drivers.canopen.cia402 import DriveRequest
    from drivers.canopen.image import AxisCommand, BeltCommand, FieldCommand, Outputs
    from harness.lockstep import LockstepRig

    cell = load_cell(cell_path)
    rig = LockstepRig(cell, trace_path=trace)
    rig.start_up()
    cycles = round(seconds * 1e6 / cell.cycle.period_us)
    wall0 = time.perf_counter()
    for k in range(cycles):
        img = rig.master.read(rig.now_ns)
        axes = {}
        for name, a in img.axes.items():
            acfg = cell.axes[name]
            span = acfg.max_mm - acfg.min_mm
            # A slow triangle over a third of the stroke: the PDO payloads change.
            phase = (k % 1000) / 1000.0
            tri = 2 * phase if phase < 0.5 else 2 - 2 * phase
            target = acfg.park_mm + (tri - 0.5) * span / 3.0
            target = min(max(target, acfg.min_mm), acfg.max_mm)
            axes[name] = AxisCommand(
                target if a.operation_enabled else a.position_mm, DriveRequest.ENABLE
            )
        outputs = Outputs(camera_trigger=k % 25 == 0, laser=(k // 25) % 2 == 0)
        rig.master.write(FieldCommand(axes, BeltCommand(BELT_MM_S), outputs), rig.now_ns)
        rig.advance_cycle()
    wall = time.perf_counter() - wall0
    rig.close()
    return cycles * cell.cycle.period_us / 1e6 / wall


def trace_channels(trace: Path) -> list[str]:
    """The channels of ``trace``'s lines, in the order they first appear."""
    seen: dict[str, None] = {}
    for msg in can.LogReader(str(trace)):
        seen.setdefault(str(msg.channel), None)
    return list(seen)


def measure(trace: Path, bitrate: int, channel: str | None = None) -> dict[str, Any]:
    """Load figures of the cyclic part of ``trace`` (only the lines of ``channel``, if
    given)."""
    syncs: list[float] = []
    frames: list[tuple[float, int, int, int]] = []  # (t, id, exact bits, worst bits)
    for msg in can.LogReader(str(trace)):
        if channel is not None and str(msg.channel) != channel:
            continue
        if msg.is_error_frame:
            frames.append((msg.timestamp, -1, ERROR_FRAME_BITS, ERROR_FRAME_BITS))
            continue
        data = bytes(msg.data or b"")
        exact = frame_bits_exact(msg.arbitration_id, data, msg.is_extended_id, msg.is_remote_frame)
        worst = frame_bits_worst(len(data), msg.is_extended_id)
        frames.append((msg.timestamp, msg.arbitration_id, exact, worst))
        if msg.arbitration_id == SYNC_COB_ID and not msg.is_rx:
            syncs.append(msg.timestamp)
    if len(syncs) < 2:
        raise SystemExit(f"{trace}: fewer than 2 SYNC frames sent: no cyclic phase to measure")
    t0, t1 = syncs[0], syncs[-1]
    window = [f for f in frames if t0 <= f[0] < t1]
    duration = t1 - t0
    n_cycles = len(syncs) - 1
    bits_exact = sum(f[2] for f in window)
    bits_worst = sum(f[3] for f in window)
    by_id = Counter(f[1] for f in window)
    return {
        "trace": str(trace),
        "bitrate": bitrate,
        "cycles": n_cycles,
        "cycle_us": round(duration / n_cycles * 1e6, 1),
        "duration_s": round(duration, 6),
        "frames": len(window),
        "frames_per_cycle": round(len(window) / n_cycles, 3),
        "bits_per_cycle_exact": round(bits_exact / n_cycles, 1),
        "bits_per_cycle_worst": round(bits_worst / n_cycles, 1),
        "load_exact": round(bits_exact / duration / bitrate, 4),
        "load_worst_case_stuffing": round(bits_worst / duration / bitrate, 4),
        "target_load": LOAD_WARN,
        "meets_target": bits_worst / duration / bitrate < LOAD_WARN,
        "frames_per_cycle_by_id": {
            (f"0x{i:03X}" if i >= 0 else "error"): round(c / n_cycles, 3)
            for i, c in by_id.most_common(TOP_IDS)
        },
    }


def measure_buses(trace: Path, bitrates: dict[str, int], default: int) -> dict[str, Any]:
    """:func:`measure` of ``trace``; of each of its channels when it has several (the
    bit rate of each from ``bitrates`` by name, else ``default``)."""
    channels = trace_channels(trace)
    if len(channels) <= 1:
        return measure(trace, bitrates.get(channels[0], default) if channels else default)
    per_bus = {c: measure(trace, bitrates.get(c, default), c) for c in channels}
    for figures in per_bus.values():
        del figures["trace"]
    worst = max(f["load_worst_case_stuffing"] for f in per_bus.values())
    return {
        "trace": str(trace),
        "buses": per_bus,
        "load_exact": max(f["load_exact"] for f in per_bus.values()),
        "load_worst_case_stuffing": worst,
        "target_load": LOAD_WARN,
        "meets_target": all(f["meets_target"] for f in per_bus.values()),
    }


def run(args: argparse.Namespace) -> int:
    from controller.configuration.cell import load_cell
    from drivers.config import bus_label

    buses = load_cell(args.cell).all_buses
    bitrates = {bus_label(b): args.bitrate or b.bitrate for b in buses}
    default = args.bitrate or buses[0].bitrate
    if args.trace:
        trace = Path(args.trace)
        result = measure_buses(trace, bitrates, default)
    else:
        if args.record:
            trace = Path(args.record)
            speed = record_lockstep(args.cell, trace, args.seconds)
            result = measure_buses(trace, bitrates, default)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                trace = Path(tmp) / "trace.log"
                speed = record_lockstep(args.cell, trace, args.seconds)
                result = measure_buses(trace, bitrates, default)
                result["trace"] = "(temporary lockstep recording)"
        result["lockstep_x_realtime"] = round(speed, 1)
    print(json.dumps(result, indent=2))
    return 0
