"""``python -m sim_hw``: every field device of the cell, in real time, on the cell's buses.

    python -m sim_hw --cell config/cell.yaml \\
        [--bus-interface udp_multicast --bus-channel 239.74.163.2] \\
        [--objects N --seed S] [--third-party-eds] [--control /tmp/sim.sock] \\
        [--omit-node NAME ...] [--cameras sim --camera-socket DIR [--camera-workers N]]

A cell of several buses is played on all of them by the one loop (one python-can bus
each). ``--bus-channel`` then gives one channel per bus, comma-separated, or the first
bus's, the others counting up from its last number (``239.74.163.2`` for four buses:
groups .2 to .5; ``vcan0``: vcan0 to vcan3).

``--third-party-eds`` makes every axis drive load ``../shared/data/eds/cia402_drive.eds``
(relative to the project root) instead of ``config/eds/sim_axis.eds``. ``--control``
serves fault injection (see :mod:`sim_hw.control`). ``--omit-node NAME`` (repeatable)
leaves node NAME of the cell out, so another device (e.g. a third-party drive or its
simulator) can take its place on the bus. ``--cameras sim`` serves the rig's cameras
on Unix sockets in ``--camera-socket DIR`` (see :mod:`sim_hw.camserver`), rendering
ahead in ``--camera-workers`` processes. SIGTERM/SIGINT stop it cleanly.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
import threading
from pathlib import Path

import can
import numpy as np

from drivers.bus import BusOpenError, open_bus
from drivers.config import BusInterface, NodeRole
from sim_hw.control import ControlServer
from sim_hw.machine import MachineFileError, load_machine, with_bus
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import SimPlant
from sim_hw.runner import Stalls, run_realtime
from sim_hw.truthlog import TruthLog

THIRD_PARTY_EDS = Path("..") / "shared" / "data" / "eds" / "cia402_drive.eds"
DEFAULT_GAP_MM = (40.0, 120.0)
GC_GEN0_THRESHOLD = 700
SWITCH_INTERVAL_S = 0.0005
GC_GEN1_THRESHOLD = 10
GC_GEN2_THRESHOLD = 1_000_000
"""Garbage collection thresholds under ``--rt-priority`` (Python's defaults: 700, 10, 10)."""


def set_fifo(priority: int) -> str:
    """Put this thread under ``SCHED_FIFO`` at ``priority``; what happened, in words."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as err:
        return f"not applied: {err}"
    return f"SCHED_FIFO priority {priority}"


def third_party_eds_path(project_root: str | Path) -> Path:
    """Where the third-party drive EDS is expected: ``<root>/../shared/data/eds/``."""
    return (Path(project_root) / THIRD_PARTY_EDS).resolve()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_hw", description=__doc__.splitlines()[0])
    p.add_argument("--cell", default="config/cell.yaml")
    p.add_argument(
        "--bus-interface", choices=[b.value for b in BusInterface if b.value != "lockstep"]
    )
    p.add_argument(
        "--bus-channel",
        help="several buses: one channel per bus (comma-separated), or the first bus's,"
        " the others counting up from its last number",
    )
    p.add_argument("--objects", type=int, default=0, help="number of tubers on the belt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--third-party-eds", action="store_true")
    p.add_argument("--control", help="Unix socket path for fault injection")
    p.add_argument(
        "--omit-node",
        action="append",
        default=[],
        metavar="NAME",
        help="do not play node NAME of the cell (another device takes its place); repeatable",
    )
    p.add_argument("--encoder-initial-count", type=int, default=0)
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="run under SCHED_FIFO at priority N (1-99), like field devices that never stall;"
        " below the controller's scan thread",
    )
    p.add_argument(
        "--camera-dir", help="write one file per camera exposure here (ground truth, oracle mode)"
    )
    p.add_argument("--gap-mm", type=float, nargs=2, default=DEFAULT_GAP_MM, metavar=("MIN", "MAX"))
    p.add_argument(
        "--truth-log",
        metavar="FILE",
        help="at exit write the true belt travel, tool position, jet and spindle of every"
        " millisecond and the objects' placements to FILE (.npz, for scoring the run)",
    )
    p.add_argument(
        "--cameras",
        choices=("none", "sim"),
        default="none",
        help="sim: serve the rig's cameras (rendered images) on --camera-socket",
    )
    p.add_argument("--camera-socket", metavar="DIR", help="folder of the camera sockets camN.sock")
    p.add_argument("--camera-workers", type=int, default=2, metavar="N", help="render processes")
    p.add_argument(
        "--camera-tolerance-counts",
        type=int,
        default=50,
        metavar="C",
        help="deliver the image rendered ahead if the trigger came within C encoder counts"
        " of its predicted position, else render again (0: always exact)",
    )
    p.add_argument(
        "--camera-lookahead-s",
        type=float,
        default=3.0,
        metavar="S",
        help="render an object when it is this long (at the belt speed) from the cameras",
    )
    p.add_argument(
        "--camera-prerender",
        type=float,
        default=None,
        metavar="MM_S",
        help="render every object ahead from the start (the plant knows them from its seed),"
        " at the positions predicted for a belt at MM_S; keeps real time on few cores",
    )
    p.add_argument(
        "--camera-max-delay-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="send an exposure not rendered MS after it as a failed frame ('render late'),"
        " so later frames are not held up (0: wait for it)",
    )
    p.add_argument(
        "--camera-trigger-offset-mm",
        type=float,
        default=0.0,
        metavar="MM",
        help="the recipe's cameras.trigger_offset_mm (where the first exposure is expected)",
    )
    p.add_argument("--camera-recipe", default="potato", help="recipe name (the skin palette)")
    args = p.parse_args(argv)
    if args.cameras == "sim" and not args.camera_socket:
        print("sim_hw: --cameras sim needs --camera-socket DIR", file=sys.stderr)
        return 2
    if args.camera_workers < 1 or args.camera_tolerance_counts < 0:
        print("sim_hw: --camera-workers >= 1 and --camera-tolerance-counts >= 0", file=sys.stderr)
        return 2
    try:
        cell = with_bus(load_machine(args.cell), args.bus_interface, args.bus_channel)
    except (MachineFileError, ValueError) as exc:
        print(f"sim_hw: {exc}", file=sys.stderr)
        return 2
    unknown = sorted(set(args.omit_node) - {n.name for n in cell.nodes})
    if unknown:
        print(
            f"sim_hw: --omit-node {', '.join(unknown)}: not a node of {args.cell}"
            f" (nodes: {', '.join(n.name for n in cell.nodes)})",
            file=sys.stderr,
        )
        return 2
    axis_eds: dict[str, Path] = {}
    if args.third_party_eds:
        eds = third_party_eds_path(cell.base_dir)
        if not eds.is_file():
            print(f"sim_hw: --third-party-eds: {eds} not found", file=sys.stderr)
            return 2
        axis_eds = {n.name: eds for n in cell.nodes if n.role is NodeRole.AXIS}
    objects = generate_objects(
        np.random.default_rng(args.seed),
        args.objects,
        ProductRange(),
        DefectMix(),
        tuple(args.gap_mm),
    )
    buses: list[can.BusABC] = []
    try:
        for b in cell.all_buses:
            buses.append(open_bus(b))
    except BusOpenError as exc:
        print(f"sim_hw: {exc}", file=sys.stderr)
        for opened in buses:
            opened.shutdown()
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    plant = SimPlant(
        cell,
        buses,
        objects=objects,
        axis_eds=axis_eds,
        encoder_initial_count=args.encoder_initial_count,
        omit_nodes=args.omit_node,
    )
    control = ControlServer(args.control, plant) if args.control else None
    truth_files = None
    if args.camera_dir:
        from sim_hw.cameras import TruthCameraWriter

        truth_files = TruthCameraWriter(plant, args.camera_dir, cell.layout.camera_x_mm)
    cameras = None
    if args.cameras == "sim":
        from sim_hw.camserver import serve_cameras

        calibration = cell.resolve(cell.cameras.calibration_file)
        try:
            cameras = serve_cameras(
                plant,
                args.camera_socket,
                calibration=str(calibration),
                workers=args.camera_workers,
                seed=args.seed,
                recipe=args.camera_recipe,
                trigger_offset_mm=args.camera_trigger_offset_mm,
                tolerance_counts=args.camera_tolerance_counts,
                lookahead_s=args.camera_lookahead_s,
                prerender_mm_s=args.camera_prerender,
                max_delay_ms=args.camera_max_delay_ms,
            )
        except OSError as exc:
            print(f"sim_hw: --camera-socket {args.camera_socket}: {exc}", file=sys.stderr)
            if truth_files is not None:
                truth_files.close()
            for opened in buses:
                opened.shutdown()
            return 2
    if cameras is not None and control is not None:
        control.extra["camera"] = cameras.command
    if args.rt_priority is not None:
        # After the helper processes (exposure files, camera workers) have started:
        # they must not inherit the loop's real-time priority.
        print(f"sim_hw: sched_fifo: {set_fifo(args.rt_priority)}", flush=True)
        # The loop takes the interpreter lock back from sim_hw's other threads (camera
        # server) within half a millisecond, not the default 5 ms.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
    omitted = f" (omitted: {', '.join(sorted(plant.omitted))})" if plant.omitted else ""
    on = ", ".join(f"{b.interface} {b.channel}" for b in cell.all_buses)
    print(f"sim_hw: {len(plant.nodes)} nodes on {on}{omitted}", flush=True)
    if args.rt_priority is not None:
        # No full collection in the loop: what exists now is never scanned again, and
        # the oldest generation is collected only after a million younger ones.
        gc.collect()
        gc.freeze()
        gc.set_threshold(GC_GEN0_THRESHOLD, GC_GEN1_THRESHOLD, GC_GEN2_THRESHOLD)
    stalls = Stalls()
    truth_log = TruthLog(plant) if args.truth_log else None
    try:
        run_realtime(
            plant,
            buses,
            control=control,
            stop=stop,
            duration_s=args.duration,
            stalls=stalls,
            on_tick=truth_log.tick if truth_log is not None else None,
        )
    finally:
        if truth_log is not None:
            truth_log.save(args.truth_log)
            print(f"sim_hw: truth log {truth_log.rows} rows in {args.truth_log}", flush=True)
        print(f"sim_hw: stalls {json.dumps(stalls.summary())}", flush=True)
        if control is not None:
            control.close()
        if truth_files is not None:
            problem = truth_files.close()
            print(
                f"sim_hw: exposure files {truth_files.sent} sent,"
                f" {truth_files.dropped} dropped (writer behind)"
                + (f"; {problem}" if problem else ""),
                flush=True,
            )
        if cameras is not None:
            cameras.close()
            print(f"sim_hw: cameras {json.dumps(cameras.summary())}", flush=True)
        for opened in buses:
            opened.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
