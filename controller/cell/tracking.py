"""Object tracking by the belt encoder: light-barrier edges become tracked objects.

Everything here is in belt travel ``s`` (mm, unwrapped encoder position since start)
and steps on the scan it is given; nothing reads a clock.

The light barrier is debounced in belt millimetres, not in time, so the same recipe
works at every belt speed:

* a blocked pulse shorter than ``min_length_mm`` is chatter: no object;
* an unblocked gap shorter than ``min_gap_mm`` does not end an object (a notch or a
  flicker inside one tuber);
* a leading edge closer than ``min_spacing_mm`` to the previous object's leading
  edge still makes an object, flagged ``too_close`` (the camera sequence cannot
  image both); objects are never merged silently;
* a barrier blocked for longer than ``stuck_length_mm`` is reported stuck.

The latch is abstract (:class:`Latch`): by default the belt position of the scan
that first saw the edge (the nearest cycle); a hardware latch (touch probe, counter
capture) can supply the exact position instead.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from controller.frames import BeltFrame


class TrackEvent(enum.StrEnum):
    TRIGGERED = "triggered"
    CHATTER = "chatter"
    LENGTH = "length"
    STUCK = "stuck"
    RELEASED = "released"


@dataclass
class TrackedObject:
    """One object on the belt, known by the belt travel at its leading edge."""

    object_id: int
    s0_mm: float
    s0_counts: int
    length_mm: float | None = None
    flags: set[str] = field(default_factory=set)
    recipe: str = ""

    @property
    def frame(self) -> BeltFrame:
        """This object's belt frame."""
        return BeltFrame(self.s0_mm)

    def x_machine(self, s_mm: float, x_b: float = 0.0) -> float:
        """Machine-frame X (mm) of the point at ``x_b`` of this object's belt frame."""
        return self.frame.x_to_machine(x_b, s_mm)


class Latch(Protocol):
    """Where the belt was when the leading edge crossed the barrier."""

    def latched(self, s_mm: float, counts: int) -> tuple[float, int]: ...


class NearestCycleLatch:
    """The belt position of the scan in which the edge was first seen."""

    def latched(self, s_mm: float, counts: int) -> tuple[float, int]:
        return s_mm, counts


@dataclass(frozen=True)
class TrackingSettings:
    min_length_mm: float
    min_gap_mm: float
    min_spacing_mm: float
    stuck_length_mm: float


EventSink = Callable[[TrackEvent, TrackedObject | None, float, str], None]


class ObjectTracker:
    """Turns the sampled light-barrier state into :class:`TrackedObject` records."""

    def __init__(
        self,
        settings: TrackingSettings,
        on_event: EventSink,
        latch: Latch | None = None,
        first_id: int = 1,
    ) -> None:
        self.settings = settings
        self._emit = on_event
        self._latch = latch or NearestCycleLatch()
        self._next_id = first_id
        self._blocked = False
        self._rise_s = 0.0
        self._rise_counts = 0
        self._fall_s: float | None = None
        self._current: TrackedObject | None = None  # confirmed, still under the beam
        self._ending: TrackedObject | None = None  # beam clear, gap not yet long enough
        self._stuck = False
        self._last_lead_s: float | None = None
        self.chatter_count = 0

    @property
    def stuck(self) -> bool:
        return self._stuck

    def set_settings(self, settings: TrackingSettings) -> None:
        """Switch settings (a recipe change); takes effect for the next edge."""
        self.settings = settings

    def scan(self, blocked: bool, s_mm: float, counts: int, recipe: str = "") -> None:
        """Feed one scan: barrier state and the belt position of the same sample."""
        st = self.settings
        if blocked and not self._blocked:
            self._blocked = True
            if self._ending is not None and self._fall_s is not None:
                if s_mm - self._fall_s < st.min_gap_mm:
                    # A flicker inside one object: it continues.
                    self._current, self._ending = self._ending, None
                    self._fall_s = None
                    return
                self._finish(self._ending, self._fall_s)
            self._rise_s, self._rise_counts = self._latch.latched(s_mm, counts)
            self._current = None
        elif blocked:
            if self._current is None and s_mm - self._rise_s >= st.min_length_mm:
                self._confirm(recipe)
            if not self._stuck and s_mm - self._rise_s > st.stuck_length_mm:
                self._stuck = True
                self._emit(TrackEvent.STUCK, self._current, s_mm, "light barrier blocked too long")
        elif self._blocked:
            self._blocked = False
            if self._stuck:
                self._stuck = False
                self._emit(TrackEvent.RELEASED, self._current, s_mm, "light barrier clear again")
            if self._current is None:
                if s_mm - self._rise_s >= st.min_length_mm:
                    self._confirm(recipe)
                else:
                    self.chatter_count += 1
                    self._emit(
                        TrackEvent.CHATTER,
                        None,
                        s_mm,
                        f"pulse of {s_mm - self._rise_s:.1f} mm < min_length_mm",
                    )
                    return
            self._ending, self._current = self._current, None
            self._fall_s = s_mm
        elif (
            self._ending is not None
            and self._fall_s is not None
            and s_mm - self._fall_s >= st.min_gap_mm
        ):
            self._finish(self._ending, self._fall_s)

    def _confirm(self, recipe: str) -> None:
        obj = TrackedObject(self._next_id, self._rise_s, self._rise_counts, recipe=recipe)
        self._next_id += 1
        if (
            self._last_lead_s is not None
            and obj.s0_mm - self._last_lead_s < self.settings.min_spacing_mm
        ):
            obj.flags.add("too_close")
        self._last_lead_s = obj.s0_mm
        self._current = obj
        self._emit(TrackEvent.TRIGGERED, obj, obj.s0_mm, "leading edge")

    def _finish(self, obj: TrackedObject, fall_s: float) -> None:
        obj.length_mm = fall_s - obj.s0_mm
        self._ending = None
        self._fall_s = None
        self._emit(TrackEvent.LENGTH, obj, fall_s, f"length {obj.length_mm:.1f} mm")
