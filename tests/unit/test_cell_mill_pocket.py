"""Milling a dent with a pocket: a goal whose centre the vision is unsure of by more
than the tolerance is milled as a pocket; the tool, driven scan by scan on a running
belt, goes through the bottom of a dent located off its goal by up to that uncertainty,
and stays within the axis limits and the mill's feed. A goal known exactly (sim_hw's
truth) is a plunge, as before."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.cell.io import StationOutputs
from controller.cell.selection import DefectTask
from controller.cell.treating import advance_treatment, start_treatment, treatment_duration_s
from controller.configuration.recipe import Recipe, load_recipe
from controller.goals import DefectGoal, Treatment, goal_for
from controller.motion.trajectory import AxisLimits, BeltEstimate, TrajectoryGenerator
from controller.motion.treatment import across, mill_program
from harness.scoring import CycleLog, TrueObject, mill_removed
from sim_hw.objects import TuberSpec

PERIOD_S = 0.004
V_BELT = 500.0
LIMITS = AxisLimits(
    min_mm=(-2000.0, -300.0, -50.0),
    max_mm=(3000.0, 300.0, 300.0),
    velocity=(1500.0, 1500.0, 1000.0),
    acceleration=(20000.0, 20000.0, 15000.0),
    jerk=(1e6, 1e6, 8e5),
)


def recipe(pocket: bool) -> Recipe:
    r = load_recipe("config/recipes/potato.yaml")
    mill = replace(r.treatment.mill, pocket=pocket)
    return replace(r, treatment=replace(r.treatment, mill=mill))


def dent_task(
    normal: tuple[float, float, float], radius_mm: float, rcp: Recipe, uncertainty_mm: float
) -> DefectTask:
    n = np.asarray(normal) / np.linalg.norm(normal)
    nn = (float(n[0]), float(n[1]), float(n[2]))
    surface = (-30.0, 5.0, 40.0)
    goal, approach = goal_for(surface, nn, Treatment.MILL, rcp.treatment.l_offset_mm)
    g = DefectGoal(
        0, "dent", Treatment.MILL, surface, nn, goal, approach, radius_mm, 1.0, 0.9,
        uncertainty_mm,
    )  # fmt: skip
    return DefectTask(object_id=1, s0_mm=-200.0, goal=g, seq=0, recipe=rcp.name)


def run_treatment(task: DefectTask, rcp: Recipe) -> tuple[CycleLog, float]:
    """Drive the treatment to its end as the cell does: one generator step (or one
    streamed path point) per scan, the belt running at V_BELT."""
    belt = BeltEstimate(0.0, V_BELT, 0.0)
    gen = TrajectoryGenerator(LIMITS, PERIOD_S)
    start = task.frame.to_machine(task.goal.goal_mm, 0.0)
    gen.reset(list(start), belt)
    gen.set_target_belt(task.s0_mm, task.goal.goal_mm)
    k = 0
    while not gen.finished:  # at the goal, moving with the object, as after the approach
        k += 1
        assert k < 1000
        belt.s_mm = V_BELT * k * PERIOD_S
        gen.step(belt)
    k0 = k
    tr = start_treatment(task, rcp, PERIOD_S)
    log = CycleLog()
    out = StationOutputs()
    done = False
    while not done:
        k += 1
        assert k - k0 < 5000, "the treatment never ended"
        belt.s_mm = V_BELT * k * PERIOD_S
        done = advance_treatment(tr, gen, out, PERIOD_S)
        if tr.point is not None:
            p = gen.set_state_belt(task.s0_mm, tr.point, tr.point_velocity, belt)
            tr.point = None
        else:
            p = gen.step(belt)
        assert all(LIMITS.min_mm[i] <= p[i] <= LIMITS.max_mm[i] for i in range(3))
        log.append(k * PERIOD_S, belt.s_mm, p, False, out.spindle)
    return log, (k - k0) * PERIOD_S


def removed(log: CycleLog, task: DefectTask, shift_b: np.ndarray, tol: float) -> bool:
    """The scoring's criterion for a true dent at the goal's surface point + shift_b."""
    spec = TuberSpec(0, (35.0, 25.0, 20.0), (), 0.0, 0.0, 0.0, (), 0)
    # The object's belt frame: M at belt travel s is B + (s - s0) X; TrueObject uses
    # u + s, so u = -s0.
    obj = TrueObject(spec, -task.s0_mm, 0.0)
    centre = np.asarray(task.goal.surface_mm) + shift_b
    return mill_removed(
        obj,
        centre,
        np.asarray(task.goal.approach_dir),
        3.0,
        tol,
        log,
        log.spindle[: log.n],
    )


@pytest.mark.parametrize("normal", [(0.0, 0.0, 1.0), (0.5, -0.3, 0.8), (-0.2, 0.9, 0.4)])
def test_pocket_reaches_a_dent_located_off_by_up_to_its_uncertainty(
    normal: tuple[float, float, float],
) -> None:
    rcp = recipe(True)
    tol = rcp.treatment.tolerance_mm
    task = dent_task(normal, 6.0, rcp, 2.8)  # pocket radius 1.8 mm
    assert rcp.treatment.mill.pocket_radius_mm(task.goal, tol) == pytest.approx(1.8)
    log, took_s = run_treatment(task, rcp)
    u, v = across(task.goal.approach_dir)
    for ang in range(0, 360, 30):
        for off in (0.0, 1.4, 2.7):
            a = math.radians(ang)
            shift = off * (math.cos(a) * np.asarray(u) + math.sin(a) * np.asarray(v))
            assert removed(log, task, shift, tol), (ang, off)
    # ... and the estimate the scheduler plans with covers what it took, not much more.
    est = treatment_duration_s(task, rcp, Treatment.MILL)
    assert took_s <= est + PERIOD_S <= 1.15 * took_s


def test_a_goal_known_exactly_is_a_plunge_that_misses_a_dent_off_by_more_than_the_tolerance() -> (
    None
):
    rcp = recipe(True)
    tol = rcp.treatment.tolerance_mm
    exact = dent_task((0.5, -0.3, 0.8), 6.0, rcp, 0.0)
    assert rcp.treatment.mill.pocket_radius_mm(exact.goal, tol) == 0.0
    log, took_s = run_treatment(exact, rcp)
    u, _v = across(exact.goal.approach_dir)
    assert removed(log, exact, np.zeros(3), tol)
    assert not removed(log, exact, 1.6 * np.asarray(u), tol)
    assert took_s <= treatment_duration_s(exact, rcp, Treatment.MILL) + PERIOD_S
    # An uncertain goal gets its pocket, unless the recipe has no `pocket`.
    unsure = dent_task((0.5, -0.3, 0.8), 6.0, rcp, 2.8)
    log2, _ = run_treatment(unsure, rcp)
    assert removed(log2, unsure, 1.6 * np.asarray(u), tol)
    plain = recipe(False)
    assert plain.treatment.mill.pocket_radius_mm(unsure.goal, tol) == 0.0
    log3, _ = run_treatment(unsure, plain)
    assert not removed(log3, unsure, 1.6 * np.asarray(u), tol)


def test_the_pocket_is_capped_by_the_recipe_and_the_defect() -> None:
    rcp = recipe(True)
    mill = rcp.treatment.mill
    tol = rcp.treatment.tolerance_mm
    up = (0.0, 0.0, 1.0)
    assert mill.pocket_radius_mm(dent_task(up, 6.0, rcp, 0.9).goal, tol) == 0.0
    assert mill.pocket_radius_mm(dent_task(up, 6.0, rcp, 9.0).goal, tol) == mill.pocket_max_mm
    assert mill.pocket_radius_mm(dent_task(up, 1.5, rcp, 9.0).goal, tol) == 1.5


def test_pocket_path_lies_across_the_approach_within_its_radius_at_the_mill_feed() -> None:
    d = (0.3, 0.1, -0.95)
    prog = mill_program(d, 10.0, 3.0, 60.0, 0.03, 2.0, 2.0, PERIOD_S)
    offs = np.asarray(prog.pocket_offsets)
    dn = np.asarray(d) / np.linalg.norm(d)
    assert np.abs(offs @ dn).max() < 1e-9  # in the plane across the approach
    # The ring's ramp-down runs on along its tangent a little.
    assert np.linalg.norm(offs, axis=1).max() <= 2.0 + 0.8
    step = np.linalg.norm(np.diff(offs, axis=0), axis=1) / PERIOD_S
    assert step.max() <= 60.0 * 1.05
    assert mill_program(d, 10.0, 3.0, 60.0, 0.03).pocket_offsets == ()


def test_the_jet_spiral_widens_by_the_uncertainty_beyond_the_tolerance() -> None:
    rcp = load_recipe("config/recipes/potato.yaml")
    wj = rcp.treatment.water_jet
    tol = rcp.treatment.tolerance_mm
    assert wj.cover_uncertainty
    surface = (0.0, 0.0, 40.0)
    up = (0.0, 0.0, 1.0)
    goal, approach = goal_for(surface, up, Treatment.WATER_JET, rcp.treatment.l_offset_mm)

    def spot(u: float) -> DefectGoal:
        return DefectGoal(0, "dark_spot", Treatment.WATER_JET, surface, up, goal, approach, 5.0,
                          78.5, 0.9, u)  # fmt: skip

    base = 5.0 + wj.coverage_margin_mm
    assert wj.spiral_radius_mm(spot(0.0), tol) == base
    assert wj.spiral_radius_mm(spot(tol), tol) == base
    assert wj.spiral_radius_mm(spot(4.0), tol) == pytest.approx(base + 4.0 - tol)
    assert wj.spiral_radius_mm(spot(40.0), tol) == pytest.approx(base + wj.uncertainty_max_mm)
    off = replace(wj, cover_uncertainty=False)
    assert off.spiral_radius_mm(spot(4.0), tol) == base
    # The program and the time the scheduler plans with follow it.
    task = DefectTask(1, -200.0, spot(4.0), 0, rcp.name)
    tr = start_treatment(task, rcp, PERIOD_S)
    assert tr.program.radius_mm == pytest.approx(base + 3.0)
    plain = DefectTask(1, -200.0, spot(0.0), 0, rcp.name)
    assert treatment_duration_s(task, rcp, Treatment.WATER_JET) > treatment_duration_s(
        plain, rcp, Treatment.WATER_JET
    )
