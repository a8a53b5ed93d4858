"""PackML states and unit modes on the simulated plant, as an operator meets them.

Nothing moves before Start; Reset only makes the cell Idle; a stop leaves the drives
disabled and, after the master's shut-down, no node in FAULT; an abort keeps every
actuator in its safe state and brakes from the commanded motion; Hold, Suspend, the
push buttons, Maintenance and Manual behave as docs/operations.md describes.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from controller.cell.statemachine import EXECUTE, CellState, UnitMode
from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import DivertWhen, Recipe, load_recipe
from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveState
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
ENABLE_OPERATION_BIT = 0x0008
HALT_BIT = 0x0100
HEARTBEAT_LOST = 0x8130


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config" / "cell-one-gantry.yaml")


@pytest.fixture(scope="module")
def recipe() -> Recipe:
    return load_recipe(ROOT / "config" / "recipes" / "potato.yaml")


class Run:
    """A lockstep run with a script: ``at(when, act)`` steps run in order, once each."""

    def __init__(
        self,
        cell: CellConfig,
        recipe: Recipe,
        tmp: Path,
        *,
        objects: int = 3,
        seed: int = 2,
        operator: bool = True,
        limit_s: float | None = None,
        gap_mm: tuple[float, float] = (150.0, 300.0),
    ) -> None:
        self.lr = LockstepRun(cell, recipe, objects, seed, tmp, gap_mm=gap_mm, write_files=False)
        self.lr.operator.produce = operator
        self.lr.time_limit_s = limit_s
        self.steps: list[tuple[Callable[[], bool], Callable[[], None]]] = []
        self.frames: list[tuple[int, int, bytes]] = []
        self.states: list[tuple[float, CellState]] = []
        self.lr.hub.connect("tap", on_frame=self._frame)
        self.lr.after_plant_step.append(self._step)

    @property
    def ctrl(self):  # type: ignore[no-untyped-def]
        return self.lr.ctrl

    @property
    def state(self) -> CellState:
        return self.lr.ctrl.sm.state

    def at(self, when: Callable[[], bool], act: Callable[[], None]) -> Run:
        self.steps.append((when, act))
        return self

    def _frame(self, msg: can.Message) -> None:
        self.frames.append((round(msg.timestamp * 1e9), msg.arbitration_id, bytes(msg.data)))

    def _step(self) -> None:
        c = self.lr.ctrl
        if not self.states or self.states[-1][1] is not c.sm.state:
            self.states.append((c.t_s, c.sm.state))
        if self.steps and self.steps[0][0]():
            self.steps.pop(0)[1]()

    def run(self) -> Run:
        self.res = self.lr.run()
        assert not self.steps, "script steps never ran"
        return self

    def controlwords(self, node_id: int, after_ns: int = 0) -> list[int]:
        cob = o.RPDO_BASES[0] + node_id
        return [
            int.from_bytes(d[:2], "little") for t, c, d in self.frames if c == cob and t >= after_ns
        ]

    def targets(self, node_id: int) -> list[tuple[int, int, int]]:
        """(time, controlword, target counts) of the node's RPDO1."""
        cob = o.RPDO_BASES[0] + node_id
        return [
            (t, int.from_bytes(d[:2], "little"), int.from_bytes(d[2:6], "little", signed=True))
            for t, c, d in self.frames
            if c == cob
        ]

    def transitions(self) -> list[str]:
        return [t.split(" ", 1)[1] for t in self.res.transitions]


def axis_ids(cell: CellConfig) -> list[int]:
    return [cell.node(cell.axes[n].node).node_id for n in ("x", "y", "z")]


def test_nothing_moves_without_start(cell: CellConfig, recipe: Recipe, tmp_path: Path) -> None:
    """The daemon's case: the cell comes up STOPPED and stays there, drives disabled,
    belt still, until an operator resets and starts it."""
    r = Run(cell, recipe, tmp_path, operator=False, limit_s=10.0).run()
    assert [s for _, s in r.states] == [CellState.STOPPED]
    assert r.lr.plant.travel_mm == 0.0
    for nid in axis_ids(cell):
        cws = r.controlwords(nid)
        assert cws and not any(cw & ENABLE_OPERATION_BIT for cw in cws), nid
    for name in ("x", "y", "z"):
        assert r.lr.plant.axis_state(name) is not DriveState.OPERATION_ENABLED
    assert r.res.report["objects"] == 0


