"""Camera and light sequencer: three exposures per object, laser grid, LED, relief.

When an object's leading edge reaches the camera position (``camera_x_mm`` plus the
recipe's ``trigger_offset_mm``), the sequencer switches the laser on and the LEDs
off, pulses the camera trigger, and records the belt position of the exposure (the
PATTERN exposure). One frame interval later (1/49 s by default) it switches the
laser off and the modules' LEDs and the raking LED on and pulses again (the LED
exposure); one frame interval after that it switches the raking LED off, the
modules' LEDs staying on, and pulses a third time (the RELIEF exposure: the ratio
of the LED and relief images cancels the skin's colour and shows its relief). Then
the lights go back to their idle state.

=========  =====  ==============  ==========
exposure   laser  LEDs (modules)  raking LED
=========  =====  ==============  ==========
PATTERN    on     off             off
LED        off    on              on
RELIEF     off    on              off
=========  =====  ==============  ==========

Outputs written in one scan take effect ``dead_time_s`` after the encoder sample
that scan read (the sample's age plus the bus and I/O actuation delay), and the
camera exposes ``trigger_delay_s`` after its trigger input. The sequencer fires
early by that much and records the *predicted* belt position, encoder count and
time of each exposure, so vision can place all three images in the object's belt
frame. Each exposure is one frame interval after the previous one, to the nearest
scan.

Lights switch one scan before each pulse, so they are steady during the exposure.
The capture record goes to ``on_capture`` when the last (relief) exposure is
triggered. Only one object is imaged at a time: an object whose first exposure
would fall before the previous object's sequence (all three exposures, about two
frame intervals) ends is skipped and reported ``too_close``.
Steps on the scan time it is given; nothing reads a clock.
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from controller.frames import BeltFrame
from drivers.units import mm_to_counts


class Phase(enum.Enum):
    PENDING = 0
    PATTERN_LIGHTS = 1
    PATTERN_PULSE = 2
    INTERVAL = 3
    LED_LIGHTS = 4
    LED_PULSE = 5
    RELIEF_INTERVAL = 6
    RELIEF_LIGHTS = 7
    RELIEF_PULSE = 8
    DONE = 9


@dataclass(frozen=True)
class Exposure:
    """One exposure: predicted belt travel (mm), encoder count and time (s)."""

    s_mm: float
    counts: int
    t_s: float


@dataclass(frozen=True)
class CaptureRecord:
    """What one trigger sequence produced, for the bundle's ``meta.json``.

    ``pattern``, ``led`` and ``relief`` are the three exposures in the order taken
    (laser grid; LEDs with the raking LED; LEDs without it).
    """

    object_id: int
    s0_mm: float
    s0_counts: int
    pattern: Exposure
    led: Exposure
    relief: Exposure
    belt_velocity_mm_s: float
    recipe: str

    @property
    def frame(self) -> BeltFrame:
        """The belt frame of the captured object."""
        return BeltFrame(self.s0_mm)


@dataclass(frozen=True)
class SequencerSettings:
    camera_x_mm: float
    trigger_offset_mm: float
    frame_interval_s: float
    pulse_cycles: int
    idle_laser: bool
    idle_led: bool
    dead_time_s: float
    trigger_delay_s: float
    counts_per_mm: float


@dataclass
class _Capture:
    object_id: int
    s0_mm: float
    s0_counts: int
    recipe: str
    settings: SequencerSettings
    phase: Phase = Phase.PENDING
    phase_cycles: int = 0
    pattern: Exposure | None = None
    led: Exposure | None = None
    led_time_s: float = 0.0
    """Scan time (s) the LED pulse is due: the pattern pulse plus one frame interval."""
    relief_time_s: float = 0.0
    """Scan time (s) the relief pulse is due: the LED pulse plus one frame interval."""


@dataclass
class LightOutputs:
    """The sequencer's outputs: laser grid, the modules' LEDs, raking LED, trigger."""

    laser: bool = False
    led: bool = False
    raking: bool = False
    trigger: bool = False


class CameraSequencer:
    """Drives laser, LEDs, raking LED and camera trigger from tracked objects' positions."""

    def __init__(
        self,
        settings: SequencerSettings,
        period_s: float,
        on_capture: Callable[[CaptureRecord], None],
        on_skip: Callable[[int, str], None],
    ) -> None:
        self.settings = settings
        self.period_s = period_s
        self._on_capture = on_capture
        self._on_skip = on_skip
        self._queue: deque[_Capture] = deque()
        self._active: _Capture | None = None
        self.out = LightOutputs(
            laser=settings.idle_laser, led=settings.idle_led, raking=settings.idle_led
        )

    def set_settings(self, settings: SequencerSettings) -> None:
        """Applies to objects added from now on (a recipe change)."""
        self.settings = settings

    @property
    def busy(self) -> bool:
        return self._active is not None or bool(self._queue)

    def add(self, object_id: int, s0_mm: float, s0_counts: int, recipe: str) -> None:
        self._queue.append(_Capture(object_id, s0_mm, s0_counts, recipe, self.settings))

    def _trigger_s(self, cap: _Capture) -> float:
        st = cap.settings
        return cap.s0_mm + st.camera_x_mm + st.trigger_offset_mm

    def _predict(
        self, cap: _Capture, s_mm: float, counts: int, v_mm_s: float, t_s: float
    ) -> Exposure:
        st = cap.settings
        lead = st.dead_time_s + st.trigger_delay_s
        ds = v_mm_s * lead
        return Exposure(s_mm + ds, counts + mm_to_counts(ds, st.counts_per_mm), t_s + lead)

    def _lights_due(self, t_s: float, pulse_s: float) -> bool:
        """Whether this scan (time ``t_s``) switches the lights for a pulse due at
        ``pulse_s``: the next scan is the one nearest to it."""
        return t_s + self.period_s + 1e-9 >= pulse_s - self.period_s / 2

    def scan(self, t_s: float, s_mm: float, counts: int, v_mm_s: float) -> LightOutputs:
        """One scan: belt travel ``s_mm`` / ``counts`` sampled for this scan, time ``t_s``."""
        out = self.out
        cap = self._active
        if cap is None and self._queue:
            nxt = self._queue[0]
            st = nxt.settings
            # Start preparing the lights one scan before the predicted trigger point.
            lead_mm = v_mm_s * (st.dead_time_s + st.trigger_delay_s + self.period_s)
            if s_mm + lead_mm >= self._trigger_s(nxt):
                cap = self._queue.popleft()
                self._active = cap
                cap.phase = Phase.PATTERN_LIGHTS
                cap.phase_cycles = 0
        # Objects that passed their trigger point while another was being imaged.
        while self._queue and self._active is not None:
            nxt = self._queue[0]
            st = nxt.settings
            lead_mm = v_mm_s * (st.dead_time_s + st.trigger_delay_s)
            if s_mm + lead_mm >= self._trigger_s(nxt):
                self._queue.popleft()
                self._on_skip(
                    nxt.object_id, "too_close: previous object's camera sequence still running"
                )
            else:
                break
        if cap is None:
            idle = self.settings
            out.laser, out.led, out.raking, out.trigger = (
                idle.idle_laser,
                idle.idle_led,
                idle.idle_led,
                False,
            )
            return out
        st = cap.settings
        cap.phase_cycles += 1
        if cap.phase is Phase.PATTERN_LIGHTS:
            out.laser, out.led, out.raking, out.trigger = True, False, False, False
            cap.phase, cap.phase_cycles = Phase.PATTERN_PULSE, 0
        elif cap.phase is Phase.PATTERN_PULSE:
            out.laser, out.led, out.raking = True, False, False
            if cap.phase_cycles == 1:
                out.trigger = True
                cap.pattern = self._predict(cap, s_mm, counts, v_mm_s, t_s)
                cap.led_time_s = t_s + st.frame_interval_s
            elif cap.phase_cycles > st.pulse_cycles:
                out.trigger = False
                cap.phase, cap.phase_cycles = Phase.INTERVAL, 0
        elif cap.phase is Phase.INTERVAL:
            out.trigger = False
            # The LEDs go on one scan before their pulse; the laser goes off with them.
            if self._lights_due(t_s, cap.led_time_s):
                out.laser, out.led, out.raking = False, True, True
                cap.phase, cap.phase_cycles = Phase.LED_LIGHTS, 0
        elif cap.phase is Phase.LED_LIGHTS:
            out.laser, out.led, out.raking = False, True, True
            out.trigger = True
            cap.led = self._predict(cap, s_mm, counts, v_mm_s, t_s)
            cap.relief_time_s = t_s + st.frame_interval_s
            cap.phase, cap.phase_cycles = Phase.LED_PULSE, 1
        elif cap.phase is Phase.LED_PULSE:
            out.laser, out.led, out.raking = False, True, True
            if cap.phase_cycles > st.pulse_cycles:
                out.trigger = False
                cap.phase, cap.phase_cycles = Phase.RELIEF_INTERVAL, 0
        elif cap.phase is Phase.RELIEF_INTERVAL:
            out.trigger = False
            # The raking LED goes off one scan before the relief pulse; the modules'
            # LEDs stay on.
            if self._lights_due(t_s, cap.relief_time_s):
                out.laser, out.led, out.raking = False, True, False
                cap.phase, cap.phase_cycles = Phase.RELIEF_LIGHTS, 0
        elif cap.phase is Phase.RELIEF_LIGHTS:
            out.laser, out.led, out.raking = False, True, False
            out.trigger = True
            relief = self._predict(cap, s_mm, counts, v_mm_s, t_s)
            assert cap.pattern is not None and cap.led is not None
            cap.phase, cap.phase_cycles = Phase.RELIEF_PULSE, 1
            self._on_capture(
                CaptureRecord(
                    cap.object_id,
                    cap.s0_mm,
                    cap.s0_counts,
                    cap.pattern,
                    cap.led,
                    relief,
                    v_mm_s,
                    cap.recipe,
                )
            )
        elif cap.phase is Phase.RELIEF_PULSE:
            out.laser, out.led, out.raking = False, True, False
            if cap.phase_cycles > st.pulse_cycles:
                out.trigger = False
                out.laser, out.led, out.raking = st.idle_laser, st.idle_led, st.idle_led
                cap.phase = Phase.DONE
                self._active = None
        return out
