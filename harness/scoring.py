"""Scoring a simulation run against sim_hw's ground truth.

The plant logs, every cycle, the true belt travel, the actual tool position (M) and
whether the jet valve and the spindle were on; each true object is known by its
belt coordinate ``u_mm``: its leading edge (at the light-barrier height) is at
``x = u_mm + s_true`` in M, and its true belt frame is M shifted by that. A true
defect at ``p`` (its true belt frame) is therefore at ``p + (u + s_true) X`` in M.

* A water-jet defect is *removed* when, with the valve open and the nozzle above
  the surface, the jet's footprint passed within ``pitch / 2 + tolerance`` of every
  point of the defect's disc (checked on the disc's projection onto the belt
  plane, in the object's frame).
* A milled defect is removed when, with the spindle on, the tool tip came within
  ``tolerance`` of the defect's axis (through its centre along the goal's approach
  direction) at least ``depth - tolerance`` below the surface.
* Tracking error: during each treatment, the distance between the actual tool and
  where it should be relative to the *true* defect: the true defect position plus
  the controller's commanded offset from its goal (the spiral or plunge offset),
  matched at the instant the drive applies the command.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sim_hw.objects import TuberSpec

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class CycleLog:
    """Per-cycle truth, appended by the simulation driver.

    Rows go into growing ``array.array`` columns (an append costs a few tens of ns);
    the numpy arrays :attr:`t_s`, :attr:`s_true`, :attr:`tool` (n x 3), :attr:`jet` and
    :attr:`spindle` are built on first read after an append.
    """

    def __init__(self) -> None:
        self._t = array("d")
        self._s = array("d")
        self._xyz = array("d")
        self._jet = array("b")
        self._spindle = array("b")
        self._arrays: tuple[FloatArray, FloatArray, FloatArray, BoolArray, BoolArray] | None = None

    @property
    def n(self) -> int:
        """Rows appended."""
        return len(self._t)

    def append(
        self, t_s: float, s_true: float, tool: Sequence[float], jet: bool, spindle: bool
    ) -> None:
        self._t.append(t_s)
        self._s.append(s_true)
        self._xyz.extend(tool)
        self._jet.append(jet)
        self._spindle.append(spindle)
        self._arrays = None

    @classmethod
    def from_arrays(
        cls,
        t_s: FloatArray,
        s_true: FloatArray,
        tool: FloatArray,
        jet: BoolArray,
        spindle: BoolArray,
    ) -> CycleLog:
        """A log of recorded columns (sim_hw's ``--truth-log`` of a real-time run)."""
        log = cls()
        log._t = array("d", np.asarray(t_s, dtype=np.float64).tolist())
        log._s = array("d", np.asarray(s_true, dtype=np.float64).tolist())
        log._xyz = array("d", np.asarray(tool, dtype=np.float64).reshape(-1).tolist())
        log._jet = array("b", np.asarray(jet, dtype=np.int8).tolist())
        log._spindle = array("b", np.asarray(spindle, dtype=np.int8).tolist())
        return log

    def _built(self) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray, BoolArray]:
        if self._arrays is None:
            self._arrays = (
                np.array(self._t, dtype=np.float64),
                np.array(self._s, dtype=np.float64),
                np.array(self._xyz, dtype=np.float64).reshape(-1, 3),
                np.array(self._jet, dtype=np.bool_),
                np.array(self._spindle, dtype=np.bool_),
            )
        return self._arrays

    @property
    def t_s(self) -> FloatArray:
        """Time of each row (s)."""
        return self._built()[0]

    @property
    def s_true(self) -> FloatArray:
        """True belt travel (mm)."""
        return self._built()[1]

    @property
    def tool(self) -> FloatArray:
        """Actual tool position in the machine frame M (n x 3, mm)."""
        return self._built()[2]

    @property
    def jet(self) -> BoolArray:
        """Water jet on."""
        return self._built()[3]

    @property
    def spindle(self) -> BoolArray:
        """Spindle on."""
        return self._built()[4]