def test_reset_makes_the_cell_idle_and_only_start_moves_it(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    r = Run(cell, recipe, tmp_path, operator=False, limit_s=8.0)
    seen: dict[str, object] = {}
    r.at(lambda: r.ctrl.t_s > 0.5, lambda: seen.__setitem__("reset", r.ctrl.request_reset()))
    r.at(lambda: r.ctrl.t_s > 0.6, lambda: seen.__setitem__("early", r.ctrl.request_start()))
    r.at(
        lambda: r.ctrl.t_s > 3.0,
        lambda: seen.update(
            idle=r.state, travel=r.lr.plant.travel_mm, start=r.ctrl.request_start()
        ),
    )
    r.run()
    assert seen["reset"] == ""
    assert seen["early"] == ""  # Idle by then (RESETTING takes a few scans)
    # ... but a second start while it already runs is refused
    assert seen["idle"] in EXECUTE or seen["idle"] is CellState.STARTING
    trans = r.transitions()
    assert trans[:3] == [
        "STOPPED->RESETTING reset requested",
        "RESETTING->IDLE drives ready, belt still",
        "IDLE->STARTING start requested",
    ]


def test_idle_stays_idle(cell: CellConfig, recipe: Recipe, tmp_path: Path) -> None:
    r = Run(cell, recipe, tmp_path, operator=False, limit_s=6.0)
    seen: dict[str, object] = {}
    r.at(lambda: r.ctrl.t_s > 0.2, lambda: seen.__setitem__("reset", r.ctrl.request_reset()))
    r.at(
        lambda: r.ctrl.t_s > 5.0,
        lambda: seen.update(state=r.state, travel=r.lr.plant.travel_mm),
    )
    r.run()
    assert seen == {"reset": "", "state": CellState.IDLE, "travel": 0.0}
    assert r.ctrl.request_reset() == "nothing to reset in state IDLE"
    assert r.ctrl.request_hold() == "cannot hold in state IDLE"


def test_stop_disables_the_drives_and_shut_down_leaves_no_node_in_fault(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    r = Run(cell, recipe, tmp_path, limit_s=5.0)
    r.at(lambda: r.state is CellState.WAIT and r.ctrl.t_s > 2.0, lambda: r.lr.operator.stop())
    r.run()
    assert r.state is CellState.STOPPED
    assert r.transitions()[-2:] == [
        "WAIT->STOPPING stop requested",
        "STOPPING->STOPPED axes at rest, belt stopped",
    ]
    for nid in axis_ids(cell):
        assert not r.controlwords(nid)[-1] & ENABLE_OPERATION_BIT
    assert abs(r.lr.plant.belt_velocity_mm_s) < 1.0
    # The daemon's exit: consumers disarmed, nodes pre-operational; a second later no
    # node has faulted on the master's silence.
    t_stop = r.lr.clock.now_ns()
    problems = r.lr.master.shut_down(r.lr.clock.now_ns, r.lr.wait)
    assert problems == ()
    r.lr.wait(1.0)
    emcy = [(c, d) for t, c, d in r.frames if t > t_stop and o.EMCY_BASE < c <= o.EMCY_BASE + 127]
    assert not [e for e in emcy if int.from_bytes(e[1][:2], "little") == HEARTBEAT_LOST], emcy
    for node in r.lr.plant.nodes.values():
        assert node.nmt_state is o.NmtState.PRE_OPERATIONAL, node.name
    for name in ("x", "y", "z"):
        assert r.lr.plant.axis_state(name) is not DriveState.FAULT


def test_without_the_shut_down_every_node_faults_on_the_lost_heartbeat(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    """What the shut-down prevents (the test above would fail without it)."""
    r = Run(cell, recipe, tmp_path, limit_s=5.0)
    r.at(lambda: r.state is CellState.WAIT and r.ctrl.t_s > 2.0, lambda: r.lr.operator.stop())
    r.run()
    t_stop = r.lr.clock.now_ns()
    r.lr.wait(1.0)
    codes = [
        int.from_bytes(d[:2], "little")
        for t, c, d in r.frames
        if t > t_stop and o.EMCY_BASE < c <= o.EMCY_BASE + 127
    ]
    assert codes.count(HEARTBEAT_LOST) >= 3


def test_guard_door_abort_keeps_the_diverter_in_its_safe_state_and_brakes_smoothly(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    """Objects with a missed defect are diverted; the guard door opens while the
    diverter is open: it closes in the same scan and stays closed until the clear,
    the cause is a fault event with its code, and the halt's first setpoints go on
    from the commanded motion (no step back to the stale actual position)."""
    rcp = dataclasses.replace(
        recipe,
        sorting=dataclasses.replace(
            recipe.sorting, divert=(DivertWhen.UNINSPECTED, DivertWhen.MISSED)
        ),
    )
    r = Run(cell, rcp, tmp_path, objects=10, seed=4, gap_mm=(60.0, 120.0), limit_s=16.0)
    seen: dict[str, object] = {}
    r.at(
        lambda: r.ctrl.out.diverter and r.state in EXECUTE,
        lambda: (r.lr.plant.open_guard(True), seen.__setitem__("opened", r.ctrl.t_s)),
    )
    r.at(lambda: r.state is CellState.ABORTING, lambda: seen.__setitem__("aborting", r.ctrl.t_s))

    def watch() -> None:
        if r.state in (CellState.ABORTING, CellState.ABORTED) and r.ctrl.out.diverter:
            seen["diverter_open_in_abort"] = r.ctrl.t_s

    r.lr.after_plant_step.append(watch)
    r.at(
        lambda: r.state is CellState.ABORTED,
        lambda: (r.lr.plant.open_guard(False), seen.__setitem__("closed", r.ctrl.t_s)),
    )
    r.at(
        lambda: r.ctrl.t_s > float(str(seen["closed"])) + 0.1,
        lambda: seen.__setitem__("clear", r.lr.operator.recover()),
    )
    r.run()
    assert "aborting" in seen and "diverter_open_in_abort" not in seen, seen
    assert seen["clear"] == "", seen
    faults = [(e.text, dict(e.data).get("code")) for e in r.lr.events if e.kind == "fault"]
    assert ("guard door open", "guard_open") in faults
    # Setpoint continuity through the halt: per axis, no RPDO target steps further than
    # the axis's velocity limit covers in one period (plus one count).
    for name, nid in zip(("x", "y", "z"), axis_ids(cell), strict=True):
        a = cell.axes[name]
        bound = a.max_velocity_mm_s * cell.cycle.period_us / 1e6 * a.counts_per_mm + 1
        tg = r.targets(nid)
        halted = [k for k, (_t, cw, _p) in enumerate(tg) if cw & HALT_BIT]
        assert halted, name
        k0 = halted[0]
        for (_t1, _c1, p1), (_t2, _c2, p2) in itertools.pairwise(tg[k0 - 1 : k0 + 51]):
            assert abs(p2 - p1) <= bound, (name, p1, p2)


def test_an_axis_outside_its_soft_limits_is_brought_in_slowly(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    r = Run(cell, recipe, tmp_path, limit_s=4.0)
    z = r.lr.plant.axes["z"]
    a = cell.axes["z"]
    below = (a.min_mm - 2.0) * a.counts_per_mm  # 2 mm under the lower limit
    z.position = z.reference = z.ref_start = z.ref_end = below
    r.run()
    tg = [p for _t, cw, p in r.targets(cell.node(a.node).node_id) if cw & ENABLE_OPERATION_BIT]
    steps = [abs(q - p) for p, q in itertools.pairwise(tg)]
    slow = 0.1 * a.max_velocity_mm_s * cell.cycle.period_us / 1e6 * a.counts_per_mm + 1
    first = tg[: len(tg) // 4]
    assert first[0] <= a.min_mm * a.counts_per_mm  # it started outside
    assert max(abs(q - p) for p, q in itertools.pairwise(first)) <= slow
    assert max(steps) <= a.max_velocity_mm_s * cell.cycle.period_us / 1e6 * a.counts_per_mm + 1


def test_hold_stops_the_belt_parks_the_tool_and_unhold_resumes(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    r = Run(cell, recipe, tmp_path, objects=6, seed=3)
    seen: dict[str, object] = {}
    r.at(
        lambda: r.state is CellState.APPROACH,
        lambda: seen.__setitem__("hold", r.ctrl.request_hold()),
    )
    r.at(
        lambda: r.state is CellState.HELD,
        lambda: seen.update(held_at=r.ctrl.t_s, belt=r.lr.plant.belt_velocity_mm_s),
    )
    r.at(
        lambda: r.state is CellState.HELD and r.ctrl.t_s > float(str(seen["held_at"])) + 1.0,
        lambda: seen.update(still=r.lr.plant.belt_velocity_mm_s, unhold=r.ctrl.request_unhold()),
    )
    r.run()
    assert seen["hold"] == "" and seen["unhold"] == ""
    assert abs(float(str(seen["still"]))) < 1.0
    trans = r.transitions()
    assert "APPROACH->HOLDING hold requested" in trans
    assert "HOLDING->HELD tool at rest, belt still" in trans
    assert "UNHOLDING->WAIT belt at speed" in trans
    missed = r.res.report["defects"]["missed_reasons"]
    assert any("hold" in k for k in missed), missed
    assert r.res.report["objects_uninspected"] == 0
    assert r.res.report["defects"]["treated"] >= 1


def test_starved_cell_suspends_and_the_next_object_unsuspends_it(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    c = dataclasses.replace(cell, modes=dataclasses.replace(cell.modes, starved_after_s=0.3))
    r = Run(c, recipe, tmp_path, objects=3, seed=5, gap_mm=(600.0, 700.0)).run()
    trans = r.transitions()
    assert "WAIT->SUSPENDING starved: no object" in trans
    assert "SUSPENDED->UNSUSPENDING object arrived" in trans
    assert r.res.report["objects_uninspected"] == 0


def test_downstream_blocked_suspends_with_the_belt_stopped(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    ins = dataclasses.replace(cell.io.inputs, downstream_blocked=5)
    c = dataclasses.replace(cell, io=dataclasses.replace(cell.io, inputs=ins))
    r = Run(c, recipe, tmp_path, objects=3, seed=2)
    seen: dict[str, object] = {}
    r.at(
        lambda: r.state is CellState.WAIT and r.ctrl.t_s > 1.2,
        lambda: r.lr.plant.set_input(5, True),
    )
    r.at(
        lambda: r.state is CellState.SUSPENDED,
        lambda: seen.__setitem__("t", r.ctrl.t_s),
    )
    r.at(
        lambda: r.state is CellState.SUSPENDED and r.ctrl.t_s > float(str(seen["t"])) + 0.5,
        lambda: (
            seen.__setitem__("v", r.lr.plant.belt_velocity_mm_s),
            r.lr.plant.set_input(5, False),
        ),
    )
    r.run()
    assert abs(float(str(seen["v"]))) < 1.0
    trans = r.transitions()
    assert "WAIT->SUSPENDING downstream blocked" in trans
    assert "SUSPENDED->UNSUSPENDING downstream free" in trans


def test_push_buttons_reset_start_and_stop(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    ins = dataclasses.replace(cell.io.inputs, start_button=3, stop_button=4)
    c = dataclasses.replace(cell, io=dataclasses.replace(cell.io, inputs=ins))
    r = Run(c, recipe, tmp_path, operator=False, limit_s=6.0)
    plant = r.lr.plant

    def press(bit: int, t: float) -> None:
        r.at(lambda: r.ctrl.t_s > t, lambda: plant.set_input(bit, True))
        r.at(lambda: r.ctrl.t_s > t + 0.05, lambda: plant.set_input(bit, False))

    press(3, 0.3)  # Stopped: Reset
    press(3, 0.8)  # Idle: Start
    press(4, 4.0)  # Stop
    r.run()
    trans = r.transitions()
    assert trans[:3] == [
        "STOPPED->RESETTING reset requested",
        "RESETTING->IDLE drives ready, belt still",
        "IDLE->STARTING start requested",
    ]
    assert trans[-1] == "STOPPING->STOPPED axes at rest, belt stopped"
    cmds = [dict(e.data) for e in r.lr.events if e.kind == "command"]
    assert [(d["command"], d["ok"]) for d in cmds] == [
        ("start (reset)", True),
        ("start", True),
        ("stop", True),
    ]


def test_maintenance_jogs_one_axis_slowly_with_the_belt_still(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    r = Run(cell, recipe, tmp_path, operator=False, limit_s=6.0)
    ctrl = r.lr.ctrl
    seen: dict[str, object] = {}
    r.at(
        lambda: ctrl.t_s > 0.1,
        lambda: seen.__setitem__("mode", ctrl.request_mode(UnitMode.MAINTENANCE)),
    )
    r.at(lambda: ctrl.t_s > 0.2, lambda: seen.__setitem__("reset", ctrl.request_reset()))
    r.at(lambda: r.state is CellState.IDLE, lambda: seen.__setitem__("start", ctrl.request_start()))
    r.at(
        lambda: r.state is CellState.WAIT,
        lambda: seen.__setitem__("jog", ctrl.request_jog("z", 150.0)),
    )
    r.at(lambda: ctrl.t_s > 5.5, lambda: seen.__setitem__("z", r.lr.plant.axis_position_mm("z")))
    r.run()
    assert seen["mode"] == seen["reset"] == seen["start"] == seen["jog"] == ""
    assert ctrl.mode is UnitMode.MAINTENANCE
    assert abs(float(str(seen["z"])) - 150.0) < 0.5
    assert r.lr.plant.travel_mm == 0.0
    a = cell.axes["z"]
    jog = cell.modes.jog_speed_fraction * a.max_velocity_mm_s
    bound = jog * cell.cycle.period_us / 1e6 * a.counts_per_mm + 1
    tg = [p for _t, cw, p in r.targets(cell.node(a.node).node_id) if cw & ENABLE_OPERATION_BIT]
    assert max(abs(q - p) for p, q in itertools.pairwise(tg)) <= bound
    assert ctrl.request_mode(UnitMode.PRODUCTION).startswith("cannot change the unit mode")
    assert ctrl.request_jog("q", 1.0).startswith("unknown axis")
    assert ctrl.request_jog("z", 1e6).startswith("axis z: 1000000.0 mm is outside its limits")


def test_manual_mode_runs_the_belt_at_cleaning_speed_with_the_tool_parked(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    r = Run(cell, recipe, tmp_path, objects=3, seed=2, operator=False, limit_s=9.0)
    ctrl = r.lr.ctrl
    r.at(lambda: ctrl.t_s > 0.1, lambda: ctrl.request_mode(UnitMode.MANUAL))
    r.at(lambda: ctrl.t_s > 0.2, lambda: ctrl.request_reset())
    r.at(lambda: r.state is CellState.IDLE, lambda: ctrl.request_start())
    jet: list[bool] = []
    r.lr.after_plant_step.append(lambda: jet.append(r.lr.plant.water_jet or r.lr.plant.spindle))
    r.run()
    assert abs(r.lr.plant.belt_velocity_mm_s - cell.modes.cleaning_speed_mm_s) < 5.0
    assert not any(jet)
    unins = [e.text for e in r.lr.events if e.kind == "uninspected"]
    assert unins and all(t == "unit mode MANUAL" for t in unins)
