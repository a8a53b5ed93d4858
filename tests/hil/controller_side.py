"""Controller side of the HIL tests: CellMaster in real time on the cell's bus.

    python tests/hil/controller_side.py --cell config/cell-one-gantry.yaml \\
        --bus-interface udp_multicast --bus-channel 239.74.163.2 --scenario move --seconds 4

Prints one JSON object per line: ``startup`` (report), ``enabled`` (all axes in
operation enabled, with the time since the first boot-up), ``belt_at_speed``,
``fault`` (each fault), ``move_done``, and ``summary`` at the end. Scenarios: ``hold``
(enable and hold position), ``move`` (a jerk-limited 3-axis move with Ruckig).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from ruckig import InputParameter, OutputParameter, Result, Ruckig  # noqa: E402

from controller.configuration.cell import BusConfig, BusInterface, load_cell  # noqa: E402
from drivers.bus import TraceRecorder, open_bus  # noqa: E402
from drivers.canopen.cia402 import DriveRequest  # noqa: E402
from drivers.canopen.image import AxisCommand, BeltCommand, FieldCommand, Outputs  # noqa: E402
from drivers.canopen.master import CellMaster, StartupError  # noqa: E402

BELT_MM_S = 300.0
MOVE_GOALS = ((450.0, 60.0, 40.0), (120.0, 240.0, 160.0))


def emit(event: str, **fields: object) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cell", default=str(ROOT / "config/cell-one-gantry.yaml"))
    p.add_argument("--bus-interface", required=True)
    p.add_argument("--bus-channel", required=True)
    p.add_argument("--scenario", choices=("hold", "move"), default="hold")
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--trace")
    args = p.parse_args()
    cell = load_cell(args.cell)
    cell = dataclasses.replace(
        cell, bus=BusConfig(BusInterface(args.bus_interface), args.bus_channel, cell.bus.bitrate)
    )
    bus = open_bus(cell.bus)
    trace = TraceRecorder(args.trace, start_ns=time.monotonic_ns()) if args.trace else None
    master = CellMaster(cell, bus, trace=trace)
    t0 = time.monotonic_ns()
    try:
        report = master.start_up(time.monotonic_ns, time.sleep)
    except StartupError as exc:
        emit("startup_failed", error=str(exc))
        bus.shutdown()
        return 3
    emit(
        "startup",
        ms=(report.finished_ns - report.started_ns) / 1e6,
        warnings=list(report.warnings),
        load=report.bus_load.load,
        sdo=report.sdo_transfers,
    )
    period_ns = cell.cycle.period_us * 1000
    names = ("x", "y", "z")
    otg = Ruckig(3, period_ns / 1e9)
    inp, out = InputParameter(3), OutputParameter(3)
    inp.max_velocity = [cell.axes[n].max_velocity_mm_s for n in names]
    inp.max_acceleration = [cell.axes[n].max_acceleration_mm_s2 for n in names]
    inp.max_jerk = [cell.axes[n].max_jerk_mm_s3 for n in names]
    moving = False
    goal = 0
    setpoint: list[float] = []
    enabled_at = speed_at = None
    faults = 0
    cycles = late = 0
    max_fe = 0.0
    end = t0 + int(args.seconds * 1e9)
    deadline = time.monotonic_ns()
    while True:
        now = time.monotonic_ns()
        if now >= end:
            break
        img = master.read(now)
        cycles += 1
        for f in img.faults:
            faults += 1
            emit(
                "fault",
                device=f.device,
                node_id=f.node_id,
                code=f.code,
                value=f.value,
                cycle=img.cycle,
                s_since_start=(now - t0) / 1e9,
                kind=f.kind.value,
                text=f.text,
            )
        if enabled_at is None and img.all_axes_enabled:
            enabled_at = now
            emit("enabled", s_since_start=(now - t0) / 1e9)
        if speed_at is None and abs(img.belt.velocity_mm_s - BELT_MM_S) < 2.0:
            speed_at = now
            emit("belt_at_speed", s_since_start=(now - t0) / 1e9)
        if enabled_at is not None:
            max_fe = max(max_fe, *(abs(a.following_error_mm) for a in img.axes.values()))
        if args.scenario == "move" and enabled_at is not None and not moving and goal == 0:
            moving = True
            inp.current_position = [img.axes[n].position_mm for n in names]
            inp.current_velocity = [0.0] * 3
            inp.current_acceleration = [0.0] * 3
            inp.target_position = list(MOVE_GOALS[0])
        if moving:
            result = otg.update(inp, out)
            setpoint = list(out.new_position)
            out.pass_to_input(inp)
            if result == Result.Finished:
                goal += 1
                if goal < len(MOVE_GOALS):
                    inp.target_position = list(MOVE_GOALS[goal])
                else:
                    moving = False
                    emit("move_done", s_since_start=(now - t0) / 1e9)
            axes = {n: AxisCommand(setpoint[i]) for i, n in enumerate(names)}
        elif setpoint and goal >= len(MOVE_GOALS):
            axes = {n: AxisCommand(setpoint[i]) for i, n in enumerate(names)}
        else:
            axes = {n: AxisCommand(a.position_mm, DriveRequest.ENABLE) for n, a in img.axes.items()}
        master.write(FieldCommand(axes, BeltCommand(BELT_MM_S), Outputs()), now)
        deadline += period_ns
        now = time.monotonic_ns()
        if now > deadline + period_ns:
            late += 1
            deadline = now
        else:
            time.sleep(max(0.0, (deadline - now) / 1e9))
    final = {n: round(a.position_mm, 3) for n, a in img.axes.items()}
    emit(
        "summary",
        cycles=cycles,
        late=late,
        faults=faults,
        max_following_error_mm=max_fe,
        positions=final,
        enabled=img.all_axes_enabled,
    )
    if trace is not None:
        trace.close()
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
