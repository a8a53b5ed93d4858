"""``controller bench cycle``: the cyclic scheduler against a floor loop and a sleep loop.

One process, one run, three loops with the same cycle body:

(a) ``scheduler``: the project's :class:`~controller.runtime.scheduler.Scheduler`
    in real time, the scan task in the fast thread (SCHED_FIFO, affinity,
    mlockall, gc frozen and disabled, spin tail) and a housekeeping task in the
    slow thread that does the controlled ``gc.collect(0)`` the product needs.
(b) ``floor``: a bare loop, absolute deadline (``next += period``) slept with
    ``clock_nanosleep(TIMER_ABSTIME)`` plus the same spin tail, the same
    real-time set-up, no scheduler and no second thread. It has the same overrun
    rule (skip to the next slot) so lost cycles compare.
(c) ``sleep``: a naive loop, ``body(); time.sleep(period)`` in a plain thread
    with no real-time set-up. Its lateness is the oversleep of each
    ``time.sleep`` (wake-up minus call time minus period), and its lost cycles
    are the slots it fell behind a fixed grid through drift.

The body (:class:`CanScanBody`) is the shape of the controller's scan on
python-can's ``virtual`` interface, two bus objects on one channel in this
process: read what the devices answered to the last SYNC (``recv(0)`` until
empty, ``struct.unpack_from``), step the targets by the nominal period, pack
SYNC plus RPDOs into preallocated frames with ``struct.pack_into`` and send
them. The devices' side runs at the end of the same body (drain the frames,
answer with TPDOs), so the measured execution time covers both sides; the
controller's share alone is reported as ``controller_exec_us``.

By default the loops are interleaved: slices of ``--slice-s`` seconds in the
order a, b, c, repeated until each loop has run ``--seconds``, and their
statistics merged. On a shared machine this exposes the three loops to the
same load. ``--order sequential`` runs each loop for ``--seconds`` in one go.
The run takes about three times ``--seconds``.

Output: the per-loop statistics (microseconds), the ratios scheduler / floor,
the targets (scheduler p99.9 lateness within 1.3x the floor's, body p99
execution time under 15 % of the period, no lost cycles) and the real-time
report. ``--json`` prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from controller.runtime import rtsetup
from controller.runtime.clock import DEFAULT_SPIN_US, MonotonicClock
from controller.runtime.housekeeping import GcCollector
from controller.runtime.scheduler import (
    PRIORITY_MAX,
    PRIORITY_MIN,
    Scheduler,
    SchedulerConfig,
    TaskContext,
    TaskSpec,
)
from controller.runtime.stats import Histogram, TaskStats
from drivers.units import NS_PER_MS, NS_PER_S, NS_PER_US

US_PER_S = 1_000_000

DEFAULT_PERIOD_US = 2_000
DEFAULT_SECONDS = 30.0
DEFAULT_SLICE_S = 1.0
DEFAULT_FRAMES = 8
DEFAULT_REPLIES = 4
DEFAULT_HOUSEKEEPING_US = 100_000
START_MARGIN_NS = 5_000_000
"""First release of the floor and sleep loops after their thread is set up, ns."""
JOIN_SLACK_S = 5.0
"""Time allowed beyond a slice for a loop thread to end, s."""

STALL_US = 1_000
"""Wake-ups this late (us) or later are counted as stalls in the summary."""
TARGET_LATENESS_RATIO = 1.3
TARGET_EXEC_FRACTION = 0.15
TARGET_LOST_CYCLES = 0

# CANopen COB-IDs (CiA 301) and CiA 402 words used by the representative body.
COB_SYNC = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
CONTROLWORD_ENABLE_OPERATION = 0x000F
STATUSWORD_OPERATION_ENABLED = 0x0027
VELOCITY_COUNTS_S = 10_000
"""Target velocity of every simulated axis, encoder counts per second."""

PDO = struct.Struct("<Hi2x")
"""Controlword or statusword (u16), position (i32), padding: 8 bytes."""


class CanScanBody:
    """A representative scan: read TPDOs, step targets by ``dt``, send SYNC and RPDOs.

    Frames are preallocated ``can.Message`` objects whose ``bytearray`` data is
    packed in place. Both bus objects are on one python-can ``virtual`` channel.

    Attributes:
        controller_exec: histogram of the controller's share of each call, ns.
        frames_received: TPDOs the controller read in total.
    """

    def __init__(
        self, channel: str, frames: int = DEFAULT_FRAMES, replies: int = DEFAULT_REPLIES
    ) -> None:
        """Open the two bus ends and preallocate the frames.

        Args:
            channel: virtual channel name, one per body.
            frames: frames the controller sends per cycle (SYNC + ``frames - 1`` RPDOs).
            replies: TPDOs the devices answer per cycle (one per axis).

        Raises:
            ValueError: fewer than 2 frames or no replies.
        """
        if frames < 2 or replies < 1:
            raise ValueError(f"frames = {frames}, replies = {replies}: need >= 2 and >= 1")
        self.ctrl = can.Bus(interface="virtual", channel=channel)
        self.plant = can.Bus(interface="virtual", channel=channel)
        self.sync = can.Message(arbitration_id=COB_SYNC, data=bytearray(), is_extended_id=False)
        self.rpdos = [
            can.Message(
                arbitration_id=COB_RPDO1 + node, data=bytearray(PDO.size), is_extended_id=False
            )
            for node in range(1, frames)
        ]
        self.tpdos = [
            can.Message(
                arbitration_id=COB_TPDO1 + node, data=bytearray(PDO.size), is_extended_id=False
            )
            for node in range(1, replies + 1)
        ]
        self.targets = [0] * frames
        self.actual = [0] * (replies + 1)
        self.controller_exec = Histogram()
        self.frames_received = 0

    def __call__(self, ctx: TaskContext) -> None:
        """One cycle: the controller's read-update-write, then the devices' answer."""
        t0 = time.monotonic_ns()
        # read: TPDOs answering the previous SYNC
        recv = self.ctrl.recv
        unpack = PDO.unpack_from
        actual = self.actual
        msg = recv(0.0)
        while msg is not None:
            _status, position = unpack(msg.data)
            actual[msg.arbitration_id - COB_TPDO1] = position
            self.frames_received += 1
            msg = recv(0.0)
        # update: integer target step from the nominal period
        step = int(VELOCITY_COUNTS_S * ctx.dt_s)
        targets = self.targets
        # write: SYNC, then the RPDOs
        send = self.ctrl.send
        send(self.sync)
        pack = PDO.pack_into
        for i, frame in enumerate(self.rpdos):
            targets[i] += step
            pack(frame.data, 0, CONTROLWORD_ENABLE_OPERATION, targets[i])
            send(frame)
        self.controller_exec.add(time.monotonic_ns() - t0)
        # the devices: take the frames off the bus, answer with their TPDOs
        precv = self.plant.recv
        while precv(0.0) is not None:
            pass
        psend = self.plant.send
        for i, frame in enumerate(self.tpdos):
            pack(frame.data, 0, STATUSWORD_OPERATION_ENABLED, targets[i])
            psend(frame)

    def drain(self) -> None:
        """Drop frames left on both ends (between loops)."""
        while self.ctrl.recv(0.0) is not None:
            pass
        while self.plant.recv(0.0) is not None:
            pass

    def shutdown(self) -> None:
        """Close both bus ends."""
        self.ctrl.shutdown()
        self.plant.shutdown()


@dataclass(frozen=True)
class BenchSettings:
    """What one benchmark run uses (all times as named)."""

    period_us: int
    seconds: float
    order: str
    slice_s: float
    spin_us: int
    fifo_priority: int | None
    cpus: tuple[int, ...]
    mlockall: bool
    housekeeping_us: int
    frames: int
    replies: int


def _run_thread(target: Callable[[], None], name: str, timeout_s: float) -> None:
    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        raise RuntimeError(f"loop thread {name} did not end within {timeout_s} s")


def run_scheduler_slice(
    s: BenchSettings, body: CanScanBody, seconds: float
) -> tuple[TaskStats, TaskStats | None, rtsetup.RtReport | None, int]:
    """Loop (a) for ``seconds`` (s); returns scan stats, housekeeping stats, RT report, faults."""
    config = SchedulerConfig(
        base_tick_us=s.period_us,
        spin_us=s.spin_us,
        fifo_priority=s.fifo_priority,
        cpu_affinity=s.cpus,
        mlockall=s.mlockall,
    )
    sched = Scheduler(config, MonotonicClock())
    sched.add_task(TaskSpec("scan", s.period_us, PRIORITY_MAX, body))
    if s.housekeeping_us > 0:
        hk_period = math.ceil(s.housekeeping_us / s.period_us) * s.period_us
        sched.add_task(TaskSpec("housekeeping", hk_period, PRIORITY_MIN, GcCollector(0)))
    sched.start()
    try:
        time.sleep(seconds)
    finally:
        if not sched.stop(timeout_s=JOIN_SLACK_S):
            raise RuntimeError("scheduler did not stop")
    hk = sched.task_stats("housekeeping") if s.housekeeping_us > 0 else None
    faults = len(sched.drain_faults())
    return sched.task_stats("scan"), hk, sched.rt_report(), faults


def run_floor_slice(
    s: BenchSettings, body: CanScanBody, seconds: float
) -> tuple[TaskStats, list[rtsetup.RtStep]]:
    """Loop (b) for ``seconds`` (s): bare absolute deadline + spin, same RT set-up."""
    stats = TaskStats()
    steps: list[rtsetup.RtStep] = []
    period = s.period_us * NS_PER_US
    ctx = TaskContext("floor", 0, s.period_us / US_PER_S)

    def loop() -> None:
        steps.extend(rtsetup.apply_thread_rt(s.fifo_priority, s.cpus))
        clock = MonotonicClock(s.spin_us)
        now = time.monotonic_ns
        release = now() + START_MARGIN_NS
        end = release + int(seconds * NS_PER_S)
        cycle = 0
        while release < end:
            clock.sleep_until(release)
            start = now()
            ctx.now_ns = release
            ctx.cycle = cycle
            body(ctx)
            stop = now()
            advance = (stop - release + period - 1) // period
            if advance < 1:
                advance = 1
            stats.record(start - release, stop - start, advance - 1)
            release += advance * period
            cycle += 1

    proc = rtsetup.ProcessRt()
    steps.extend(proc.apply(s.mlockall, "freeze_disable", rtsetup.DEFAULT_SWITCH_INTERVAL_US))
    try:
        _run_thread(loop, "floor", seconds + JOIN_SLACK_S)
    finally:
        proc.restore()
    return stats, steps


def run_sleep_slice(s: BenchSettings, body: CanScanBody, seconds: float) -> tuple[TaskStats, int]:
    """Loop (c) for ``seconds`` (s): ``body(); time.sleep(period)``; returns stats, drift ns."""
    stats = TaskStats()
    period = s.period_us * NS_PER_US
    period_s = s.period_us / US_PER_S
    ctx = TaskContext("sleep", 0, period_s)
    drift = [0]

    def loop() -> None:
        now = time.monotonic_ns
        first = now()
        end = first + int(seconds * NS_PER_S)
        lost_so_far = 0
        cycle = 0
        wake = first
        while wake < end:
            request = now()
            time.sleep(period_s)
            wake = now()
            start = wake
            ctx.now_ns = wake
            ctx.cycle = cycle
            body(ctx)
            stop = now()
            cycle += 1
            behind = wake - (first + cycle * period)
            lost_now = max(0, behind // period)
            lost = lost_now - lost_so_far if lost_now > lost_so_far else 0
            stats.record(wake - (request + period), stop - start, lost)
            lost_so_far = max(lost_so_far, lost_now)
            drift[0] = behind

    _run_thread(loop, "sleep", seconds + JOIN_SLACK_S)
    return stats, drift[0]


def _loop_summary(stats: TaskStats) -> dict[str, object]:
    snap = stats.snapshot()
    out = {
        key: snap[key]
        for key in (
            "cycles",
            "overruns",
            "lost_cycles",
            "longest_overrun_streak",
            "lateness_us",
            "exec_us",
        )
    }
    out[f"wakeups_late_{STALL_US}us_or_more"] = stats.lateness.count_at_least_us(STALL_US)
    return out


def _ratio(a: object, b: object) -> float | None:
    if isinstance(a, int | float) and isinstance(b, int | float) and b > 0:
        return round(a / b, 3)
    return None


def _pick(snap: dict[str, object], hist: str, key: str) -> object:
    inner = snap[hist]
    assert isinstance(inner, dict)
    return inner[key]


def run_bench(s: BenchSettings) -> dict[str, object]:
    """Run the three loops and return the JSON-ready result."""
    bodies = {
        name: CanScanBody(f"bench-cycle-{name}", s.frames, s.replies)
        for name in ("scheduler", "floor", "sleep")
    }
    sched_stats = TaskStats()
    hk_stats = TaskStats()
    floor_stats = TaskStats()
    sleep_stats = TaskStats()
    rt_report: rtsetup.RtReport | None = None
    floor_steps: list[rtsetup.RtStep] = []
    faults = 0
    drift_ns = 0
    load_before = os.getloadavg()
    started = time.monotonic()
    if s.order == "interleaved":
        n_slices = max(1, math.ceil(s.seconds / s.slice_s))
        slice_s = s.seconds / n_slices
    else:
        n_slices, slice_s = 1, s.seconds
    try:
        for _ in range(n_slices):
            bodies["scheduler"].drain()
            scan, hk, rt_report, n_faults = run_scheduler_slice(s, bodies["scheduler"], slice_s)
            sched_stats.merge(scan)
            if hk is not None:
                hk_stats.merge(hk)
            faults += n_faults
            bodies["floor"].drain()
            floor, floor_steps = run_floor_slice(s, bodies["floor"], slice_s)
            floor_stats.merge(floor)
            bodies["sleep"].drain()
            sleep, drift = run_sleep_slice(s, bodies["sleep"], slice_s)
            sleep_stats.merge(sleep)
            drift_ns += drift
    finally:
        for body in bodies.values():
            body.shutdown()
    elapsed_s = time.monotonic() - started

    loops: dict[str, dict[str, object]] = {
        "scheduler": _loop_summary(sched_stats),
        "floor": _loop_summary(floor_stats),
        "sleep": _loop_summary(sleep_stats),
    }
    for name, body in bodies.items():
        loops[name]["controller_exec_us"] = body.controller_exec.snapshot()
    loops["scheduler"]["faults"] = faults
    if s.housekeeping_us > 0:
        loops["scheduler"]["housekeeping"] = _loop_summary(hk_stats)
    loops["sleep"]["drift_ms"] = drift_ns / NS_PER_MS

    a, b = loops["scheduler"], loops["floor"]
    ratios: dict[str, float | None] = {}
    for key in ("p50", "p99", "p99_9", "max"):
        ratios[f"lateness_{key}"] = _ratio(
            _pick(a, "lateness_us", key), _pick(b, "lateness_us", key)
        )
    for key in ("p50", "p99", "p99_9"):
        ratios[f"exec_{key}"] = _ratio(_pick(a, "exec_us", key), _pick(b, "exec_us", key))

    p99_exec = _pick(a, "exec_us", "p99")
    exec_fraction = round(p99_exec / s.period_us, 4) if isinstance(p99_exec, int | float) else None
    ctrl_p99 = _pick(a, "controller_exec_us", "p99")
    ctrl_fraction = round(ctrl_p99 / s.period_us, 4) if isinstance(ctrl_p99, int | float) else None
    lost = a["lost_cycles"]
    lat_ratio = ratios["lateness_p99_9"]
    targets = {
        "lateness_p99_9_ratio": {
            "limit": TARGET_LATENESS_RATIO,
            "value": lat_ratio,
            "met": lat_ratio is not None and lat_ratio <= TARGET_LATENESS_RATIO,
        },
        "exec_p99_fraction_of_period": {
            "limit": TARGET_EXEC_FRACTION,
            "value": exec_fraction,
            "met": exec_fraction is not None and exec_fraction < TARGET_EXEC_FRACTION,
        },
        "scheduler_lost_cycles": {
            "limit": TARGET_LOST_CYCLES,
            "value": lost,
            "met": lost == TARGET_LOST_CYCLES,
        },
    }
    return {
        "benchmark": "cycle",
        "settings": {
            "period_us": s.period_us,
            "seconds_per_loop": s.seconds,
            "order": s.order,
            "slices": n_slices,
            "slice_s": round(slice_s, 3),
            "spin_us": s.spin_us,
            "fifo_priority": s.fifo_priority,
            "cpus": list(s.cpus),
            "mlockall": s.mlockall,
            "housekeeping_us": s.housekeeping_us,
            "body": (
                f"python-can virtual bus: read TPDOs, send SYNC + {s.frames - 1} RPDOs, "
                f"devices answer {s.replies} TPDOs"
            ),
        },
        "elapsed_s": round(elapsed_s, 1),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "loops": loops,
        "ratios_scheduler_over_floor": ratios,
        "targets": targets,
        "controller_exec_p99_fraction_of_period": ctrl_fraction,
        "rt": {
            "scheduler": rt_report.to_dict() if rt_report is not None else None,
            "floor_steps": [step.to_dict() for step in floor_steps],
        },
    }


def _fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def format_text(result: dict[str, object]) -> str:
    """The result as a short table."""
    loops = result["loops"]
    assert isinstance(loops, dict)
    keys = ("p50", "p99", "p99_9", "max")
    head = (
        "lateness us p50/p99/p99.9/max      exec us p50/p99/p99.9/max        cycles lost "
        f"late>={STALL_US}us"
    )
    lines = [f"{'loop':<10} {head}"]
    for name, snap in loops.items():
        lat = "/".join(_fmt(_pick(snap, "lateness_us", k)) for k in keys)
        exe = "/".join(_fmt(_pick(snap, "exec_us", k)) for k in keys)
        stalls = snap[f"wakeups_late_{STALL_US}us_or_more"]
        lines.append(
            f"{name:<10} {lat:<34} {exe:<32} {snap['cycles']:>6} {snap['lost_cycles']:>4} {stalls}"
        )
    lines.append("")
    lines.append("scheduler / floor: " + json.dumps(result["ratios_scheduler_over_floor"]))
    targets = result["targets"]
    assert isinstance(targets, dict)
    for name, t in targets.items():
        state = "met" if t["met"] else "NOT met"
        lines.append(f"target {name}: {_fmt(t['value'])} (limit {t['limit']}) {state}")
    rt = result["rt"]
    assert isinstance(rt, dict)
    report = rt["scheduler"]
    if isinstance(report, dict):
        for step in report["steps"]:
            state = "applied" if step["applied"] else "not applied"
            lines.append(f"rt {step['name']:<16} {state:<12} {step['detail']}")
    return "\n".join(lines)


def _default_cpus() -> tuple[int, ...]:
    allowed = sorted(os.sched_getaffinity(0))
    return (allowed[-1],) if len(allowed) > 1 else ()


def _parse_cpus(text: str) -> tuple[int, ...]:
    if text == "auto":
        return _default_cpus()
    if text in ("", "none"):
        return ()
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"--cpus = {text!r}: must be auto, none or a comma-separated list of CPU numbers"
        ) from err


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``controller bench cycle``."""
    parser.add_argument("--period-us", type=int, default=DEFAULT_PERIOD_US, help="cycle period, us")
    parser.add_argument(
        "--seconds", type=float, default=DEFAULT_SECONDS, help="run time of each loop, s"
    )
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument(
        "--order",
        choices=("interleaved", "sequential"),
        default="interleaved",
        help="slices of the three loops in turn, or each loop in one go",
    )
    parser.add_argument(
        "--slice-s", type=float, default=DEFAULT_SLICE_S, help="slice length when interleaved, s"
    )
    parser.add_argument("--spin-us", type=int, default=DEFAULT_SPIN_US, help="spin tail, us")
    parser.add_argument(
        "--fifo-priority",
        type=int,
        default=rtsetup.DEFAULT_FIFO_PRIORITY,
        help="SCHED_FIFO priority of the cycle thread (0 = SCHED_OTHER)",
    )
    parser.add_argument(
        "--cpus",
        type=_parse_cpus,
        default="auto",
        help="CPUs for the cycle thread: auto (the last allowed CPU), none, or a list",
    )
    parser.add_argument("--no-mlockall", action="store_true", help="do not lock memory")
    parser.add_argument(
        "--housekeeping-us",
        type=int,
        default=DEFAULT_HOUSEKEEPING_US,
        help="period of the scheduler's gc housekeeping task, us (0 = none)",
    )
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames sent per cycle")
    parser.add_argument(
        "--replies", type=int, default=DEFAULT_REPLIES, help="frames read back per cycle"
    )


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print it; 0 on success, 2 on bad arguments."""
    if args.period_us <= 0 or args.seconds <= 0 or args.slice_s <= 0:
        print("--period-us, --seconds and --slice-s must be > 0", file=sys.stderr)
        return 2
    settings = BenchSettings(
        period_us=args.period_us,
        seconds=args.seconds,
        order=args.order,
        slice_s=args.slice_s,
        spin_us=args.spin_us,
        fifo_priority=args.fifo_priority if args.fifo_priority > 0 else None,
        cpus=args.cpus,
        mlockall=not args.no_mlockall,
        housekeeping_us=args.housekeeping_us,
        frames=args.frames,
        replies=args.replies,
    )
    result = run_bench(settings)
    print(json.dumps(result, indent=2) if args.json else format_text(result))
    return 0
