"""The ``controller`` command: the product's commands plus those of the harness.

The harness adds what wires the controller to the simulated plant: ``simulate``
(a production run in lockstep), ``report`` (its plots and page, redrawn from its
folder), the benchmarks and the training of the classifiers
on rendered scenes. The product's commands are in :mod:`controller.cli`.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from controller.cli import COMMANDS as PRODUCT_COMMANDS
from controller.cli import Command
from controller.cli import main as _main

HARNESS_COMMANDS: tuple[Command, ...] = (
    (("simulate",), "harness.simulate", "a whole production run in lockstep with sim_hw"),
    (
        ("capacity",),
        "harness.capacity",
        "predicted removal rate of a cell and recipe; belt speed or stations for a target",
    ),
    (("report",), "harness.report", "redraw a run's plots and report page from its folder"),
    (("vision", "train"), "harness.train_cli", "train the defect classifiers"),
    (("native", "build"), "harness.native_build", "compile the cycle's modules (mypyc)"),
    (("native", "status"), "harness.native_build", "whether the compiled modules are in use"),
    (
        ("bench", "ipc"),
        "harness.bench.ipc",
        "shared-memory rings and records vs a multiprocessing.Queue",
    ),
    (("bench", "cycle"), "harness.bench.cycle", "cyclic scheduler vs floor loop vs sleep loop"),
    (("bench", "bus"), "harness.bench.bus", "bus load of the cell from a recorded trace"),
    (("bench", "plan"), "harness.bench.plan", "complete planner vs the paper's greedy planner"),
    (("bench", "vision"), "harness.bench.vision", "vision accuracy and latency, SVM vs KNN"),
    (
        ("bench", "vision-robust"),
        "harness.bench.vision_robust",
        "vision accuracy per appearance family (held-out seeds)",
    ),
    (("bench", "soak"), "harness.bench.soak", "real-time soak with injected faults"),
    (("bench", "flood"), "harness.bench.flood", "the scan under floods of the operations side"),
    (("bench", "hog"), "harness.bench.hog", "lost scans provoked; no setpoint step too large"),
    (
        ("bench", "opcua"),
        "harness.bench.opcua",
        "the scan's lost cycles with and without an OPC UA client at 10 Hz",
    ),
    (
        ("bench", "pipeline"),
        "harness.bench.pipeline",
        "the daemon's vision pipeline in real time; the scan with the workers flat out",
    ),
    (
        ("bench", "lockstep"),
        "harness.bench.lockstep",
        "lockstep production run, compiled modules vs sources",
    ),
)
COMMANDS: tuple[Command, ...] = PRODUCT_COMMANDS + HARNESS_COMMANDS


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``), run the chosen command, return its code."""
    return _main(argv, COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
