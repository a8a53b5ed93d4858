"""``controller report DIR``: the plots and the HTML page that explain a production run.

Everything is drawn from what a run leaves in its folder, so it works after the fact:

* ``production.sqlite``: the production records (objects, defects, events), required;
* ``trace.log``: the CAN trace (commanded and actual axis positions, the encoder, the
  I/O module's outputs), required;
* ``run_data.json``: what a lockstep run records for its report beyond those two (the
  run time of each state change, the tracking error against sim_hw's truth, the scan's
  wall-clock work, one plan and its voxels; :func:`harness.simulate.write_run_data`);
  optional: without it the plots that need it say so, and times are the trace's;
* ``report.json``: the numbers ``controller simulate`` printed, optional.

``controller simulate`` calls :func:`write_report` at its end. Outputs (in DIR):
:data:`PLOTS` and :data:`HTML`. Plots use matplotlib's Agg backend.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sqlite3
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.schema import ConfigError

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

RUN_DATA_FORMAT = 1
RECORDS = "production.sqlite"
TRACE = "trace.log"
RUN_DATA = "run_data.json"
REPORT_JSON = "report.json"
HTML = "report.html"
PLOTS = (
    "state_timeline.png",
    "tool_position.png",
    "tool_position_treatment.png",
    "tracking_error.png",
    "object_outcomes.png",
    "defect_maps.png",
    "planned_path.png",
    "scan_work_time.png",
)
"""The plots, in the order the page shows them."""
DPI = 110
ENABLE_OPERATION = 0x000F
"""Controlword bits of CiA 402's Enable operation command."""
DEFAULT_TARGET_MM = 1.0
MAX_DEFECT_MAPS = 12
MAX_LABELLED_OBJECTS = 60
MAX_LABELLED_BANDS = 30
"""Past this many objects the whole-run tool plot names every n-th object only."""
"""Up to this many objects, the outcome strip writes each miss's reason under it."""

OUTCOME_COLOURS = {
    "treated": "tab:green",
    "missed": "tab:red",
    "diverted": "tab:purple",
    "uninspected": "tab:orange",
    "clean": "lightgrey",
    "in_flight": "white",
}
"""Per-object outcome -> colour (also the legend's order)."""
OUTCOME_TEXT = {
    "treated": "treated: every defect to treat was treated",
    "missed": "missed: a defect to treat was not treated",
    "diverted": "diverted at the reject gate",
    "uninspected": "uninspected, not diverted",
    "clean": "clean: nothing to treat",
    "in_flight": "still in the cell when the run ended",
}
DEFECT_COLOURS = {"treated": "tab:green", "missed": "tab:red", "ignored": "tab:grey"}


class ReportError(RuntimeError):
    """A run folder lacks a file the report needs, or the file cannot be read."""


# ---------------------------------------------------------------------- reading


def cell_params(cell: CellConfig) -> dict[str, Any]:
    """What the report needs of the cell file: how to decode the trace, and the layout."""
    return {
        "axes": {
            name: {
                "node_id": cell.node(a.node).node_id,
                "counts_per_mm": a.counts_per_mm,
                "offset_mm": a.offset_mm,
            }
            for name, a in cell.axes.items()
        },
        "encoder": {
            "node_id": cell.node(cell.belt.encoder).node_id,
            "counts_per_mm": cell.belt.encoder_counts_per_mm,
        },
        "io": {
            "node_id": cell.node(cell.io.node).node_id,
            "water_jet_bit": cell.io.outputs.water_jet,
            "spindle_bit": cell.io.outputs.spindle,
        },
        "layout": {
            "window_start_x_mm": cell.layout.window_start_x_mm,
            "window_end_x_mm": cell.layout.window_end_x_mm,
        },
        "period_us": cell.cycle.period_us,
    }


@dataclass
class AxisTrace:
    """One axis from the trace, machine frame M (mm): RPDO targets and TPDO actuals."""

    cmd_t: np.ndarray
    cmd_mm: np.ndarray
    act_t: np.ndarray
    act_mm: np.ndarray


@dataclass
class Run:
    """A run folder, read. Times are run times (s): trace time minus ``t0_trace_s``."""

    folder: Path
    run_id: int
    objects: list[dict[str, Any]]
    defects: list[dict[str, Any]]
    transitions: list[tuple[float, str, str, str]]
    """(time, from, to, reason), in the records' order."""
    transitions_timed: bool
    """Their times are run times (from run_data.json), else wall-clock since the run began."""
    axes: dict[str, AxisTrace]
    encoder_t: np.ndarray
    encoder_counts: np.ndarray
    outputs_t: np.ndarray
    jet: np.ndarray
    spindle: np.ndarray
    cell: dict[str, Any]
    t0_trace_s: float
    end_s: float
    data: dict[str, Any] | None
    report: dict[str, Any] | None
    target_mm: float
    notes: list[str] = field(default_factory=list)
    records_span_s: float | None = None
    """Wall-clock seconds from the start to the end of the records' run (None: open)."""

    def travel_counts_at(self, t: np.ndarray) -> np.ndarray:
        """Unwrapped encoder counts at run times ``t`` (held between frames)."""
        if self.encoder_t.size == 0:
            return np.zeros_like(t)
        i = np.clip(np.searchsorted(self.encoder_t, t, side="right") - 1, 0, None)
        return np.asarray(self.encoder_counts[i], dtype=np.float64)


def _wrap32(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, dtype=np.int64) & 0xFFFFFFFF
    return np.where(d >= 1 << 31, d - (1 << 32), d)


def _open_records(path: Path) -> sqlite3.Connection:
    """The existing database at ``path``, never created: read-write when it may be (the
    last connection to close then tidies the WAL files away), else read-only."""
    try:
        con = sqlite3.connect(f"file:{path}?mode=rw", uri=True)
        con.execute("SELECT 1 FROM sqlite_master LIMIT 1").fetchall()
        return con
    except sqlite3.OperationalError:
        return sqlite3.connect(f"file:{path}?mode=ro", uri=True)