@dataclass(frozen=True)
class TrueObject:
    spec: TuberSpec
    u_mm: float
    beam_height_mm: float


@dataclass
class Treated:
    """One treatment the controller performed, as it logged it."""

    object_id: int
    defect_id: int
    kind: str  # water_jet | mill
    goal_surface_b: tuple[float, float, float]
    goal_b: tuple[float, float, float]
    approach_dir: tuple[float, float, float]
    radius_mm: float
    t_start: float = 0.0
    t_end: float = 0.0
    true_index: int = -1  # index into TrueObject list
    cmd_t: list[float] = field(default_factory=list)
    cmd_offset: list[tuple[float, float, float]] = field(default_factory=list)


@dataclass
class DefectScore:
    object_index: int
    defect_index: int
    defect_class: str
    treatment: str
    detected: bool = False
    treated: bool = False
    removed: bool = False
    missed_reason: str = ""


def defect_truth_m(obj: TrueObject, p_b: FloatArray, s_true: FloatArray) -> FloatArray:
    """True M positions (K, 3) of a point ``p_b`` of ``obj``'s true frame at ``s_true`` (K,)."""
    out = np.tile(p_b, (len(s_true), 1))
    out[:, 0] += obj.u_mm + s_true
    return out


def jet_removed(
    obj: TrueObject,
    centre_b: FloatArray,
    radius_mm: float,
    log: CycleLog,
    sel: NDArray[np.bool_],
    reach_mm: float,
) -> bool:
    """Did the jet footprint cover the defect disc (projection on the belt plane)?"""
    if not np.any(sel):
        return False
    tool = log.tool[: log.n][sel]
    s = log.s_true[: log.n][sel]
    rel = tool.copy()
    rel[:, 0] -= obj.u_mm + s  # tool in the object's true frame
    above = rel[:, 2] > centre_b[2]
    rel = rel[above]
    if rel.shape[0] == 0:
        return False
    # Disc sample points around the centre, in the belt plane.
    rings = np.linspace(0.0, radius_mm, 5)
    pts = [(0.0, 0.0)]
    for r in rings[1:]:
        n = max(8, int(2 * math.pi * r / 0.7))
        pts += [
            (r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n)) for k in range(n)
        ]
    disc = np.asarray(pts) + centre_b[:2]
    # Densify the path between samples (the jet moves continuously).
    d = np.linalg.norm(disc[:, None, :] - rel[None, :, :2], axis=2).min(axis=1)
    return bool(np.all(d <= reach_mm))


def mill_removed(
    obj: TrueObject,
    centre_b: FloatArray,
    approach: FloatArray,
    depth_mm: float,
    tol_mm: float,
    log: CycleLog,
    sel: NDArray[np.bool_],
) -> bool:
    if not np.any(sel):
        return False
    tool = log.tool[: log.n][sel]
    s = log.s_true[: log.n][sel]
    rel = tool.copy()
    rel[:, 0] -= obj.u_mm + s
    a = approach / (np.linalg.norm(approach) or 1.0)
    v = rel - centre_b
    along = v @ a  # depth below the surface along the approach direction
    lateral = np.linalg.norm(v - np.outer(along, a), axis=1)
    ok = (lateral <= tol_mm) & (along >= depth_mm - tol_mm)
    return bool(np.any(ok))


def tracking_errors(
    obj: TrueObject,
    tr: Treated,
    centre_b: FloatArray,
    log: CycleLog,
    apply_delay_s: float,
) -> FloatArray:
    """Tool distance (mm) to where it should be relative to the true defect."""
    if not tr.cmd_t:
        return np.zeros(0)
    t_cmd = np.asarray(tr.cmd_t) + apply_delay_s
    off = np.asarray(tr.cmd_offset)
    t_log = log.t_s[: log.n]
    idx = np.searchsorted(t_log, t_cmd - 1e-9)
    ok = idx < log.n
    idx = idx[ok]
    off = off[ok]
    tool = log.tool[idx]
    s = log.s_true[idx]
    want = defect_truth_m(obj, centre_b, s) + off
    return np.asarray(np.linalg.norm(tool - want, axis=1))


