"""Fault reactions in lockstep: each fault injected through sim_hw, its time to a safe
state measured on the bus, recovery by reset, and no record lost.

Measuring: a tap endpoint on the lockstep hub sees every frame with its virtual time.
For each fault the test finds the first frame that carries it (or, for a fault that
is an absence of frames, the cycle where the configured supervision limit is
reached), then the first cycle whose RPDOs are safe: every axis controlword asks for
a halt (bit 8) or a quick stop / disable (bit 2 clear), and the I/O module's output
byte has the water jet and the spindle off. The reaction time is counted in cycles,
the fault's cycle being cycle 1: ``1`` means the scan that read the frame wrote safe
outputs. In lockstep the plant's TPDOs of a SYNC are stamped with the next tick and
read by the scan of that tick, so this is the same count as on a real bus, where a
frame that arrived during cycle n is read at the start of cycle n + 1. The plant's
truth (jet, spindle) is checked one cycle later, when it has acted on the RPDOs.
"""

from __future__ import annotations

import dataclasses
import sqlite3
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest

from controller.cell.controller import InspectionSource
from controller.cell.statemachine import CellState
from controller.configuration.cell import CellConfig, NodeRole, load_cell
from controller.configuration.recipe import Recipe, load_recipe
from controller.goals import InspectionStatus, ObjectInspection
from drivers.canopen import objects as o
from drivers.canopen.master import CSP_DEAD_CYCLES
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
HALT_BIT = 0x0100
QUICK_STOP_BIT = 0x0004  # low = quick stop (or voltage disabled)
ENABLE_OPERATION_BIT = 0x0008  # low = no operation enabled (switched on at most)
MASTER = "master"
PLANT = "plant"


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config" / "cell-one-gantry.yaml")


@pytest.fixture(scope="module")
def recipe() -> Recipe:
    return load_recipe(ROOT / "config" / "recipes" / "potato.yaml")


@dataclass(frozen=True)
class Frame:
    t_ns: int
    cob: int
    data: bytes
    error: bool
    sender: str


@dataclass
class Step:
    """Run ``act`` once, at the first plant step where ``when`` holds."""

    name: str
    when: Callable[[], bool]
    act: Callable[[], None]
    t_ns: int = -1
    cycle: int = -1


@dataclass
class Truth:
    t_ns: int
    state: CellState
    jet: bool
    spindle: bool


