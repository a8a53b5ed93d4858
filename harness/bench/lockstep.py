"""``controller bench lockstep``: the lockstep production run, compiled against sources.

Runs the same ``controller simulate`` (oracle goals) as child processes, alternately
with the compiled modules (``CELL_NATIVE=1``, see :mod:`drivers.native`) and with the
sources (``CELL_NATIVE=0``), ``--rounds`` times each, so that both see the same load
of the machine. Prints each run's real-time factor (simulated seconds per wall
second of the run, set-up and plots excluded) and the process CPU time, the best
and median of each side, their ratio, and whether every run gave the same
``trace.log`` (SHA-256). Exits 1 when the compiled build is not usable or a trace
differs. The target of the sequence issue is a real-time factor of at least 20 on one
core; this prints the figures, it does not judge a noisy machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from drivers import native

ROOT = Path(__file__).resolve().parents[2]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default=str(ROOT / "config" / "cell.yaml"), help="cell file")
    parser.add_argument("--recipe", default=str(ROOT / "config" / "recipes" / "potato.yaml"))
    parser.add_argument("--objects", type=int, default=200)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument(
        "--gap-mm", type=float, nargs=2, default=(150.0, 350.0), metavar=("MIN", "MAX")
    )
    parser.add_argument("--rounds", type=int, default=3, help="runs of each side, alternated")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _one(args: argparse.Namespace, compiled: bool, out: Path) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-m",
        "harness.cli",
        "simulate",
        "--cell",
        args.cell,
        "--recipe",
        args.recipe,
        "--objects",
        str(args.objects),
        "--seed",
        str(args.seed),
        "--vision",
        "oracle",
        "--gap-mm",
        str(args.gap_mm[0]),
        str(args.gap_mm[1]),
        "--out",
        str(out),
    ]
    env = {**os.environ, native.ENV_MODE: "1" if compiled else "0"}
    t0 = time.monotonic()
    before = os.times()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False, cwd=ROOT)
    after = os.times()
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-10:])
        raise RuntimeError(f"simulate (compiled={compiled}) exited {proc.returncode}:\n{tail}")
    rep = json.loads((out / "report.json").read_text())
    if rep.get("compiled") is not compiled:
        raise RuntimeError(f"report says compiled={rep.get('compiled')}, asked for {compiled}")
    cpu = (after.children_user - before.children_user) + (
        after.children_system - before.children_system
    )
    return {
        "compiled": compiled,
        "realtime_factor": rep["realtime_factor"],
        "run_wall_s": rep["wall_s"],
        "process_cpu_s": round(cpu, 2),
        "process_wall_s": round(time.monotonic() - t0, 2),
        "sim_duration_s": rep["sim_duration_s"],
        "removed": rep["defects"]["removed"],
        "trace_sha256": hashlib.sha256((out / "trace.log").read_bytes()).hexdigest(),
    }


def _side(runs: list[dict[str, Any]]) -> dict[str, Any]:
    f = [r["realtime_factor"] for r in runs]
    return {"best": max(f), "median": statistics.median(f), "worst": min(f), "runs": f}


def run(args: argparse.Namespace) -> int:
    st = native.status()
    reason = native.check(native.native_dir())
    if reason:
        print(f"controller bench lockstep: compiled build not usable: {reason}", file=sys.stderr)
        return 1
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        for i in range(args.rounds):
            for compiled in (True, False):
                r = _one(args, compiled, Path(tmp) / f"{i}-{int(compiled)}")
                runs.append(r)
                if not args.json:
                    side = "compiled" if compiled else "sources "
                    print(
                        f"round {i + 1} {side}: {r['realtime_factor']:6.2f}x real time "
                        f"(run {r['run_wall_s']:.2f} s wall, process {r['process_cpu_s']:.2f} s "
                        f"CPU) for {r['sim_duration_s']:.1f} s simulated",
                        flush=True,
                    )
    comp = _side([r for r in runs if r["compiled"]])
    src = _side([r for r in runs if not r["compiled"]])
    same = len({r["trace_sha256"] for r in runs}) == 1
    result = {
        "command": {
            "objects": args.objects,
            "seed": args.seed,
            "gap_mm": list(args.gap_mm),
            "rounds": args.rounds,
            "recipe": args.recipe,
            "cell": args.cell,
        },
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1m": round(os.getloadavg()[0], 2),
        },
        "compiled": comp,
        "sources": src,
        "ratio_median": round(comp["median"] / src["median"], 2),
        "ratio_best": round(comp["best"] / src["best"], 2),
        "same_trace": same,
        "build": str(st.directory),
        "runs": runs,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"compiled: best {comp['best']:.2f}x, median {comp['median']:.2f}x; "
            f"sources: best {src['best']:.2f}x, median {src['median']:.2f}x; "
            f"ratio (median) {result['ratio_median']:.2f}, (best) {result['ratio_best']:.2f}; "
            f"traces {'identical' if same else 'DIFFER'}; "
            f"load average {result['machine']['load_avg_1m']}"
        )
    return 0 if same else 1