def read_records(path: Path, run_id: int | None = None) -> dict[str, Any]:
    """The rows of one run (the last one unless ``run_id``) of a records database."""
    if not path.is_file():
        raise ReportError(f"{path}: no production records here (controller simulate writes them)")
    try:
        con = _open_records(path)
        con.row_factory = sqlite3.Row
        try:
            if run_id is None:
                row = con.execute("SELECT MAX(run_id) FROM runs").fetchone()
                if row is None or row[0] is None:
                    raise ReportError(f"{path}: the records hold no run")
                run_id = int(row[0])
            args = (run_id,)
            run = con.execute("SELECT * FROM runs WHERE run_id = ?", args).fetchone()
            if run is None:
                raise ReportError(f"{path}: no run {run_id} in the records")
            objects = [
                dict(r)
                for r in con.execute(
                    "SELECT * FROM objects WHERE run_id = ? ORDER BY object_id", args
                )
            ]
            defects = [
                dict(r)
                for r in con.execute(
                    "SELECT * FROM defects WHERE run_id = ? ORDER BY object_id, defect_id", args
                )
            ]
            events = [
                dict(r)
                for r in con.execute("SELECT * FROM events WHERE run_id = ? ORDER BY id", args)
            ]
        finally:
            con.close()
    except sqlite3.Error as exc:
        raise ReportError(f"{path}: cannot read the production records: {exc}") from None
    return {"run": dict(run), "objects": objects, "defects": defects, "events": events}


def read_trace(path: Path, cell: dict[str, Any]) -> dict[int, tuple[list[float], list[bytes]]]:
    """Trace time (s) and data of every frame of the COB-IDs the report decodes."""
    if not path.is_file():
        raise ReportError(f"{path}: no CAN trace here (controller simulate writes it)")
    wanted: dict[str, int] = {}
    for a in cell["axes"].values():
        wanted[f"{0x200 + a['node_id']:03X}"] = 0x200 + a["node_id"]
        wanted[f"{0x180 + a['node_id']:03X}"] = 0x180 + a["node_id"]
    wanted[f"{0x180 + cell['encoder']['node_id']:03X}"] = 0x180 + cell["encoder"]["node_id"]
    wanted[f"{0x200 + cell['io']['node_id']:03X}"] = 0x200 + cell["io"]["node_id"]
    out: dict[int, tuple[list[float], list[bytes]]] = {c: ([], []) for c in wanted.values()}
    try:
        with open(path, encoding="ascii") as f:
            for n, line in enumerate(f, 1):
                parts = line.split()
                if len(parts) < 3:
                    continue
                ident, _, hexdata = parts[2].partition("#")
                cob = wanted.get(ident)
                if cob is None:
                    continue
                ts, data = out[cob]
                try:
                    ts.append(float(parts[0].strip("()")))
                    data.append(bytes.fromhex(hexdata))
                except ValueError:
                    raise ReportError(f"{path}:{n}: not a canutils trace line: {line!r}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot read the CAN trace: {exc}") from None
    return out


