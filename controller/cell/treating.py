"""Treating one defect: the water-jet spiral or the milling plunge, relative to its object.

:func:`start_treatment` makes the program of a task from its recipe; each PROCESS scan
:func:`advance_treatment` drives the tool and the jet or spindle one step along it and
says when the program is done. Both run in the object's belt frame B: the jet's path
points are streamed as they are (no Ruckig in between), the mill's plunge and return
are Ruckig targets. What the cell does around it (the window ending, lost scans,
events and counters) stays with the cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from controller.cell.io import StationOutputs
from controller.cell.selection import DefectTask
from controller.configuration.recipe import Recipe
from controller.goals import Treatment
from controller.motion.trajectory import TrajectoryGenerator
from controller.motion.treatment import (
    jet_duration_s,
    mill_duration_s,
    mill_program,
    water_jet_program,
)


@dataclass
class ActiveTreatment:
    """A treatment under way: its task, what it does, and where it is in its program."""

    task: DefectTask
    kind: Treatment
    step: int = 0
    """Water jet: the index of the next path point (one per scan)."""
    phase: int = 0
    """Mill: 0 to plunge, 1 plunging, 2 dwelling, 4 milling the pocket, 5 back to its
    centre, 3 back to the goal."""
    dwell_left_s: float = 0.0
    program: Any = None
    point: tuple[float, float, float] | None = None
    """The path point to stream this scan (water jet), set by :func:`advance_treatment`."""
    point_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


def treatment_duration_s(task: DefectTask, recipe: Recipe, kind: Treatment) -> float:
    """How long treating ``task`` takes with ``recipe``'s settings (s)."""
    tr = recipe.treatment
    if kind is Treatment.WATER_JET:
        return jet_duration_s(
            tr.water_jet.spiral_radius_mm(task.goal, tr.tolerance_mm),
            tr.water_jet.pitch_mm,
            tr.water_jet.feed_mm_s,
        )
    m = tr.mill
    return mill_duration_s(
        tr.l_offset_mm,
        m.depth_mm,
        m.feed_mm_s,
        m.dwell_s,
        m.pocket_radius_mm(task.goal, tr.tolerance_mm),
        m.pocket_pitch_mm,
    )


def start_treatment(task: DefectTask, recipe: Recipe, period_s: float) -> ActiveTreatment:
    """The treatment the task's goal asks for, with its program from ``recipe``."""
    kind = task.goal.treatment
    tr = ActiveTreatment(task, kind)
    if kind is Treatment.WATER_JET:
        wj = recipe.treatment.water_jet
        tr.program = water_jet_program(
            wj.spiral_radius_mm(task.goal, recipe.treatment.tolerance_mm),
            wj.pitch_mm,
            wj.feed_mm_s,
            period_s,
        )
    else:
        m = recipe.treatment.mill
        tr.program = mill_program(
            task.goal.approach_dir,
            recipe.treatment.l_offset_mm,
            m.depth_mm,
            m.feed_mm_s,
            m.dwell_s,
            m.pocket_radius_mm(task.goal, recipe.treatment.tolerance_mm),
            m.pocket_pitch_mm,
            period_s,
        )
    return tr


def advance_treatment(
    tr: ActiveTreatment, gen: TrajectoryGenerator, out: StationOutputs, period_s: float
) -> bool:
    """One scan of the program: the jet's next path point, or the mill's next phase,
    with the jet or the spindle on. True when the program is done (jet or spindle
    already off)."""
    task = tr.task
    g = task.goal.goal_mm
    if tr.kind is Treatment.WATER_JET:
        prog = tr.program
        n = len(prog.offsets)
        if tr.step < n:
            off = prog.offsets[tr.step]
            vel = prog.velocities[tr.step]
            tr.point = (g[0] + off[0], g[1] + off[1], g[2] + off[2])
            tr.point_velocity = vel
            out.water_jet = True
            tr.step += 1
            return False
        out.water_jet = False
        return True
    prog = tr.program
    out.spindle = True
    if tr.phase == 0:
        gen.set_target_belt(
            task.s0_mm,
            (
                g[0] + prog.plunge_offset[0],
                g[1] + prog.plunge_offset[1],
                g[2] + prog.plunge_offset[2],
            ),
            velocity_cap=prog.feed_cap,
        )
        tr.phase = 1
    elif tr.phase == 1 and gen.finished:
        tr.phase = 2
        tr.dwell_left_s = prog.dwell_s
    elif tr.phase == 2:
        tr.dwell_left_s -= period_s
        if tr.dwell_left_s <= 0:
            if prog.pocket_offsets:
                tr.phase = 4
                tr.step = 0
                _pocket_step(tr, gen, g)
            else:
                gen.set_target_belt(task.s0_mm, g)
                tr.phase = 3
    elif tr.phase == 4:
        _pocket_step(tr, gen, g)
    elif tr.phase == 5 and gen.finished:
        gen.set_target_belt(task.s0_mm, g)
        tr.phase = 3
    elif tr.phase == 3 and gen.finished:
        out.spindle = False
        return True
    return False


def _pocket_step(
    tr: ActiveTreatment, gen: TrajectoryGenerator, g: tuple[float, float, float]
) -> None:
    """The pocket's next path point, streamed as it is (like the jet's); after the last,
    back to the pocket's centre with Ruckig (phase 5)."""
    prog = tr.program
    b = prog.plunge_offset
    if tr.step < len(prog.pocket_offsets):
        off = prog.pocket_offsets[tr.step]
        tr.point = (g[0] + b[0] + off[0], g[1] + b[1] + off[1], g[2] + b[2] + off[2])
        tr.point_velocity = prog.pocket_velocities[tr.step]
        tr.step += 1
        return
    gen.set_target_belt(tr.task.s0_mm, (g[0] + b[0], g[1] + b[1], g[2] + b[2]))
    tr.phase = 5