@dataclass
class Scenario:
    """A lockstep production run with a script of fault injections and commands."""

    lr: LockstepRun
    cell: CellConfig
    steps: list[Step] = field(default_factory=list)
    frames: list[Frame] = field(default_factory=list)
    truth: list[Truth] = field(default_factory=list)
    replies: dict[str, str] = field(default_factory=dict)
    unrelated: list[str] = field(default_factory=list)
    _next: int = 0

    @classmethod
    def make(
        cls,
        cell: CellConfig,
        recipe: Recipe,
        out: Path,
        *,
        objects: int = 8,
        seed: int = 7,
        gap_mm: tuple[float, float] = (150.0, 350.0),
    ) -> Scenario:
        lr = LockstepRun(cell, recipe, objects, seed, out, gap_mm=gap_mm)
        sc = cls(lr, cell)
        lr.hub.connect("tap", on_frame=sc._on_frame)
        lr.after_plant_step.append(sc._after_plant_step)
        return sc

    # --- script ------------------------------------------------------------------

    def at(self, name: str, when: Callable[[], bool], act: Callable[[], None]) -> Scenario:
        self.steps.append(Step(name, when, act))
        return self

    def after(self, name: str, cycles: int, act: Callable[[], None]) -> Scenario:
        """``act`` ``cycles`` plant steps after the previous step ran."""
        prev = len(self.steps) - 1
        period = self.period_ns

        def when() -> bool:
            p = self.steps[prev]
            return p.t_ns >= 0 and self.lr.plant.t_ns >= p.t_ns + cycles * period

        return self.at(name, when, act)

    def reset_when_accepted(self, name: str, every_cycles: int = 25) -> Scenario:
        """Ask the operator to recover (Clear, then Reset and Start) every
        ``every_cycles`` until the clear is accepted (replies kept)."""
        period = self.period_ns
        prev = len(self.steps) - 1
        tries: list[str] = []

        def when() -> bool:
            p = self.steps[prev]
            if p.t_ns < 0 or (self.lr.plant.t_ns - p.t_ns) % (every_cycles * period):
                return False
            reply = self.lr.operator.recover()
            tries.append(reply)
            self.replies[name] = reply
            return reply == ""

        return self.at(name, when, lambda: None)

    def transitions(self) -> list[str]:
        """``SOURCE->TARGET reason`` of every transition, in order."""
        return [t.split(" ", 1)[1] for t in self.res.transitions]

    def step(self, name: str) -> Step:
        return next(s for s in self.steps if s.name == name)

    @property
    def period_ns(self) -> int:
        return self.cell.cycle.period_us * 1000

    def _on_frame(self, msg: can.Message) -> None:
        self.frames.append(
            Frame(
                round(msg.timestamp * 1e9),
                msg.arbitration_id,
                bytes(msg.data),
                msg.is_error_frame,
                str(msg.channel),
            )
        )

    def _after_plant_step(self) -> None:
        lr = self.lr
        plant = lr.plant
        self.truth.append(Truth(plant.t_ns, lr.ctrl.sm.state, plant.water_jet, plant.spindle))
        while self._next < len(self.steps):
            s = self.steps[self._next]
            if not s.when():
                return
            s.t_ns = plant.t_ns
            s.cycle = lr.ctrl.cycle
            s.act()
            self._next += 1
        self._reset_unrelated()

    def _reset_unrelated(self) -> None:
        """After the script: a fault nobody injected (from the motion code, say) is
        noted in ``unrelated`` and reset, so the run still ends with every object out
        of the cell and the record check means something."""
        ctrl = self.lr.ctrl
        last = self.steps[-1].t_ns if self.steps else 0
        if (
            ctrl.sm.state is not CellState.ABORTED
            or self.lr.plant.t_ns - last < 50 * self.period_ns
        ):
            return
        if not self.unrelated or self.unrelated[-1] != ctrl.fault_text:
            self.unrelated.append(ctrl.fault_text)
        if (self.lr.plant.t_ns // self.period_ns) % 25 == 0:
            self.lr.operator.recover()

    def run(self) -> None:
        self.res = self.lr.run()
        undone = [s.name for s in self.steps if s.t_ns < 0]
        assert not undone, f"script steps never ran: {undone}"

    # --- analysis ----------------------------------------------------------------

    def node_id(self, name: str) -> int:
        return next(n.node_id for n in self.cell.nodes if n.name == name)

    @property
    def axis_ids(self) -> list[int]:
        return [n.node_id for n in self.cell.nodes if n.role is NodeRole.AXIS]

    @property
    def io_id(self) -> int:
        return self.node_id(self.cell.io.node)

    def first_frame(self, pred: Callable[[Frame], bool], after_ns: int = 0) -> Frame:
        for f in self.frames:
            if f.t_ns >= after_ns and pred(f):
                return f
        raise AssertionError("no frame carries the fault")

    def master_cycles(self, from_ns: int) -> Iterator[tuple[int, list[Frame]]]:
        """The master's frames grouped by cycle (same time stamp), from ``from_ns``."""
        group: list[Frame] = []
        t = -1
        for f in self.frames:
            if f.sender != MASTER or f.t_ns < from_ns:
                continue
            if f.t_ns != t and group:
                yield t, group
                group = []
            t = f.t_ns
            group.append(f)
        if group:
            yield t, group

    def cycle_safe(self, frames: list[Frame], quick_stop: bool = False) -> bool:
        rpdo = {f.cob: f.data for f in frames}
        for nid in self.axis_ids:
            data = rpdo.get(o.RPDO_BASES[0] + nid)
            if data is None:
                return False
            cw = int.from_bytes(data[:2], "little")
            # Quick stop (bit 2 clear) or no operation enabled (bit 3 clear: disabled);
            # halt too where no quick stop is required.
            stopped = not cw & QUICK_STOP_BIT or not cw & ENABLE_OPERATION_BIT
            if not (stopped or (cw & HALT_BIT and not quick_stop)):
                return False
        io = rpdo.get(o.RPDO_BASES[0] + self.io_id)
        if io is None:
            return False
        outs = self.cell.io.outputs
        return not (io[0] >> outs.water_jet & 1 or io[0] >> outs.spindle & 1)

    def reaction_cycles(self, visible_ns: int, quick_stop: bool = False) -> int:
        """Scan cycles from the fault's cycle (1) to the first cycle with safe RPDOs."""
        for n, (_t, frames) in enumerate(self.master_cycles(visible_ns), start=1):
            if self.cycle_safe(frames, quick_stop):
                return n
        raise AssertionError("outputs never became safe")

    def safe_time_ns(self, visible_ns: int, quick_stop: bool = False) -> int:
        for t, frames in self.master_cycles(visible_ns):
            if self.cycle_safe(frames, quick_stop):
                return t
        raise AssertionError("outputs never became safe")

    def safe_until(self, from_ns: int, until_ns: int, quick_stop: bool = False) -> bool:
        """Every master cycle in [from_ns, until_ns) has safe RPDOs."""
        for t, frames in self.master_cycles(from_ns):
            if t >= until_ns:
                break
            if not self.cycle_safe(frames, quick_stop):
                return False
        return True

    def truth_at(self, t_ns: int) -> Truth:
        return next(x for x in self.truth if x.t_ns >= t_ns)

    def last_frame_of(self, cob: int, before_ns: int) -> Frame:
        found = [f for f in self.frames if f.cob == cob and f.t_ns <= before_ns]
        assert found
        return found[-1]

    def events(self, kind: str) -> list[str]:
        return [e.text for e in self.lr.events if e.kind == kind]

    def records_complete(self) -> None:
        """Every triggered object has a final row (none left in flight)."""
        triggered = {e.object_id for e in self.lr.events if e.kind == "triggered"}
        left = {e.object_id for e in self.lr.events if e.kind == "left_window"}
        assert triggered and triggered == left
        con = sqlite3.connect(self.lr.out / "production.sqlite")
        try:
            rows = dict(con.execute("SELECT status, COUNT(*) FROM objects GROUP BY status"))
        finally:
            con.close()
        assert rows.get("in_flight", 0) == 0
        assert sum(rows.values()) == len(triggered)


def jet_on(sc: Scenario) -> Callable[[], bool]:
    """While a treatment runs: the water jet or the spindle is on."""
    p = sc.lr.plant
    return lambda: (p.water_jet or p.spindle) and sc.lr.ctrl.sm.state is CellState.PROCESS


def state_is(sc: Scenario, state: CellState) -> Callable[[], bool]:
    return lambda: sc.lr.ctrl.sm.state is state


def t_s_of(sc: Scenario, t_ns: int) -> float:
    return sc.lr.time_s(t_ns)


def treated_since(sc: Scenario, t_ns: int) -> int:
    t_s = t_s_of(sc, t_ns)
    return sum(1 for e in sc.lr.events if e.kind == "defect_treated" and e.t_s >= t_s)


def resumed_after_reset(transitions: list[str]) -> bool:
    """The last clear was followed by a reset and a start-up that reached WAIT."""
    k = max(i for i, t in enumerate(transitions) if t == "ABORTED->CLEARING clear requested")
    return transitions[k + 1 : k + 6] == [
        "CLEARING->STOPPED faults cleared",
        "STOPPED->RESETTING reset requested",
        "RESETTING->IDLE drives ready, belt still",
        "IDLE->STARTING start requested",
        "STARTING->WAIT drives enabled, belt at speed",
    ]


IO_ACTUATION_CYCLES = 2
REACTIONS: dict[str, tuple[int, int]] = {}
"""Fault -> (cycles to safe RPDOs, cycles to safe plant outputs); printed at the end."""


def record(name: str, cycles: int, sc: Scenario, visible_ns: int) -> None:
    """Keep the measurement; check the plant's truth follows the RPDOs.

    The I/O module applies a synchronous RPDO at the next SYNC, which the plant
    handles one cycle after that: jet and spindle are off on the plant
    ``IO_ACTUATION_CYCLES`` after the safe RPDO.
    """
    t = sc.safe_time_ns(visible_ns)
    t_sync = next(t2 for t2, _ in sc.master_cycles(t + 1))  # the SYNC that applies it
    truth = sc.truth_at(t_sync + 1)
    assert not truth.jet and not truth.spindle
    REACTIONS[name] = (cycles, cycles + IO_ACTUATION_CYCLES)
    print(f"\nREACTION {name}: {cycles} cycle(s) to safe RPDOs")


# ---------------------------------------------------------------------- e-stop


def test_estop_quick_stops_in_the_same_cycle_and_recovers(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    sc.at("open", jet_on(sc), lambda: plant.open_estop(True))
    sc.after("refused", 100, lambda: sc.replies.__setitem__("open", sc.lr.operator.recover()))
    sc.after("close", 10, lambda: plant.open_estop(False))
    sc.after("settle", 2, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    io_tpdo = o.TPDO_BASES[0] + sc.io_id
    estop_bit = cell.io.inputs.estop_ok
    opened = sc.step("open").t_ns
    f = sc.first_frame(
        lambda f: f.cob == io_tpdo and not f.data[0] >> estop_bit & 1 and f.sender == PLANT, opened
    )
    cycles = sc.reaction_cycles(f.t_ns, quick_stop=True)
    assert cycles <= 1
    record("estop", cycles, sc, f.t_ns)
    # No motion command until the reset.
    assert sc.safe_until(f.t_ns, sc.step("reset").t_ns, quick_stop=True)
    assert sc.replies["open"] == "clear refused: e-stop chain still open"
    assert sc.replies["reset"] == ""
    assert treated_since(sc, sc.step("reset").t_ns) > 0
    sc.records_complete()


# ---------------------------------------------------------------------- drives


@pytest.mark.parametrize("persistent", [False, True])
def test_drive_fault_halts_every_axis_and_resets_when_the_cause_is_gone(
    cell: CellConfig, recipe: Recipe, tmp_path: Path, persistent: bool
) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    sc.at("trip", jet_on(sc), lambda: plant.trip_drive_fault("axis_y", 0x2310, persistent))
    sc.reset_when_accepted("try", 25)
    if persistent:
        # The drive refuses the fault reset; the cell is back in FAULT with the reason.
        sc.after("clear", 200, lambda: plant.clear_drive_fault("axis_y"))
        sc.reset_when_accepted("reset", 5)
    sc.run()
    emcy = o.EMCY_BASE + sc.node_id("axis_y")
    f = sc.first_frame(lambda f: f.cob == emcy, sc.step("trip").t_ns)
    cycles = sc.reaction_cycles(f.t_ns)
    assert cycles <= 2
    record("drive fault (EMCY)", cycles, sc, f.t_ns)
    assert sc.safe_until(f.t_ns, sc.step("try").t_ns)
    faults = sc.events("fault")
    assert any("over-current" in t for t in faults), faults
    assert sc.replies["try"] == ""
    trans = [t.split(" ", 1)[1] for t in sc.res.transitions]
    resumed = sc.step("reset" if persistent else "try").t_ns
    if persistent:
        assert "CLEARING->ABORTED drive fault persists after fault reset" in trans
        assert sc.safe_until(f.t_ns, resumed)
    assert resumed_after_reset(trans)
    assert treated_since(sc, resumed) > 0
    sc.records_complete()


def test_silent_node_faults_after_the_tpdo_supervision_and_resets_once_back(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    sc.at("silence", jet_on(sc), lambda: plant.silence_node("axis_z", True))
    sc.after("try", 100, lambda: sc.replies.__setitem__("try", sc.lr.operator.recover()))
    sc.after("back", 5, lambda: plant.silence_node("axis_z", False))
    sc.after("settle", 5, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    tpdo = o.TPDO_BASES[0] + sc.node_id("axis_z")
    last = sc.last_frame_of(tpdo, sc.step("silence").t_ns)
    visible = last.t_ns + cell.master.tpdo_missing_cycles * sc.period_ns
    cycles = sc.reaction_cycles(visible)
    assert cycles <= 2
    record("node silent (TPDO missing)", cycles, sc, visible)
    assert sc.safe_until(visible, sc.step("reset").t_ns)
    assert sc.replies["try"].startswith("clear refused: field bus fault still present")
    assert "axis_z" in sc.replies["try"]
    assert any("TPDO 0x183 missing" in t for t in sc.events("fault"))
    assert resumed_after_reset(sc.transitions())
    assert treated_since(sc, sc.step("reset").t_ns) > 0
    sc.records_complete()


def test_silent_bus_faults(cell: CellConfig, recipe: Recipe, tmp_path: Path) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    names = list(plant.nodes)

    def silence(on: bool) -> None:
        for n in names:
            plant.silence_node(n, on)

    sc.at("silence", jet_on(sc), lambda: silence(True))
    sc.after("back", 100, lambda: silence(False))
    sc.after("settle", 5, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    last = max(f.t_ns for f in sc.frames if f.sender == PLANT and f.t_ns <= sc.step("silence").t_ns)
    visible = last + cell.master.tpdo_missing_cycles * sc.period_ns
    cycles = sc.reaction_cycles(visible)
    assert cycles <= 2
    record("bus silent", cycles, sc, visible)
    assert any("bus silent" in t for t in sc.events("fault"))
    assert resumed_after_reset(sc.transitions())
    sc.records_complete()


def test_error_frames_fault(cell: CellConfig, recipe: Recipe, tmp_path: Path) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    sc.at("errors", jet_on(sc), lambda: plant.send_error_frames(2))
    sc.after("settle", 20, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    f = sc.first_frame(lambda f: f.error, sc.step("errors").t_ns)
    cycles = sc.reaction_cycles(f.t_ns)
    assert cycles <= 2
    record("bus error frames", cycles, sc, f.t_ns)
    assert any("error frame" in t for t in sc.events("fault"))
    assert resumed_after_reset(sc.transitions())
    sc.records_complete()


def test_encoder_jump_faults_and_objects_in_the_cell_are_not_treated_after(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    jump = round(4 * cell.belt.max_encoder_step_mm * cell.belt.encoder_counts_per_mm)
    in_cell: list[int] = []

    def do_jump() -> None:
        in_cell.extend(sc.lr.ctrl.objects)
        plant.jump_encoder(jump)

    sc.at("jump", jet_on(sc), do_jump)
    sc.after("settle", 20, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    enc = o.TPDO_BASES[0] + sc.node_id(cell.belt.encoder)
    before = int.from_bytes(sc.last_frame_of(enc, sc.step("jump").t_ns).data[:4], "little")
    f = sc.first_frame(
        lambda f: f.cob == enc and int.from_bytes(f.data[:4], "little") - before > jump // 2,
        sc.step("jump").t_ns,
    )
    cycles = sc.reaction_cycles(f.t_ns)
    assert cycles <= 2
    record("encoder jump", cycles, sc, f.t_ns)
    assert any("encoder jump" in t for t in sc.events("fault"))
    # Their positions are unknown now: nothing of theirs may be treated after, and
    # those not inspected yet are recorded uninspected with the reason.
    t_jump = t_s_of(sc, f.t_ns)
    late = [
        e.object_id
        for e in sc.lr.events
        if e.kind == "defect_treated" and e.object_id in in_cell and e.t_s >= t_jump
    ]
    assert in_cell and not late
    lost = [e for e in sc.lr.events if e.kind == "left_window" and e.object_id in in_cell]
    assert lost and all("position_lost" in dict(e.data)["flags"] for e in lost)
    assert resumed_after_reset(sc.transitions())
    sc.records_complete()


def test_encoder_freeze_faults(cell: CellConfig, recipe: Recipe, tmp_path: Path) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    sc.at("freeze", jet_on(sc), lambda: plant.freeze_encoder(True))
    sc.after("release", 60, lambda: plant.freeze_encoder(False))
    sc.after("settle", 20, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    enc = o.TPDO_BASES[0] + sc.node_id(cell.belt.encoder)
    frozen = [f for f in sc.frames if f.cob == enc and f.t_ns >= sc.step("freeze").t_ns]
    # The frozen_cycles-th sample equal to its predecessor makes the freeze visible.
    same = 0
    visible = -1
    prev = sc.last_frame_of(enc, sc.step("freeze").t_ns).data
    for f in frozen:
        same = same + 1 if f.data == prev else 0
        prev = f.data
        if same == cell.belt.frozen_cycles:
            visible = f.t_ns
            break
    assert visible > 0
    cycles = sc.reaction_cycles(visible)
    assert cycles <= 2
    record("encoder frozen", cycles, sc, visible)
    assert any("encoder frozen" in t for t in sc.events("fault"))
    assert resumed_after_reset(sc.transitions())
    sc.records_complete()


def test_following_error_of_a_jammed_axis_faults(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    sc = Scenario.make(cell, recipe, tmp_path)
    plant = sc.lr.plant
    drive = plant.axes["x"]
    dyn = drive.dyn
    moving = lambda: abs(drive.velocity) > 0.5 * dyn.max_velocity / 1.2  # noqa: E731
    sc.at(
        "jam",
        lambda: sc.lr.ctrl.sm.state is CellState.APPROACH and moving(),
        lambda: setattr(drive, "dyn", dataclasses.replace(dyn, max_velocity=1.0)),
    )
    sc.after("free", 50, lambda: setattr(drive, "dyn", dyn))
    sc.after("settle", 50, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    nid = sc.node_id("axis_x")
    cpm = cell.axes["x"].counts_per_mm
    window = cell.axes["x"].following_error_window_mm * cpm
    demand: dict[int, int] = {}
    visible = -1
    for f in sc.frames:
        if f.cob == o.RPDO_BASES[0] + nid:
            demand[f.t_ns] = int.from_bytes(f.data[2:6], "little", signed=True)
        elif f.cob == o.TPDO_BASES[0] + nid and f.t_ns >= sc.step("jam").t_ns:
            pos = int.from_bytes(f.data[2:6], "little", signed=True)
            errs = [
                abs(demand.get(f.t_ns - k * sc.period_ns, pos) - pos)
                for k in (CSP_DEAD_CYCLES - 1, CSP_DEAD_CYCLES, CSP_DEAD_CYCLES + 1)
            ]
            if min(errs) > window:
                visible = f.t_ns
                break
    assert visible > 0
    cycles = sc.reaction_cycles(visible)
    assert cycles <= 2
    record("following error", cycles, sc, visible)
    assert any("following error" in t for t in sc.events("fault"))
    assert resumed_after_reset(sc.transitions())
    sc.records_complete()


def test_node_reset_faults_is_configured_again_and_the_cell_resumes(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    """A drive that resets (power loss) comes back in PRE-OPERATIONAL with its default
    configuration: FAULT at once; the master configures it again by SDO, one exchange
    per cycle, and starts it; a reset is refused until then and accepted after."""
    sc = Scenario.make(cell, recipe, tmp_path, objects=6)
    plant = sc.lr.plant
    master = sc.lr.master
    seen: dict[str, object] = {}
    sc.at("reset_node", jet_on(sc), lambda: plant.power_cycle_node("axis_z"))
    sc.after(
        "try",
        5,
        lambda: seen.__setitem__("early", (sc.lr.operator.recover(), master.reconfiguring)),
    )
    sc.reset_when_accepted("reset", 5)
    sc.run()
    boot = o.HEARTBEAT_BASE + sc.node_id("axis_z")
    f = sc.first_frame(
        lambda f: f.cob == boot and f.data[:1] == b"\x00", sc.step("reset_node").t_ns
    )
    cycles = sc.reaction_cycles(f.t_ns)
    assert cycles <= 2
    record("node reset (boot-up)", cycles, sc, f.t_ns)
    assert any("unexpected boot-up" in t for t in sc.events("fault"))
    # While it is being configured, a reset is refused with the reason.
    early, busy = seen["early"]  # type: ignore[misc]
    assert busy == ("axis_z",)
    assert "field bus fault still present" in str(early), early
    # The SDO configuration went out again (PDO mapping of the drive included), then
    # NMT start, and the drive answers SYNC with its TPDO again.
    sdo_rx = o.SDO_RX_BASE + sc.node_id("axis_z")
    t_boot = f.t_ns
    sdo = [x for x in sc.frames if x.cob == sdo_rx and x.t_ns > t_boot]
    assert len(sdo) >= 20
    start = sc.first_frame(
        lambda x: (
            x.cob == o.NMT_COB_ID and x.data == bytes([o.NmtCommand.START, sc.node_id("axis_z")])
        ),
        t_boot,
    )
    assert start.t_ns > sdo[-1].t_ns
    assert sc.replies["reset"] == ""
    assert sc.step("reset").t_ns > start.t_ns
    assert resumed_after_reset(sc.transitions())
    assert treated_since(sc, sc.step("reset").t_ns) >= 1
    sc.records_complete()


# ---------------------------------------------------------------------- cycles


def test_lost_cycles_beyond_the_watchdog_stop_the_cell(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    """Scans that overrun (a stalled machine) lose slots; ``watchdog_sensitivity``
    overruns in a row are a fault: FAULT (axes halt, belt ramps down), then reset."""
    sc = Scenario.make(cell, recipe, tmp_path)
    lr = sc.lr
    stall = {"left": 0}
    overrun_ends: list[int] = []

    def slow_scan(ctx: object) -> None:
        body(ctx)  # type: ignore[arg-type]
        if stall["left"] > 0:
            stall["left"] -= 1
            lr.clock.advance(sc.period_ns + sc.period_ns // 2)  # this scan takes 1.5 periods
            overrun_ends.append(lr.clock.now_ns())

    body = lr.sched.replace_body("scan", slow_scan)
    sens = cell.cycle.watchdog_sensitivity
    sc.at("stall", jet_on(sc), lambda: stall.__setitem__("left", sens + 2))
    sc.after("settle", 100, lambda: None)
    sc.reset_when_accepted("reset", 5)
    sc.run()
    # The watchdog fault is raised at the end of the sens-th overrun in a row.
    visible = overrun_ends[sens - 1]
    cycles = sc.reaction_cycles(visible)
    assert cycles <= 2
    record("lost cycles beyond the watchdog", cycles, sc, visible)
    assert any("overruns in a row" in t for t in sc.events("fault"))
    trans = sc.transitions()
    assert any(t.endswith("->ABORTING fault") for t in trans)
    assert resumed_after_reset(trans)
    assert sc.res.report["cycle"]["lost"] >= sens
    sc.records_complete()


# ---------------------------------------------------------------------- vision, tracking


class FaultyVision:
    """Wraps the run's inspection source: a crashed worker reports the objects it held
    uninspected (what the worker's restart path does), a hung one never answers, and
    one goal can be moved outside the software limits."""

    def __init__(self, inner: InspectionSource) -> None:
        self.inner = inner
        self.crashed: set[int] = set()
        self.hung: set[int] = set()
        self.out_of_reach: set[int] = set()

    def poll(self) -> list[ObjectInspection]:
        out = []
        for insp in self.inner.poll():
            oid = insp.object_id
            if oid in self.hung:
                continue
            if oid in self.crashed:
                insp = ObjectInspection(
                    oid, InspectionStatus.UNINSPECTED, reason="vision worker crashed (restarted)"
                )
            elif oid in self.out_of_reach and insp.goals:
                g = insp.goals[0]
                far = (g.goal_mm[0], 10_000.0, g.goal_mm[2])
                insp = dataclasses.replace(
                    insp, goals=(dataclasses.replace(g, goal_mm=far), *insp.goals[1:])
                )
            out.append(insp)
        return out


def test_vision_crash_hang_and_unreachable_goal_keep_the_cell_running(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    sc = Scenario.make(cell, recipe, tmp_path, objects=8, seed=7)
    vision = FaultyVision(sc.lr.ctrl.inspections)
    vision.crashed = {2}
    vision.hung = {3}
    vision.out_of_reach = {5}
    sc.lr.ctrl.inspections = vision
    sc.run()
    rows = left_rows(sc)
    assert rows[2] == ("uninspected", "vision", "vision worker crashed (restarted)")
    assert rows[3] == (
        "uninspected",
        "no_result",
        "no vision result before the object left the window",
    )
    missed = [e for e in sc.lr.events if e.kind == "defect_missed" and e.object_id == 5]
    assert any(e.text == "goal outside the software limits" for e in missed)
    assert not any(t.endswith("ABORTING fault") for t in sc.transitions())
    assert treated_since(sc, 0) > 0
    sc.records_complete()


def left_rows(sc: Scenario) -> dict[int, tuple[str, str, str]]:
    """Object id -> (status, reason code, detail) of its final row in the records."""
    con = sqlite3.connect(sc.lr.out / "production.sqlite")
    try:
        rows = con.execute("SELECT object_id, status, reason, detail FROM objects").fetchall()
    finally:
        con.close()
    return {int(r[0]): (str(r[1]), str(r[2] or ""), str(r[3] or "")) for r in rows}


def test_barrier_chatter_between_objects_makes_no_ghosts_and_loses_no_object(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    """sim_hw's chatter (the reported beam toggling every 2 ms, 1 mm of belt) switched
    on whenever the beam is really clear, several times in every gap."""
    sc = Scenario.make(cell, recipe, tmp_path, objects=6, seed=7)
    plant = sc.lr.plant

    def flicker() -> None:
        clear = not plant.light_barrier_blocked and plant.belt_velocity_mm_s > 100.0
        on = clear and (plant.t_ns // 40_000_000) % 2 == 0
        plant.chatter_light_barrier(2.0 if on else 0.0)

    sc.lr.after_plant_step.append(flicker)
    sc.run()
    rep = sc.res.report
    passed = [p for p in plant.placed if plant.belt_travel_mm - p.d_mm > 0.0]
    assert sc.lr.ctrl.counters["chatter"] > 10
    assert rep["objects"] == len(passed) == len(plant.placed)
    assert len(sc.lr.oracle.matched) == rep["objects"]  # every object is a real one
    assert rep["objects_uninspected"] == 0
    con = sqlite3.connect(sc.lr.out / "production.sqlite")
    try:
        (chatter,) = con.execute("SELECT COUNT(*) FROM events WHERE kind = 'chatter'").fetchone()
    finally:
        con.close()
    assert chatter == sc.lr.ctrl.counters["chatter"]
    sc.records_complete()


def test_objects_too_close_are_recorded_uninspected_and_the_cell_keeps_running(
    cell: CellConfig, recipe: Recipe, tmp_path: Path
) -> None:
    """Two short pulses with leading edges closer than min_spacing_mm (a stuck-then-
    released beam between real objects): both objects, the second flagged too_close."""
    sc = Scenario.make(cell, recipe, tmp_path, objects=4, seed=7)
    plant = sc.lr.plant
    ps = recipe.product_size
    v = recipe.belt.speed_mm_s
    mm = lambda d: round(d / v * 1000 / 2) * 2  # noqa: E731  belt mm -> whole cycles (ms)
    first = ps.min_length_mm + 2.0
    gap = ps.min_gap_mm + 1.0
    assert first + gap < ps.min_spacing_mm

    def beam_clear_for(mm_clear: float) -> Callable[[], bool]:
        since: dict[str, float | None] = {"s": None}

        def when() -> bool:
            if plant.light_barrier_blocked or sc.lr.ctrl.sm.state is not CellState.WAIT:
                since["s"] = None
                return False
            start = since["s"]
            if start is None:
                start = since["s"] = plant.belt_travel_mm
            return plant.belt_travel_mm - start > mm_clear

        return when

    sc.at("block", beam_clear_for(60.0), lambda: plant.stick_light_barrier(True))
    sc.after("gap", mm(first) // 2, lambda: plant.stick_light_barrier(False))
    sc.after("block2", mm(gap) // 2, lambda: plant.stick_light_barrier(True))
    sc.after("release", mm(first) // 2, lambda: plant.stick_light_barrier(None))
    sc.run()
    flagged = [e for e in sc.lr.events if e.kind == "triggered" and "too_close" in str(e.data)]
    assert len(flagged) == 1
    rows = left_rows(sc)
    assert rows[flagged[0].object_id][0] == "uninspected"
    assert rows[flagged[0].object_id][1] == "too_close"
    assert sc.lr.ctrl.counters["too_close"] == 1
    assert not any(t.endswith("ABORTING fault") for t in sc.transitions())
    assert treated_since(sc, sc.step("release").t_ns) > 0
    sc.records_complete()