def load_run(folder: Path, cell_file: str | Path | None = None, run_id: int | None = None) -> Run:
    """Read a run folder. ``cell_file`` decodes the trace when the folder has no
    ``run_data.json`` (default ``config/cell.yaml``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ReportError(f"{folder}: no such folder")
    records = read_records(folder / RECORDS, run_id)
    if not (folder / TRACE).is_file():
        raise ReportError(f"{folder / TRACE}: no CAN trace here (controller simulate writes it)")
    data: dict[str, Any] | None = None
    notes: list[str] = []
    if (folder / RUN_DATA).is_file():
        try:
            data = json.loads((folder / RUN_DATA).read_text())
        except (OSError, ValueError) as exc:
            raise ReportError(f"{folder / RUN_DATA}: cannot read: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != RUN_DATA_FORMAT:
            raise ReportError(
                f"{folder / RUN_DATA}: not a run data file of format {RUN_DATA_FORMAT}"
            )
    else:
        notes.append(
            f"{RUN_DATA} absent: times are trace times, and the plots that need it are empty"
        )
    report: dict[str, Any] | None = None
    if (folder / REPORT_JSON).is_file():
        try:
            report = json.loads((folder / REPORT_JSON).read_text())
        except (OSError, ValueError) as exc:
            raise ReportError(f"{folder / REPORT_JSON}: cannot read: {exc}") from None
    if data is not None and cell_file is None:
        cell = data["cell"]
    else:
        path = Path(cell_file or "config/cell.yaml")
        try:
            cell = cell_params(load_cell(path))
        except ConfigError as exc:
            raise ReportError(f"{path}: {exc}") from None
    t0 = float(data["t0_trace_s"]) if data else 0.0
    frames = read_trace(folder / TRACE, cell)

    axes: dict[str, AxisTrace] = {}
    for name, a in cell["axes"].items():
        scale, off = 1.0 / a["counts_per_mm"], a["offset_mm"]
        ct, cd = frames[0x200 + a["node_id"]]
        at, ad = frames[0x180 + a["node_id"]]
        cmd = np.array([int.from_bytes(d[2:6], "little", signed=True) for d in cd], float)
        cw = np.array([int.from_bytes(d[:2], "little") for d in cd], dtype=np.int64)
        # a target counts only while the controlword enables operation
        cmd[(cw & ENABLE_OPERATION) != ENABLE_OPERATION] = np.nan
        act = np.array([int.from_bytes(d[2:6], "little", signed=True) for d in ad], float)
        axes[name] = AxisTrace(
            np.asarray(ct) - t0, cmd * scale + off, np.asarray(at) - t0, act * scale + off
        )
    et, ed = frames[0x180 + cell["encoder"]["node_id"]]
    raw = np.array([int.from_bytes(d[:4], "little") for d in ed], dtype=np.int64)
    counts = raw[0] + np.concatenate(([0], np.cumsum(_wrap32(np.diff(raw))))) if raw.size else raw
    ot, od = frames[0x200 + cell["io"]["node_id"]]
    outs = np.array([d[0] if d else 0 for d in od], dtype=np.int64)
    io = cell["io"]

    run = records["run"]
    transitions: list[tuple[float, str, str, str]] = []
    for ev in records["events"]:
        if ev["kind"] == "transition":
            arrow, _, reason = str(ev["text"]).partition(": ")
            src, _, dst = arrow.partition(" -> ")
            transitions.append((float(ev["time_s"]) - float(run["started_at_s"]), src, dst, reason))
    timed = False
    if data is not None:
        rec = [(s, d) for _, s, d, _ in transitions]
        dat = [(s, d) for _, s, d, _ in data["transitions"]]
        if rec == dat:
            transitions = [(float(t), s, d, r) for t, s, d, r in data["transitions"]]
            timed = True
        else:
            notes.append(
                f"the state changes of {RUN_DATA} differ from the records' ({len(dat)} vs"
                f" {len(rec)}): the timeline shows the records' with their wall-clock times"
            )
    ends = [float(x[-1]) - t0 for x, _ in frames.values() if x]
    end_s = max(ends) if ends else 0.0
    if report and report.get("sim_duration_s") is not None:
        end_s = float(report["sim_duration_s"])
    target = float(data["target_mm"]) if data and data.get("target_mm") else DEFAULT_TARGET_MM
    return Run(
        folder=folder,
        run_id=int(run["run_id"]),
        objects=records["objects"],
        defects=records["defects"],
        transitions=transitions,
        transitions_timed=timed,
        axes=axes,
        encoder_t=np.asarray(et) - t0,
        encoder_counts=counts,
        outputs_t=np.asarray(ot) - t0,
        jet=(outs >> io["water_jet_bit"]) & 1 == 1,
        spindle=(outs >> io["spindle_bit"]) & 1 == 1,
        cell=cell,
        t0_trace_s=t0,
        end_s=end_s,
        data=data,
        report=report,
        target_mm=target,
        notes=notes,
        records_span_s=None
        if run["ended_at_s"] is None
        else float(run["ended_at_s"]) - float(run["started_at_s"]),
    )


# ---------------------------------------------------------------------- what the plots show


def object_outcomes(run: Run) -> dict[int, tuple[str, str]]:
    """Per object id: its outcome (a key of :data:`OUTCOME_COLOURS`) and why: the reasons
    of its missed defects (their text up to the first colon, e.g. ``infeasible``), else
    the reason an uninspected object has."""
    by_obj: dict[int, list[dict[str, Any]]] = {}
    for d in run.defects:
        by_obj.setdefault(int(d["object_id"]), []).append(d)
    out: dict[int, tuple[str, str]] = {}
    for o in run.objects:
        oid = int(o["object_id"])
        flags = [f for f in str(o["flags"] or "").split(",") if f]
        ds = by_obj.get(oid, [])
        missed = [d for d in ds if d["outcome"] == "missed"]
        treated = [d for d in ds if d["outcome"] == "treated"]
        reasons = sorted({str(d["reason"]).split(":")[0] for d in missed})
        if "diverted" in flags:
            out[oid] = ("diverted", ", ".join(reasons) if missed else str(o["reason"]))
        elif o["status"] == "in_flight":
            out[oid] = ("in_flight", "")
        elif o["status"] != "done":
            out[oid] = ("uninspected", str(o["reason"]))
        elif missed:
            out[oid] = ("missed", ", ".join(reasons))
        elif treated:
            out[oid] = ("treated", "")
        else:
            out[oid] = ("clean", "")
    return out


def state_intervals(run: Run) -> list[tuple[str, float, float]]:
    """(state, from, to) in time order, the last one up to the end of the run."""
    if not run.transitions:
        return []
    first = run.transitions[0]
    end = run.end_s if run.transitions_timed else (run.records_span_s or run.transitions[-1][0])
    out: list[tuple[str, float, float]] = [(first[1], min(0.0, first[0]), first[0])]
    for i, (t, _src, dst, _r) in enumerate(run.transitions):
        t_next = run.transitions[i + 1][0] if i + 1 < len(run.transitions) else end
        out.append((dst, t, max(t_next, t)))
    return out


def _window_text(run: Run, t0: float, t1: float) -> str:
    return f"{t0:.2f}-{t1:.2f} s of {'run' if run.data is not None else 'trace'} time"


def _time_label(run: Run) -> str:
    return "run time (s), 0 = start of production" if run.data is not None else "trace time (s)"


def _empty(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


# ---------------------------------------------------------------------- the plots


def _figure(w: float, h: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def draw_state_timeline(run: Run) -> Figure:
    from controller.cell.statemachine import CellState

    ivs = state_intervals(run)
    order = [s.value for s in CellState]
    seen = sorted({s for s, _, _ in ivs}, key=lambda s: order.index(s) if s in order else 99)
    fig = _figure(10, 1.4 + 0.32 * max(len(seen), 1))
    ax = fig.add_subplot()
    if not ivs:
        _empty(ax, "no state change recorded")
        ax.set_title("PackML state")
        return fig
    cmap = {
        "STOPPED": "tab:grey", "RESETTING": "tab:olive", "IDLE": "tab:cyan",
        "STARTING": "tab:blue", "WAIT": "lightgreen", "APPROACH": "tab:orange",
        "PROCESS": "tab:green", "NEXT": "gold", "ABORTED": "tab:red", "ABORTING": "salmon",
        "HELD": "tab:purple", "HOLDING": "plum", "STOPPING": "dimgrey",
    }  # fmt: skip
    for row, state in enumerate(seen):
        spans = [(a, max(b - a, 1e-3)) for s, a, b in ivs if s == state]
        ax.broken_barh(spans, (row - 0.4, 0.8), color=cmap.get(state, "tab:brown"), label=state)
    ax.set_yticks(range(len(seen)), seen)
    ax.set_ylim(-0.6, len(seen) - 0.4)
    ax.invert_yaxis()
    t1 = max(ivs[-1][2], ivs[-1][1])
    ax.set_xlim(ivs[0][1], t1)
    ax.grid(axis="x", alpha=0.3)
    if run.transitions_timed:
        ax.set_xlabel(_time_label(run))
    else:
        ax.set_xlabel("wall-clock time since the records' run began (s), at housekeeping")
    ax.set_ylabel("PackML state")
    window = (
        _window_text(run, ivs[0][1], t1)
        if run.transitions_timed
        else f"{ivs[0][1]:.2f}-{t1:.2f} s of wall-clock time"
    )
    ax.set_title(
        f"PackML state, whole run: {window}; {len(run.transitions)} changes"
        " (WAIT, APPROACH, PROCESS, NEXT: Execute)",
        fontsize=10,
    )
    return fig


def _object_bands(run: Run) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Per object: id, times, leading and trailing edge x in M (mm) over the run."""
    if run.encoder_t.size == 0:
        return []
    cpm = float(run.cell["encoder"]["counts_per_mm"])
    t = run.encoder_t
    out = []
    raw0 = int(run.encoder_counts[0])
    for o in run.objects:
        latch = int(o["latch_counts"])
        # the latch in the unwrapped count of the trace (the nearest of its aliases)
        latch_u = raw0 + int(_wrap32(np.asarray([latch - raw0]))[0])
        lead = (run.encoder_counts - latch_u) / cpm
        length = float(o["length_mm"]) if o["length_mm"] is not None else 0.0
        out.append((int(o["object_id"]), t, lead, lead - length))
    return out