def match_true_defect(
    obj: TrueObject, surface_b: Sequence[float], max_dist_mm: float
) -> tuple[int, float]:
    """Index of the true defect nearest to a reported surface point (-1 if none near)."""
    best, best_d = -1, math.inf
    for i, (_d, p, _n) in enumerate(obj.spec.defects_in_b(obj.beam_height_mm)):
        dist = float(np.linalg.norm(np.asarray(surface_b) - p))
        if dist < best_d:
            best, best_d = i, dist
    if best_d > max_dist_mm:
        return -1, best_d
    return best, best_d


@dataclass(frozen=True)
class RealtimeRemoval:
    """Removal by sim_hw's truth in a real-time run (:func:`realtime_removal`)."""

    true_treatable: int
    """True defects of the classes the recipe treats, large enough to be reported, on
    objects that went all the way through the window."""
    removed: int
    removed_by_class: dict[str, int]
    true_by_class: dict[str, int]
    objects_passed: int
    rows: int


def realtime_removal(
    truth_log: str | Path,
    specs: Sequence[TuberSpec],
    *,
    beam_height_mm: float,
    window_end_x_mm: float,
    treatment_of: Callable[[str], str],
    min_defect_diameter_mm: float,
    jet_reach_mm: float,
    mill_depth_mm: float,
    tolerance_mm: float,
) -> RealtimeRemoval:
    """Which true defects the tool really removed, from sim_hw's ``--truth-log``.

    ``treatment_of`` maps a defect class to ``"water_jet"``, ``"mill"`` or ``"ignore"``.
    A lockstep run scores each treatment against the true defect it was meant for; a
    real-time run has no such pairing, so here a true defect counts as removed when
    the jet's footprint covered its disc (or the mill reached its depth on its axis,
    the approach along the defect's normal) at any time the jet (spindle) was on.
    """
    data = np.load(Path(truth_log))
    if "tools" in data:  # every station
        tools, jets, spindles = data["tools"], data["jets"], data["spindles"]
    else:  # a file of one tool
        tools, jets, spindles = (
            data["tool"][:, None, :],
            data["jet"][:, None],
            data["spindle"][:, None],
        )
    logs = [
        CycleLog.from_arrays(data["t_s"], data["s_true"], tools[:, k], jets[:, k], spindles[:, k])
        for k in range(tools.shape[1])
    ]
    d_mm = data["d_mm"]
    travel = float(data["travel_mm"])
    true_treatable = removed = passed = 0
    removed_by: dict[str, int] = {}
    true_by: dict[str, int] = {}
    for i, spec in enumerate(specs[: len(d_mm)]):
        if travel - float(d_mm[i]) <= window_end_x_mm + 50.0:
            continue  # not all the way through the window
        passed += 1
        obj = TrueObject(spec, -float(d_mm[i]), beam_height_mm)
        for dfc, p, n in spec.defects_in_b(beam_height_mm):
            kind = treatment_of(dfc.defect_class)
            if 2 * dfc.radius_mm < min_defect_diameter_mm or kind == "ignore":
                continue
            true_treatable += 1
            true_by[dfc.defect_class] = true_by.get(dfc.defect_class, 0) + 1
            centre = np.asarray(p, dtype=np.float64)
            approach = -np.asarray(n, dtype=np.float64)
            ok = False
            for log in logs:  # removed by any station
                if kind == "water_jet":
                    ok = jet_removed(obj, centre, dfc.radius_mm, log, log.jet, jet_reach_mm)
                else:
                    ok = mill_removed(
                        obj, centre, approach, mill_depth_mm, tolerance_mm, log, log.spindle
                    )
                if ok:
                    break
            if ok:
                removed += 1
                removed_by[dfc.defect_class] = removed_by.get(dfc.defect_class, 0) + 1
    log = logs[0]
    return RealtimeRemoval(true_treatable, removed, removed_by, true_by, passed, log.n)
