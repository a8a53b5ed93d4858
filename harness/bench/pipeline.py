"""``controller bench pipeline``: the daemon's vision pipeline in real time, and the scan
while vision workers run flat out.

    controller bench pipeline [--objects 60] [--seed 1] [--scan-seconds 60] [--json]

Part 1, HIL (root; a private network namespace as the HIL tests use): ``python -m
sim_hw`` with ``--objects N --seed S --gap-mm 150 350`` (nominal gaps) and its
cameras rendered ahead (``--camera-prerender 500``), ``controller run --vision
pipeline --cameras sim:DIR`` under the shipped cell file (supervision limits as
shipped), started by the operator's reset and start; until every object has left the
window. Figures: objects inspected and uninspected by reason (``late``: the vision
deadline passed, i.e. vision latency), capture-to-goals latency p50 / p99 and its
stages, defects seen / treated / missed from the production records, scans lost.
Then the lockstep pipeline run of the same seed and gaps (``controller simulate
--vision pipeline``, same process): its objects inspected, defects treated and
removed of feasible. The real-time side is scored from sim_hw's truth log
(``--truth-log``: belt and every station's tool, jet and spindle every millisecond), a
true defect removed when a station's jet covered it while on
(``harness.scoring.realtime_removal``); feasible as the lockstep run counts it.

Part 2, scan: the project's scheduler on the scan's CPU (SCHED_FIFO, the cell file's
priority and CPU, spin tail) with the cycle bench's scan body, in slices that
alternate between the vision workers idle and flat out (``VisionWorker`` processes,
as many as the daemon starts, off the scan's CPU, inspecting a rendered bundle back
to back); per side lateness p50 / p99 / p99.9 / max and lost cycles.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import re
import sqlite3
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.ops.control import ControlClientError, request

ROOT = Path(__file__).resolve().parents[2]
CELL = ROOT / "config/cell.yaml"
"""The shipped cell (``--cell`` takes another, e.g. config/cell-one-gantry.yaml)."""
RECIPE = ROOT / "config/recipes/potato.yaml"
GAP_MM = (150.0, 350.0)
EXECUTE = ("WAIT", "APPROACH", "PROCESS", "NEXT")
RELAXED = {
    "watchdog_sensitivity": "50",
    "tpdo_missing_cycles": "50",
    "consumer_factor": "8.0",
    "max_encoder_step_mm": "100.0",
    "following_error_window_mm": "30.0",
}
"""The supervision limits of the HIL tests (``tests/hil/test_hil_daemon.py``)."""


def _status(sock: Path) -> dict[str, Any]:
    try:
        return request(sock, {"cmd": "status"}, timeout_s=2.0)
    except ControlClientError:
        return {}


def _wait_log(path: Path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.2)
    return False


def hil_part(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    from harness.bench.soak import Namespace
    from harness.simulate import UNTREATABLE

    work.mkdir(parents=True, exist_ok=True)
    cell = work / "cell.yaml"
    text = Path(args.cell).read_text().replace("eds: config/eds/", f"eds: {ROOT}/config/eds/")
    if args.limits == "relaxed":
        # As the HIL tests: a stall of the shared machine must not end the run in an
        # abort (the figures here are the vision's, not the supervision's).
        for key, value in RELAXED.items():
            text = re.sub(rf"(\n\s*{key}:)\s*[0-9.]+", rf"\1 {value}", text)
    text = text.replace("calibration_file: config/", f"calibration_file: {ROOT}/config/")
    cell.write_text(text)
    sockets = work / "cams"
    sock = work / "ctl.sock"
    db = work / "production.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    ns = Namespace(work, lifetime_s=args.objects * 6.0 + 600.0)
    out: dict[str, Any] = {}
    try:
        python = sys.executable
        ns.spawn(
            [
                python,
                "-m",
                "sim_hw",
                "--cell",
                str(cell),
                *ns.bus_args,
                "--objects",
                str(args.objects),
                "--seed",
                str(args.seed),
                "--gap-mm",
                *(str(g) for g in GAP_MM),
                "--cameras",
                "sim",
                "--camera-socket",
                str(sockets),
                "--camera-workers",
                str(args.render_workers),
                "--camera-prerender",
                "500",
                "--camera-tolerance-counts",
                str(args.tolerance_counts),
                "--camera-max-delay-ms",
                "250",
                # Field devices do not stall: below the scan (80), above the rest.
                "--rt-priority",
                "70",
                "--truth-log",
                str(work / "truth.npz"),
            ],
            "sim_hw",
        )
        t0 = time.monotonic()
        if not _wait_log(work / "sim_hw.log", "cameras prerendered", args.objects * 10.0 + 120):
            raise RuntimeError(f"sim_hw did not render ahead: {(work / 'sim_hw.log').read_text()}")
        out["prerender_s"] = round(time.monotonic() - t0, 1)
        ns.spawn(
            [
                python,
                "-m",
                "harness.cli",
                "run",
                "--cell",
                str(cell),
                "--recipe",
                str(RECIPE),
                *ns.bus_args,
                "--socket",
                str(sock),
                "--records",
                str(db),
                "--log-format",
                "json",
                "--vision",
                "pipeline",
                "--cameras",
                f"sim:{sockets}",
            ],
            "controller",
        )
        deadline = time.monotonic() + 90.0
        st: dict[str, Any] = {}
        while time.monotonic() < deadline:
            st = _status(sock)
            if (st.get("vision_service") or {}).get("ready_workers", 0) >= 1:
                break
            time.sleep(0.2)
        load_start = os.getloadavg()
        while time.monotonic() < deadline + 60.0:
            st = _status(sock)
            state = str(st.get("state"))
            if state in EXECUTE:
                break
            step = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}.get(state)
            if step is not None:
                with contextlib.suppress(ControlClientError):
                    request(sock, {"cmd": step}, timeout_s=2.0)
            time.sleep(0.1)
        t_start = time.monotonic()
        lost0 = int((st.get("cycle") or {}).get("lost", 0))
        end = t_start + args.objects * 2.0 + 60.0
        loads = []
        while time.monotonic() < end:
            st = _status(sock)
            o = st.get("objects") or {}
            loads.append(os.getloadavg()[0])
            if o.get("triggered", 0) >= args.objects and o.get("in_flight", 1) == 0:
                break
            if str(st.get("state")) not in EXECUTE:
                break
            time.sleep(0.5)
        v = st.get("vision_service") or {}
        cyc = st.get("cycle") or {}
        con = sqlite3.connect(db)
        try:
            rows = con.execute("SELECT status, COUNT(*) FROM objects GROUP BY status").fetchall()
            defects = con.execute("SELECT outcome, COUNT(*) FROM defects GROUP BY 1").fetchall()
            faults = con.execute("SELECT text FROM events WHERE kind = 'fault'").fetchall()
            untreatable = con.execute(
                "SELECT COUNT(*) FROM defects WHERE outcome = 'missed' AND reason IN (?, ?, ?)",
                sorted(str(r) for r in UNTREATABLE),
            ).fetchone()[0]
        finally:
            con.close()
        d = dict(defects)
        seen = sum(d.values()) - d.get("ignored", 0)
        out.update(
            {
                "state_at_end": st.get("state"),
                "production_s": round(time.monotonic() - t_start, 1),
                "objects": st.get("objects"),
                "object_rows": dict(rows),
                "inspected": v.get("inspected"),
                "uninspected_by": v.get("uninspected_by"),
                "uninspected_vision_latency": (v.get("uninspected_by") or {}).get("late", 0),
                "capture_to_goals_ms": v.get("capture_to_goals_ms"),
                "stages_ms": v.get("stages_ms"),
                "worker_restarts": v.get("restarts"),
                "defects": d,
                "treated_of_seen_pct": round(100.0 * d.get("treated", 0) / seen, 1)
                if seen
                else None,
                "faults": [f[0] for f in faults],
                "scans_lost": int(cyc.get("lost", 0)) - lost0,
                "lateness_p99_us": cyc.get("lateness_p99_us"),
                "lateness_max_us": cyc.get("lateness_max_us"),
                "cameras": v.get("cameras"),
                "load_avg_1min": {
                    "at_start": round(load_start[0], 2),
                    "max": round(max(loads), 2) if loads else None,
                },
            }
        )
    finally:
        ns.close()
    truth = work / "truth.npz"
    if truth.exists() and "defects" in out:
        out["removal_truth"] = _removal(args, truth, int(untreatable))
    log = work / "sim_hw.log"
    for line in log.read_text(errors="replace").splitlines() if log.exists() else []:
        if line.startswith("sim_hw: cameras {"):
            out["sim_cameras"] = json.loads(line.split(" ", 2)[2])
    return out


def _removal(args: argparse.Namespace, truth: Path, untreatable: int) -> dict[str, Any]:
    """Removed of feasible in the real-time run, by sim_hw's truth log: feasible are the
    true treatable defects less those the cell recorded as out of reach (as the
    lockstep run counts them)."""
    from controller.configuration.cell import load_cell
    from controller.configuration.recipe import load_recipe
    from harness.scoring import realtime_removal
    from sim_hw.objects import DefectMix, ProductRange, generate_objects

    cell = load_cell(args.cell)
    rcp = load_recipe(RECIPE)
    specs = generate_objects(
        np.random.default_rng(args.seed), args.objects, ProductRange(), DefectMix(), GAP_MM
    )
    tol = rcp.treatment.tolerance_mm
    r = realtime_removal(
        truth,
        specs,
        beam_height_mm=cell.layout.light_barrier_height_mm,
        window_end_x_mm=cell.layout.window_end_x_mm,
        treatment_of=lambda c: str(rcp.treatment_of(c).value),
        min_defect_diameter_mm=rcp.vision.min_defect_diameter_mm,
        jet_reach_mm=rcp.treatment.water_jet.pitch_mm / 2.0 + tol,
        mill_depth_mm=rcp.treatment.mill.depth_mm,
        tolerance_mm=tol,
    )
    feasible = max(r.true_treatable - untreatable, 0)
    return {
        "objects_through_window": r.objects_passed,
        "true_treatable": r.true_treatable,
        "removed": r.removed,
        "out_of_reach": untreatable,
        "feasible": feasible,
        "removed_of_feasible_pct": round(100.0 * r.removed / feasible, 1) if feasible else None,
        "truth_rows": r.rows,
    }


def lockstep_part(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    from controller.configuration.cell import load_cell
    from controller.configuration.recipe import load_recipe
    from harness.simulate import LockstepRun

    t0 = time.monotonic()
    run = LockstepRun(
        load_cell(args.cell),
        load_recipe(RECIPE),
        args.objects,
        args.seed,
        work / "lockstep",
        vision="pipeline",
        gap_mm=GAP_MM,
        write_files=False,
    )
    rep = run.run().report
    dfc = rep["defects"]
    seen = dfc["treated"] + dfc["missed"]
    return {
        "objects": rep["objects"],
        "objects_uninspected": rep["objects_uninspected"],
        "defects": {k: dfc[k] for k in ("true", "detected", "treated", "removed", "missed")},
        "feasible": dfc["feasible"],
        "removed_of_feasible_pct": dfc["removed_of_feasible_pct"],
        "treated_of_seen_pct": round(100.0 * dfc["treated"] / seen, 1) if seen else None,
        "wall_s": round(time.monotonic() - t0, 1),
    }


def _flat_out(stop: Any, feed: Any, ready: Any, workers: int, done: Any, cpus: list[int]) -> None:
    """A process of its own (the scan's is never shared with it, not even its
    interpreter lock): ``workers`` vision worker processes on ``cpus`` that inspect one
    bundle back to back while ``feed`` is set (idle otherwise), until ``stop``."""
    import numpy as np

    os.sched_setaffinity(0, cpus)

    from controller.configuration.recipe import load_recipe
    from controller.vision.worker import VisionWorker
    from drivers.cameras.bundle import CaptureBundle
    from sim_hw.cameras import render_object
    from sim_hw.objects import DefectMix, ProductRange, generate_objects
    from sim_hw.scene.rig import CameraRig

    calib = str(ROOT / "config/calibration/sim_rig.yaml")
    spec = generate_objects(np.random.default_rng(1), 1, ProductRange(), DefectMix(), GAP_MM)[0]
    rig = CameraRig.from_calibration(calib)
    bundle = render_object(spec, 0, 5000, 5102, 5204, 100.0, rig, 1, beam_height_mm=10.0)
    assert isinstance(bundle, CaptureBundle)
    pool = [
        VisionWorker.for_recipe(calib, load_recipe(RECIPE), timeout_s=60.0, kill_after_s=60.0)
        for _ in range(workers)
    ]
    oid = 0
    try:
        while not stop.is_set() and not all(w.ready for w in pool):
            for w in pool:
                w.poll()
            time.sleep(0.05)
        ready.set()
        while not stop.is_set():
            for w in pool:
                n = len(w.poll())
                if n:
                    with done.get_lock():
                        done.value += n
                if feed.is_set() and w.ready and w.held < 2:
                    oid += 1
                    w.submit(oid, bundle)
            time.sleep(0.005)
    finally:
        for w in pool:
            w.close(1.0)


def scan_part(args: argparse.Namespace) -> dict[str, Any]:
    from controller.configuration.cell import load_cell
    from controller.ops.daemon import vision_workers
    from controller.runtime.stats import TaskStats
    from harness.bench.cycle import BenchSettings, CanScanBody, run_scheduler_slice

    cell = load_cell(args.cell)
    rt = cell.cycle.realtime
    scan_cpus = tuple(c for c in rt.cpu_affinity if c < (os.cpu_count() or 1))
    settings = BenchSettings(
        period_us=cell.cycle.period_us,
        seconds=args.scan_seconds,
        order="interleaved",
        slice_s=args.slice_s,
        spin_us=rt.spin_us,
        fifo_priority=rt.fifo_priority if rt.fifo_priority > 0 else None,
        cpus=scan_cpus,
        mlockall=rt.mlockall,
        housekeeping_us=cell.cycle.housekeeping_period_us,
        frames=5,
        replies=5,
    )
    # The workers run where the daemon's do: off the scan's CPUs.
    rest = sorted(os.sched_getaffinity(0) - set(scan_cpus)) or sorted(os.sched_getaffinity(0))
    n_workers = vision_workers(cell)
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    feed = ctx.Event()
    done = ctx.Value("q", 0)
    ready = ctx.Event()
    loader = ctx.Process(
        target=_flat_out,
        args=(stop, feed, ready, n_workers, done, rest),
        name="flat-out",
    )
    loader.start()
    if not ready.wait(300.0):  # the workers load their pipelines
        stop.set()
        raise RuntimeError("the vision workers did not start within 300 s")
    body = CanScanBody("bench-pipeline", 5, 5)
    sides = {"idle": TaskStats(), "flat_out": TaskStats()}
    inspections = {"idle": 0, "flat_out": 0}
    n = max(1, math.ceil(args.scan_seconds / args.slice_s))
    try:
        for _ in range(n):
            for side in ("idle", "flat_out"):
                if side == "flat_out":
                    feed.set()
                    time.sleep(1.0)
                before = done.value
                body.drain()
                stats, _hk, _rt, _f = run_scheduler_slice(settings, body, args.slice_s / 2)
                sides[side].merge(stats)
                inspections[side] += done.value - before
                feed.clear()
                time.sleep(1.0)
    finally:
        stop.set()
        loader.join(10.0)
        if loader.is_alive():
            loader.kill()
    out: dict[str, Any] = {"workers": n_workers, "scan_cpus": list(scan_cpus)}
    for side, st in sides.items():
        snap: Any = st.snapshot()
        lat = snap["lateness_us"]
        out[side] = {
            "seconds": round(args.scan_seconds / 2, 1),
            "cycles": snap["cycles"],
            "lost_cycles": snap["lost_cycles"],
            "lateness_us": {k: lat.get(k) for k in ("p50", "p99", "p99_9", "max")},
            "inspections": inspections[side],
        }
    a = out["flat_out"]["lateness_us"]["p99_9"]
    b = out["idle"]["lateness_us"]["p99_9"]
    out["p99_9_ratio_flat_out_to_idle"] = round(a / b, 3) if a and b else None
    return out


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default=str(CELL), help="cell file (default: the shipped)")
    parser.add_argument("--objects", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--render-workers", type=int, default=2)
    parser.add_argument("--tolerance-counts", type=int, default=100)
    parser.add_argument("--scan-seconds", type=float, default=60.0, help="both sides together")
    parser.add_argument("--slice-s", type=float, default=20.0, help="one idle + one flat-out")
    parser.add_argument(
        "--limits",
        choices=("relaxed", "shipped"),
        default="relaxed",
        help="supervision limits of the HIL part: the HIL tests' (default) or the cell file's",
    )
    parser.add_argument("--part", choices=("all", "hil", "lockstep", "scan"), default="all")
    parser.add_argument("--out", default="runs/bench_pipeline")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    if os.geteuid() != 0 and args.part in ("all", "hil"):
        print("bench pipeline: the HIL part needs root (unshare -n)", file=sys.stderr)
        return 2
    work = Path(args.out).resolve()
    work.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "objects": args.objects,
        "seed": args.seed,
        "cell": str(args.cell),
        "gap_mm": list(GAP_MM),
        "cpus": os.cpu_count(),
        "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
        "limits": args.limits,
    }
    if args.part in ("all", "hil"):
        result["hil"] = hil_part(args, work)
    if args.part in ("all", "lockstep"):
        result["lockstep"] = lockstep_part(args, work)
    if args.part in ("all", "scan"):
        result["scan"] = scan_part(args)
    result["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    (work / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=None if args.json else 2))
    return 0