def _shade_tools(ax: Axes, run: Run, t0: float, t1: float, legend: bool) -> None:
    t = run.outputs_t
    if t.size == 0:
        return
    sel = (t >= t0) & (t <= t1)
    for on, colour, label in (
        (run.jet, "tab:blue", "water jet on"),
        (run.spindle, "red", "spindle on"),
    ):
        if np.any(on[sel]):
            ax.fill_between(
                t[sel], 0, 1, where=on[sel], transform=ax.get_xaxis_transform(), alpha=0.12,
                color=colour, step="post", label=label if legend else None, lw=0,
            )  # fmt: skip


def draw_tool_position(
    run: Run, t0: float | None = None, t1: float | None = None, what: str = ""
) -> Figure:
    """Commanded (RPDO target) and actual (TPDO) position of each axis in M; on x, the
    objects on the belt (leading to trailing edge) with their ids."""
    whole = t0 is None
    a0 = 0.0 if t0 is None else t0
    a1 = run.end_s if t1 is None else t1
    names = list(run.axes)
    fig = _figure(11, 2.3 * len(names) + 0.8)
    axs = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    lay = run.cell["layout"]
    for ax, name in zip(axs, names, strict=True):
        tr = run.axes[name]
        sc = (tr.cmd_t >= a0) & (tr.cmd_t <= a1)
        sa = (tr.act_t >= a0) & (tr.act_t <= a1)
        ax.plot(tr.cmd_t[sc], tr.cmd_mm[sc], lw=1.6, color="tab:blue", alpha=0.55,
                label="commanded (RPDO target)", drawstyle="steps-post")  # fmt: skip
        ax.plot(tr.act_t[sa], tr.act_mm[sa], lw=0.8, color="black", label="actual (TPDO)",
                drawstyle="steps-post")  # fmt: skip
        ax.set_ylabel(f"{name} in M (mm)")
        _shade_tools(ax, run, a0, a1, legend=ax is axs[0])
        ax.grid(alpha=0.3)
        if name == "x":
            ws, we = lay["window_start_x_mm"], lay["window_end_x_mm"]
            ax.axhline(ws, color="grey", ls=":", lw=0.8)
            ax.axhline(we, color="grey", ls=":", lw=0.8)
            ax.text(a0, ws, " window start", va="bottom", fontsize=7, color="grey")
            ax.text(a0, we, " window end", va="top", fontsize=7, color="grey")
            labelled = False
            bands = _object_bands(run)
            every = max(1, math.ceil(len(bands) / MAX_LABELLED_BANDS)) if whole else 1
            for k, (oid, t, lead, trail) in enumerate(bands):
                sel = (t >= a0) & (t <= a1) & (lead >= ws - 100) & (trail <= we + 100)
                if not np.any(sel):
                    continue
                label = None if labelled else "objects (leading to trailing edge)"
                ax.fill_between(
                    t[sel], trail[sel], lead[sel], color="tab:orange", alpha=0.25, lw=0, label=label
                )
                labelled = True
                if k % every:
                    continue
                i = int(np.argmax(sel))
                ax.annotate(f"#{oid}", (t[i], lead[i]), fontsize=7, color="tab:brown",
                            xytext=(2, 0), textcoords="offset points")  # fmt: skip
            lo = ws - 150
            hi = we + 80
            ax.set_ylim(lo, hi)
    axs[-1].set_xlabel(_time_label(run))
    axs[-1].set_xlim(a0, a1)
    handles, labels = axs[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", fontsize=8, ncol=len(labels))
    span = "whole run" if whole else "one treatment"
    fig.suptitle(
        f"Tool position per axis, commanded vs actual, {span}: {_window_text(run, a0, a1)}{what}"
    )
    return fig


def treatment_window(run: Run) -> tuple[float, float, str] | None:
    """The time span around the first treatment (tracking data, else PROCESS)."""
    if run.data and run.data.get("tracking"):
        tr = run.data["tracking"][0]
        if tr["t_s"]:
            return (
                tr["t_s"][0] - 0.6,
                tr["t_s"][-1] + 0.4,
                f"object #{tr['object_id']}, defect {tr['defect_id']}",
            )
    for state, a, b in state_intervals(run):
        if state == "PROCESS":
            return a - 0.6, b + 0.4, "first PROCESS"
    return None


def draw_tool_position_treatment(run: Run) -> Figure:
    win = treatment_window(run)
    if win is None:
        fig = _figure(11, 3)
        ax = fig.add_subplot()
        _empty(ax, "no treatment in this run")
        ax.set_title("Tool position during a treatment")
        return fig
    return draw_tool_position(run, win[0], win[1], f" ({win[2]})")


def draw_tracking_error(run: Run) -> Figure:
    tracks = (run.data or {}).get("tracking") or []
    target = run.target_mm
    if not tracks:
        fig = _figure(11, 2.5)
        ax = fig.add_subplot()
        why = f"no {RUN_DATA}" if run.data is None else "no treatment scored in this run"
        _empty(ax, f"no tracking error to show: {why} (target {target:g} mm)")
        ax.set_title("Tracking error while treating")
        return fig
    fig = _figure(11, 4.2)
    ax, ax2 = fig.subplots(1, 2, width_ratios=[2.2, 1])
    peak = 0.0
    n = 0
    for i, tr in enumerate(tracks):
        t = np.asarray(tr["t_s"], dtype=float)
        e = np.asarray(tr["error_mm"], dtype=float)
        if e.size == 0:
            continue
        n += e.size
        peak = max(peak, float(e.max()))
        colour = f"C{i % 10}"
        ax.plot(t, e, ".", ms=2, color=colour)
        ax2.plot(
            t - t[0],
            e,
            lw=0.8,
            color=colour,
            label=f"object {tr['object_id']}, defect {tr['defect_id']}",
        )
    for a in (ax, ax2):
        a.axhline(target, color="red", ls="--", lw=1.2, label=None)
        a.grid(alpha=0.3)
    ax.text(0.01, target, f" target {target:g} mm", color="red", va="bottom", fontsize=8,
            transform=ax.get_yaxis_transform())  # fmt: skip
    ax.set_ylim(0, max(peak, target) * 1.15)
    top = max(peak, 1e-3) * 1.25  # the right panel zooms on the errors
    if target > top:
        ax2.text(0.02, 0.97, f"target {target:g} mm: above this panel", color="red",
                 va="top", fontsize=8, transform=ax2.transAxes)  # fmt: skip
    else:
        top = max(top, target * 1.15)
    ax2.set_ylim(0, top)
    ax2.set_ylabel("tracking error (mm)")
    ax.set_xlabel(_time_label(run))
    ax.set_ylabel("tool to where it should be over the true defect (mm)")
    ax.set_title(f"Whole run: {_window_text(run, 0.0, run.end_s)}")
    if tracks:
        ax.set_xlim(0.0, run.end_s)
    ax2.set_xlabel("time since the treatment's first setpoint (s)")
    ax2.set_title("Each treatment from its start, zoomed", fontsize=10)
    if 0 < len(tracks) <= 8:
        ax2.legend(fontsize=7, ncol=1, loc="upper right")
    over = sum(int(np.sum(np.asarray(tr["error_mm"]) > target)) for tr in tracks)
    fig.suptitle(
        f"Tracking error while treating: {len(tracks)} treatments, {n} setpoints, "
        f"max {peak:.3f} mm, {over} over the target {target:g} mm"
    )
    return fig


def draw_object_outcomes(run: Run) -> Figure:
    outcomes = object_outcomes(run)
    ids = sorted(outcomes)
    fig = _figure(11, 2.8)
    ax = fig.add_subplot()
    if not ids:
        _empty(ax, "no object recorded")
        ax.set_title("Outcome of each object")
        return fig
    for i, oid in enumerate(ids):
        kind, why = outcomes[oid]
        ax.add_patch(
            _rect(
                i - 0.45,
                0.0,
                0.9,
                1.0,
                OUTCOME_COLOURS[kind],
                edge="black" if kind == "in_flight" else "none",
            )
        )
        if why and kind != "treated" and len(ids) <= MAX_LABELLED_OBJECTS:  # else: legend
            ax.text(i, -0.08, why, rotation=90, ha="center", va="top", fontsize=7)
    labelled = len(ids) <= MAX_LABELLED_OBJECTS
    counts = Counter(k for k, _ in outcomes.values())
    codes = Counter(c for k, why in outcomes.values() if k == "missed" for c in why.split(", "))
    from matplotlib.patches import Patch

    def text(kind: str) -> str:
        label = f"{OUTCOME_TEXT[kind]}: {counts[kind]}"
        if kind == "missed":
            label += (
                "\n  (objects by reason: "
                + ", ".join(f"{c} {n}" for c, n in sorted(codes.items()))
                + ")"
            )
        return label

    handles = [
        Patch(facecolor=c, edgecolor="black", label=text(k))
        for k, c in OUTCOME_COLOURS.items()
        if counts[k]
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    step = max(1, math.ceil(len(ids) / 30))
    ax.set_xticks(range(0, len(ids), step), [str(ids[i]) for i in range(0, len(ids), step)])
    ax.set_xlim(-0.6, len(ids) - 0.4)
    ax.set_ylim(-1.25 if labelled else -0.05, 1.05)
    if not labelled:
        fig.set_size_inches(11, 1.9)
    ax.set_yticks([])
    ax.set_xlabel("object id (the cell's number, in the order they passed the light barrier)")
    for s in ("left", "right", "top"):
        ax.spines[s].set_visible(False)
    ax.set_title(f"Outcome of each object, from the records: all {len(ids)} objects of the run")
    return fig


def _bus_load_text(rep: dict[str, Any]) -> str:
    """The worst-case bus load, per bus when the cell has several."""
    per_bus = rep.get("bus_load_pct_per_bus") or {}
    if len(per_bus) > 1:
        return ", ".join(f"{name} {load} %" for name, load in per_bus.items())
    return f"{rep.get('bus_load_pct')} %"


def _rect(x: float, y: float, w: float, h: float, colour: str, edge: str = "none") -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, facecolor=colour, edgecolor=edge, lw=0.6)


def treated_objects(run: Run) -> list[int]:
    """Objects with at least one defect treated or missed (their defect map is drawn)."""
    return sorted(
        {int(d["object_id"]) for d in run.defects if d["outcome"] in ("treated", "missed")}
    )


def draw_defect_maps(run: Run) -> Figure:
    ids = treated_objects(run)
    shown = ids[:MAX_DEFECT_MAPS]
    cols = min(4, max(1, len(shown)))
    rows = max(1, math.ceil(len(shown) / cols))
    fig = _figure(3.0 * cols + 1.0, 2.6 * rows + 0.9)
    if not shown:
        ax = fig.add_subplot()
        _empty(ax, "no object had a defect to treat")
        fig.suptitle("Defects in the object's belt frame B")
        return fig
    axs = fig.subplots(rows, cols, squeeze=False)
    lengths = {int(o["object_id"]): o["length_mm"] for o in run.objects}
    outlines: dict[str, Any] = (run.data or {}).get("outlines") or {}
    for k, ax in enumerate(axs.flat):
        if k >= len(shown):
            ax.set_axis_off()
            continue
        oid = shown[k]
        ds = [d for d in run.defects if int(d["object_id"]) == oid]
        length = lengths.get(oid)
        outline = outlines.get(str(oid))
        ys = [float(d["y_mm"]) for d in ds]
        if outline:
            poly = np.asarray(outline, dtype=float)
            ax.fill(poly[:, 0], poly[:, 1], color="tan", alpha=0.45, lw=0.8, ec="saddlebrown")
            ys += [float(poly[:, 1].min()), float(poly[:, 1].max())]
        if length:
            ax.axvline(0.0, color="saddlebrown", lw=0.8, ls=":")
            ax.axvline(-float(length), color="saddlebrown", lw=0.8, ls=":")
        for d in ds:
            colour = DEFECT_COLOURS.get(str(d["outcome"]), "black")
            ax.plot(d["x_mm"], d["y_mm"], "o", ms=7, color=colour, mec="black", mew=0.5)
            ax.annotate(
                f"{d['defect_id']} {d['class']}", (d["x_mm"], d["y_mm"]),
                xytext=(4, 3), textcoords="offset points", fontsize=6,
            )  # fmt: skip
        ax.set_ylim(min([*ys, -35.0]) - 10, max([*ys, 35.0]) + 10)
        ax.set_xlim(-(float(length) if length else 100.0) - 15, 15)
        ax.set_aspect("equal", adjustable="box")
        treated = sum(d["outcome"] == "treated" for d in ds)
        ax.set_title(f"object #{oid}: {treated} of {len(ds)} treated", fontsize=9)
        ax.set_xlabel("x_B (mm)", fontsize=8)
        ax.set_ylabel("y_B (mm)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D

    handles: list[Artist] = [
        Line2D([], [], marker="o", ls="", color=c, mec="black", label=k)
        for k, c in DEFECT_COLOURS.items()
    ]
    if outlines:
        seen = _rect(0, 0, 1, 1, "tan", edge="saddlebrown")
        seen.set_alpha(0.45)
        seen.set_label("outline from above, as inspected")
        handles.append(seen)
    handles.append(Line2D([], [], color="saddlebrown", ls=":", label="length at the light barrier"))
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8)
    more = f"first {len(shown)} of {len(ids)}" if len(ids) > len(shown) else f"all {len(ids)}"
    fig.suptitle(
        f"Defects of the treated objects ({more}), seen from above in each object's belt"
        " frame B (x_B = 0: the leading edge at the light barrier)",
        fontsize=10,
    )
    return fig


def draw_planned_path(run: Run) -> Figure:
    plan = (run.data or {}).get("plan")
    fig = _figure(11, 4.8 if plan else 2.5)
    if not plan:
        ax = fig.add_subplot()
        why = f"no {RUN_DATA}" if run.data is None else "no voxel plan among obstacles in this run"
        _empty(ax, f"no planned path: {why}")
        ax.set_title("Planned approach")
        return fig
    shape = tuple(plan["shape"])
    solid = np.zeros(shape, dtype=bool)
    infl = np.zeros(shape, dtype=bool)
    for arr, cells in ((solid, plan["solid"]), (infl, plan["inflated"])):
        if cells:
            c = np.asarray(cells, dtype=int)
            arr[c[:, 0], c[:, 1], c[:, 2]] = True
    cell = float(plan["cell_mm"])
    lo = np.asarray(plan["origin_mm"]) - 0.5 * cell
    hi = lo + np.asarray(shape) * cell
    path = np.asarray([plan["start_b"], *plan["corners_b"]], dtype=float)
    goal = np.asarray(plan["goal_b"], dtype=float)
    start = path[0]
    # crop the view to the path and the voxels near it
    occ = solid | infl
    vlo = np.minimum(path.min(axis=0), goal) - 40.0
    vhi = np.maximum(path.max(axis=0), goal) + 40.0
    span = vhi - vlo
    if span[0] > 2.0 * max(span[1], span[2]):  # a long move: one view above the other
        fig.set_size_inches(11, min(9.0, 2.2 + 9.0 * (span[1] + span[2]) / span[0]))
        ax1, ax2 = fig.subplots(2, 1)
    else:
        ax1, ax2 = fig.subplots(1, 2)
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["white", "#c9d7e8", "#4a6f9c"])
    for ax, (i, j), drop, lab in (
        (ax1, (0, 1), 2, ("x_B (mm)", "y_B (mm)")),
        (ax2, (0, 2), 1, ("x_B (mm)", "z_B (mm)")),
    ):
        img = np.maximum(infl.any(axis=drop) * 1, solid.any(axis=drop) * 2)
        ax.imshow(
            img.T, origin="lower", extent=(lo[i], hi[i], lo[j], hi[j]), cmap=cmap,
            vmin=0, vmax=2, interpolation="nearest", aspect="equal",
        )  # fmt: skip
        ax.plot(path[:, i], path[:, j], "-o", color="tab:red", ms=3, lw=1.4, label="planned path")
        ax.plot(start[i], start[j], "s", color="black", ms=6, label="start")
        ax.plot(
            goal[i],
            goal[j],
            "*",
            color="gold",
            mec="black",
            ms=12,
            label="goal: the tool point over the defect",
        )
        ax.set_xlim(max(vlo[i], lo[i]), min(vhi[i], hi[i]))
        ax.set_ylim(max(vlo[j], lo[j]) if j != 2 else max(lo[j], -cell), min(vhi[j], hi[j]))
        ax.set_xlabel(lab[0])
        ax.set_ylabel(lab[1])
        ax.grid(alpha=0.25)
    ax1.set_title("from above (voxels: any in the column)", fontsize=9)
    ax2.set_title("from the side (voxels: any across y)", fontsize=9)
    from matplotlib.patches import Patch

    handles: list[Artist] = list(ax1.get_legend_handles_labels()[0])
    handles += [
        Patch(color="#4a6f9c", label="object voxels (surface, filled to the belt)"),
        Patch(
            color="#c9d7e8", label=f"grown by tool radius + margin ({plan['inflation_mm']:g} mm)"
        ),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize=8)
    who = (
        f"object #{plan['object_id']}, defect {plan['defect_id']}"
        if plan.get("object_id") is not None
        else "one approach"
    )
    fig.suptitle(
        f"Planned approach for {who}, made at {plan['t_s']:.2f} s: the run's plan with the most"
        f" corners\n({plan['method']} planner, {len(plan['corners_b'])} corners, voxel {cell:g} mm,"
        f" {int(occ.sum())} obstacle voxels), in the object's belt frame B",
        fontsize=10,
    )
    return fig


