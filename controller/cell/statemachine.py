"""A table-driven state machine: states, guarded transitions, one ``step()``.

Each transition is ``(source, target, reason, guard)``; ``source`` may be a set of
states (:data:`STOPPABLE`, :data:`ABORTABLE`, ...) or :data:`ANY_OPERATING` to apply
from every state listed as operating. ``step()``
evaluates the transitions of the current state in table order and takes the first
whose guard holds; every transition is logged with its reason. Requesting a
transition that the table does not hold is a bug: :class:`ImpossibleTransitionError`
names both states.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from mypy_extensions import mypyc_attr


class CellState(enum.StrEnum):
    """The cell's states: PackML's (ISA-TR88.00.02), with Execute split in four.

    WAIT, APPROACH, PROCESS and NEXT are the sub-states of PackML's Execute (see
    :data:`EXECUTE`); every other state is PackML's state of the same name.
    """

    STOPPED = "STOPPED"
    RESETTING = "RESETTING"
    IDLE = "IDLE"
    STARTING = "STARTING"
    WAIT = "WAIT"
    APPROACH = "APPROACH"
    PROCESS = "PROCESS"
    NEXT = "NEXT"
    HOLDING = "HOLDING"
    HELD = "HELD"
    UNHOLDING = "UNHOLDING"
    SUSPENDING = "SUSPENDING"
    SUSPENDED = "SUSPENDED"
    UNSUSPENDING = "UNSUSPENDING"
    STOPPING = "STOPPING"
    ABORTING = "ABORTING"
    ABORTED = "ABORTED"
    CLEARING = "CLEARING"


class UnitMode(enum.StrEnum):
    """PackML unit modes: what Execute does."""

    PRODUCTION = "PRODUCTION"
    """Objects are inspected and their defects treated."""
    MAINTENANCE = "MAINTENANCE"
    """The belt stands still; one axis at a time is jogged at a reduced speed limit."""
    MANUAL = "MANUAL"
    """Cleaning: the belt runs at the cleaning speed, the tool parked, the jet off."""


EXECUTE: frozenset[CellState] = frozenset(
    {CellState.WAIT, CellState.APPROACH, CellState.PROCESS, CellState.NEXT}
)
"""PackML's Execute: the cell produces (waits for, approaches, treats defects)."""

STOPPABLE: frozenset[CellState] = frozenset(
    {
        CellState.RESETTING,
        CellState.IDLE,
        CellState.STARTING,
        *EXECUTE,
        CellState.HOLDING,
        CellState.HELD,
        CellState.UNHOLDING,
        CellState.SUSPENDING,
        CellState.SUSPENDED,
        CellState.UNSUSPENDING,
    }
)
"""The states a Stop command leaves (for STOPPING)."""

ABORTABLE: frozenset[CellState] = frozenset(
    {*STOPPABLE, CellState.STOPPED, CellState.STOPPING, CellState.CLEARING}
)
"""The states an Abort (e-stop, fault) leaves: all but ABORTING and ABORTED."""

OPERATING: frozenset[CellState] = frozenset({CellState.STARTING, *EXECUTE})
ANY_OPERATING = "ANY_OPERATING"


def packml_state(state: CellState) -> str:
    """PackML's name of ``state`` (``Execute`` for the four sub-states)."""
    return "Execute" if state in EXECUTE else state.value.capitalize()


@mypyc_attr(native_class=False)  # compiled: an exception stays a Python class
class ImpossibleTransitionError(RuntimeError):
    def __init__(self, source: CellState, target: CellState) -> None:
        super().__init__(f"no transition {source} -> {target} in the cell's table")
        self.source = source
        self.target = target


@dataclass(frozen=True)
class Transition:
    source: CellState | frozenset[CellState] | str
    target: CellState
    reason: str
    guard: Callable[[], bool]


@dataclass(frozen=True)
class TransitionLog:
    cycle: int
    t_s: float
    source: CellState
    target: CellState
    reason: str


class StateMachine:
    """Runs a transition table; ``on_transition`` hears every change."""

    def __init__(
        self,
        initial: CellState,
        table: Sequence[Transition],
        on_transition: Callable[[TransitionLog], None],
        operating: frozenset[CellState] = OPERATING,
    ) -> None:
        self.state = initial
        self.table = tuple(table)
        self._on = on_transition
        self._operating = operating
        # The transitions that apply in each state, in table order (built once).
        self._by_state: dict[CellState, tuple[Transition, ...]] = {
            st: tuple(tr for tr in self.table if self._applies(tr, st)) for st in CellState
        }
        self.entered_t_s = 0.0
        self.entered_cycle = 0
        self.changed = True

    def _applies(self, tr: Transition, state: CellState) -> bool:
        if isinstance(tr.source, frozenset):
            return state in tr.source and tr.target != state
        if tr.source == ANY_OPERATING:
            return state in self._operating and tr.target != state
        return tr.source == state

    def step(self, cycle: int, t_s: float) -> CellState:
        """Take at most one transition; return the (possibly new) state."""
        self.changed = False
        for tr in self._by_state[self.state]:
            if tr.guard():
                self._go(tr.target, tr.reason, cycle, t_s)
                break
        return self.state

    def request(self, target: CellState, reason: str, cycle: int, t_s: float) -> None:
        """Force a transition the table holds (guards aside), e.g. from a command."""
        if not any(self._applies(tr, self.state) and tr.target == target for tr in self.table):
            raise ImpossibleTransitionError(self.state, target)
        self._go(target, reason, cycle, t_s)

    def _go(self, target: CellState, reason: str, cycle: int, t_s: float) -> None:
        log = TransitionLog(cycle, t_s, self.state, target, reason)
        self.state = target
        self.entered_t_s = t_s
        self.entered_cycle = cycle
        self.changed = True
        self._on(log)
