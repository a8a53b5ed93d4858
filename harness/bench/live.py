"""What the real-time benches of the daemon share (``bench flood``, ``bench hog``).

Both run the daemon (``controller run``) and sim_hw as processes in a private network
namespace (:class:`harness.bench.soak.Namespace`), from a work folder that holds a
copy of the shipped configuration (:func:`cell_file`), and drive the cell through
its control socket as an operator would (:class:`ControlSocket`: status polled,
commands, Clear / Reset / Start until it produces). :func:`sim_hw_command` and
:func:`daemon_command` are the two command lines with the options both benches give.
"""

from __future__ import annotations

import contextlib
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from controller.ops.control import ControlClientError, request

ROOT: Final = Path(__file__).resolve().parents[2]
EXECUTE: Final = ("WAIT", "APPROACH", "PROCESS", "NEXT")
"""The PackML substates of production (EXECUTE)."""
OPERATOR_STEP: Final = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}
"""What an operator does next in each state, to bring the cell back to production."""
POLL_S: Final = 0.2


LIVE_CELL: Final = "config/cell-one-gantry.yaml"
"""The cell these benches run: the one-gantry layout their figures were taken on."""


def cell_file(work: Path, *, metrics_port: int | None = None) -> Path:
    """The benches' cell file (:data:`LIVE_CELL`) in ``work/config``, its paths made
    absolute (and the metrics port set, if given), beside fresh copies of the recipes
    and the models."""
    text = (ROOT / LIVE_CELL).read_text()
    text = text.replace("eds: config/eds/", f"eds: {ROOT}/config/eds/")
    text = text.replace("calibration_file: config/", f"calibration_file: {ROOT}/config/")
    if metrics_port is not None:
        text = text.replace("metrics_port: 0", f"metrics_port: {metrics_port}")
    out = work / "config" / "cell.yaml"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    recipes = work / "config" / "recipes"
    if recipes.exists():
        shutil.rmtree(recipes)
    shutil.copytree(ROOT / "config" / "recipes", recipes)
    models = work / "config" / "models"
    if not models.exists():
        shutil.copytree(ROOT / "config" / "models", models)
    return out


def sim_hw_command(
    cell: Path, bus_args: Sequence[str], objects: int, seed: int, extra: Sequence[str] = ()
) -> list[str]:
    """sim_hw with ``objects`` seeded tubers at nominal gaps, its nodes under
    SCHED_FIFO 70 (below the scan's), and ``extra`` options."""
    return [
        sys.executable,
        "-m",
        "sim_hw",
        "--cell",
        str(cell),
        *bus_args,
        "--objects",
        str(objects),
        "--seed",
        str(seed),
        "--gap-mm",
        "150",
        "350",
        "--rt-priority",
        "70",
        *extra,
    ]


def daemon_command(
    cell: Path, work: Path, socket: Path, bus_args: Sequence[str], extra: Sequence[str] = ()
) -> list[str]:
    """``controller run`` with the potato recipe of ``work``, its control socket and
    records in ``work``, JSON logs, and ``extra`` options."""
    return [
        sys.executable,
        "-m",
        "harness.cli",
        "run",
        "--cell",
        str(cell),
        "--recipe",
        str(work / "config/recipes/potato.yaml"),
        *bus_args,
        "--socket",
        str(socket),
        "--records",
        str(work / "production.sqlite"),
        *extra,
        "--log-format",
        "json",
    ]


class ControlSocket:
    """The daemon's control socket as the benches use it.

    Args:
        path: the socket (``controller run --socket``).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.last: dict[str, Any] = {}
        """The last status answered (kept while the daemon does not answer)."""

    def status(self) -> dict[str, Any]:
        """The daemon's status, or the last one it gave."""
        with contextlib.suppress(ControlClientError):
            st = request(self.path, {"cmd": "status"}, timeout_s=2.0)
            if st.get("ok"):
                self.last = dict(st)
        return self.last

    def state(self) -> str:
        return str(self.status().get("state", ""))

    def command(self, cmd: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
        """Send ``cmd``; its reply, or ``ok: false`` with why there was none."""
        try:
            return dict(request(self.path, cmd, timeout_s=timeout_s))
        except ControlClientError as exc:
            return {"ok": False, "error": str(exc)}

    def operator_step(self, state: str | None = None) -> None:
        """What an operator does next in ``state`` (default: the cell's now): Clear an
        abort, Reset a stopped cell, Start an idle one; nothing otherwise."""
        step = OPERATOR_STEP.get(self.state() if state is None else state)
        if step:
            self.command({"cmd": step})

    def produce(self, timeout_s: float = 30.0, poll_s: float = POLL_S) -> None:
        """Bring the cell into production (EXECUTE); RuntimeError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            state = self.state()
            if state in EXECUTE:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the cell did not produce: {self.last}")
            self.operator_step(state)
            time.sleep(poll_s)


@dataclass
class ScanWindow:
    """What the scan did in one window of an A/B bench (from the daemon's status)."""

    name: str
    seconds: float = 0.0
    lost_cycles: int = 0
    overruns: int = 0
    faults: int = 0
    states: set[str] = field(default_factory=set)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seconds": round(self.seconds, 2),
            "lost_cycles": self.lost_cycles,
            "overruns": self.overruns,
            "faults": self.faults,
            "states": sorted(self.states),
        }