def draw_scan_work_time(run: Run) -> Figure:
    work = np.asarray((run.data or {}).get("scan_work_us") or [], dtype=float) / 1000.0
    if work.size == 0:
        fig = _figure(11, 2.5)
        ax = fig.add_subplot()
        why = f"no {RUN_DATA}" if run.data is None else "no scan ran"
        _empty(ax, f"no scan work times: {why}")
        ax.set_title("Lockstep: wall-clock work of each scan")
        return fig
    fig = _figure(11, 3.8)
    ax, ax2 = fig.subplots(1, 2, width_ratios=[2.2, 1])
    period_s = float(run.data["period_us"]) / 1e6 if run.data else 0.002
    t0 = float((run.data or {}).get("scan_first_s") or 0.0)
    t = t0 + np.arange(work.size) * period_s
    ax.plot(t, work, ".", ms=1.5, color="tab:blue")
    ax.set_xlabel(_time_label(run))
    ax.set_ylabel("wall-clock work (ms)")
    ax.set_title(f"Each scan over the run: {_window_text(run, t[0], t[-1])}", fontsize=9)
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax2.hist(work, bins=60, log=True, color="tab:blue")
    ax2.set_xlabel("wall-clock work of one scan (ms)")
    ax2.set_ylabel("scans")
    p50, p99 = np.percentile(work, [50, 99])
    ax2.set_title(f"p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {work.max():.2f} ms", fontsize=9)
    ax2.grid(alpha=0.3)
    build = ""
    if run.report and "compiled" in run.report:
        build = ", compiled modules" if run.report["compiled"] else ", modules from source"
    fig.suptitle(
        f"Lockstep: wall-clock work of each scan body (read, update, write) on this machine"
        f"{build};\nnot lateness: the virtual clock waits for it, so no scan is late"
        f" (period {period_s * 1000:g} ms of virtual time)",
        fontsize=10,
    )
    return fig


DRAW = {
    "state_timeline.png": draw_state_timeline,
    "tool_position.png": draw_tool_position,
    "tool_position_treatment.png": draw_tool_position_treatment,
    "tracking_error.png": draw_tracking_error,
    "object_outcomes.png": draw_object_outcomes,
    "defect_maps.png": draw_defect_maps,
    "planned_path.png": draw_planned_path,
    "scan_work_time.png": draw_scan_work_time,
}
CAPTIONS = {
    "state_timeline.png": "The cell's PackML state over the run.",
    "tool_position.png": "Commanded (RPDO target) and actual (TPDO) tool position per axis in"
    " the machine frame, from the CAN trace; on x, every object from its leading to its"
    " trailing edge as it rides the belt (from the encoder in the trace and the latch of its"
    " record), with its id; shaded: water jet or spindle on.",
    "tool_position_treatment.png": "The same around the run's first treatment.",
    "tracking_error.png": "Distance of the tool from where it should be over the true defect"
    " (sim_hw's truth) at every setpoint of every scored treatment, with the target.",
    "object_outcomes.png": "What happened to each object, from the production records.",
    "defect_maps.png": "Where each treated object's defects were, in its belt frame, and"
    " what became of them (records).",
    "planned_path.png": "One planned approach among the obstacle voxels the planner saw.",
    "scan_work_time.png": "Wall-clock work of the scan body in lockstep; lateness on the"
    " virtual clock is 0 by construction.",
}


# ---------------------------------------------------------------------- the page


def _numbers(run: Run) -> list[tuple[str, str]]:
    """The run's headline numbers for the page (report.json, else the records)."""
    rep = run.report
    outcomes = Counter(k for k, _ in object_outcomes(run).values())
    rows: list[tuple[str, str]] = []
    if rep:
        d = rep.get("defects", {})
        te = rep.get("tracking_error_mm", {})
        cyc = rep.get("cycle", {})
        rows += [
            ("recipe, policy, vision", f"{rep.get('recipe')}, {rep.get('policy')},"
                                       f" {rep.get('vision')}"),
            ("seed", str(rep.get("seed"))),
            ("objects", f"{rep.get('objects')} of {rep.get('objects_generated')} generated,"
                        f" {rep.get('objects_uninspected')} uninspected"),
            ("defects (truth)", f"{d.get('true')} to treat, {d.get('detected')} detected,"
                                f" {d.get('removed')} removed, {d.get('feasible')} feasible"),
            ("defects (cell)", f"{d.get('treated')} treated, {d.get('missed')} missed"
                               f" {d.get('missed_reasons')}, {d.get('ignored')} ignored,"
                               f" {d.get('false_treatments')} false treatments"),
            ("removed of feasible", f"{d.get('removed_of_feasible_pct')} %"),
            ("removed of the treatable", f"{rep.get('treatable_removed_pct')} %"),
            ("left the line", f"{rep.get('objects_shipped')} shipped,"
                              f" {rep.get('objects_shipped_defective')} of them with an"
                              f" untreated defect; diverted"
                              f" {(rep.get('objects_diverted') or {}).get('by_reason')}"),
            ("stations", "; ".join(f"{st.get('name')}: busy {st.get('busy_pct')} %,"
                                   f" treating {st.get('treating_pct')} %,"
                                   f" {st.get('treated')} treated"
                                   for st in rep.get("stations") or [])),
            ("tracking error (mm)", f"rms {te.get('rms')}, p99 {te.get('p99')}, max"
                                    f" {te.get('max')} over {te.get('samples')} samples;"
                                    f" target {run.target_mm:g}"),
            ("cycles", f"{cyc.get('cycles')} of {cyc.get('period_us')} us, {cyc.get('lost')} lost,"
                       f" {cyc.get('overruns')} overruns (virtual clock)"),
            ("bus load", _bus_load_text(rep)),
            ("run", f"{rep.get('sim_duration_s')} s simulated in {rep.get('wall_s')} s"
                    f" (x{rep.get('realtime_factor')}), start-up {rep.get('startup_s')} s,"
                    f" compiled {rep.get('compiled')}"),
            ("final state", f"{rep.get('final_state')}, {rep.get('state_transitions')} state"
                            f" changes, faults: {rep.get('faults') or 'none'}"),
            ("trace sha256", str(rep.get("trace_sha256", ""))),
        ]  # fmt: skip
    rows.append(
        (
            "objects (records)",
            ", ".join(f"{k} {outcomes[k]}" for k in OUTCOME_COLOURS if outcomes[k]) or "none",
        )
    )
    if not rep:  # what the folder itself says
        defects = Counter(str(d["outcome"]) for d in run.defects)
        rows.append(
            ("defects (records)", ", ".join(f"{k} {n}" for k, n in sorted(defects.items())))
        )
        rows.append(("state changes (records)", str(len(run.transitions))))
        errs = [e for tr in (run.data or {}).get("tracking") or [] for e in tr["error_mm"]]
        if errs:
            a = np.asarray(errs, dtype=float)
            rows.append(
                (
                    "tracking error (mm)",
                    f"rms {float(np.sqrt(np.mean(a**2))):.4f}, max {float(a.max()):.4f} over"
                    f" {a.size} samples; target {run.target_mm:g}",
                )
            )
    return rows


def write_html(run: Run, plots: list[str], path: Path) -> None:
    """One page, the images inside it (data URIs), with the run's numbers."""
    e = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>Run report: {e(str(run.folder))}</title>",
        "<style>body{font-family:sans-serif;max-width:1250px;margin:1em auto;padding:0 1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:2px 8px;"
        "text-align:left;vertical-align:top;font-size:14px}img{max-width:100%;"
        "border:1px solid #ddd}figure{margin:1.5em 0}figcaption{font-size:13px;color:#333}"
        "pre{font-size:12px;background:#f4f4f4;padding:.5em;overflow-x:auto}</style>",
        "</head><body>",
        f"<h1>Run report: {e(str(run.folder))}</h1>",
        f"<p>Records run {run.run_id}: {len(run.objects)} objects, {len(run.defects)} defect"
        f" rows; tracking target {run.target_mm:g} mm.</p>",
        "<h2>Numbers</h2>",
        '<table id="numbers">',
    ]
    for k, v in _numbers(run):
        parts.append(f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>")
    parts.append("</table>")
    for note in run.notes:
        parts.append(f'<p class="note">Note: {e(note)}</p>')
    parts.append("<h2>Plots</h2>")
    for name in plots:
        data = base64.b64encode((run.folder / name).read_bytes()).decode("ascii")
        parts.append(
            f'<figure id="{e(name)}"><img src="data:image/png;base64,{data}"'
            f' alt="{e(name)}" data-file="{e(name)}"><figcaption><a href="{e(name)}">'
            f"{e(name)}</a>: {e(CAPTIONS.get(name, ''))}</figcaption></figure>"
        )
    if run.report:
        parts.append("<h2>report.json</h2>")
        parts.append(f"<pre>{e(json.dumps(run.report, indent=2, sort_keys=True))}</pre>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")


def write_report(
    folder: Path, cell_file: str | Path | None = None, run_id: int | None = None
) -> list[str]:
    """Draw :data:`PLOTS` and write :data:`HTML` into ``folder``; the names written."""
    import matplotlib

    matplotlib.use("Agg")
    run = load_run(folder, cell_file, run_id)
    written = []
    for name, draw in DRAW.items():
        fig = draw(run)
        fig.savefig(run.folder / name, dpi=DPI)
        written.append(name)
    write_html(run, written, run.folder / HTML)
    return [*written, HTML]


# ---------------------------------------------------------------------- CLI


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", help="a run folder (production.sqlite and trace.log)")
    parser.add_argument(
        "--cell",
        default=None,
        help=f"cell file that decodes the trace when DIR has no {RUN_DATA}"
        " (default config/cell.yaml)",
    )
    parser.add_argument("--run-id", type=int, default=None, help="records run (default: last)")


def run(args: argparse.Namespace) -> int:
    try:
        files = write_report(Path(args.dir), args.cell, args.run_id)
    except ReportError as exc:
        print(f"report: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"dir": str(args.dir), "files": files}))
    return 0
