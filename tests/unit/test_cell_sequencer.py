"""Camera and light sequencer on the virtual time base: positions, light states, close objects."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from controller.cell.sequencer import CameraSequencer, CaptureRecord, SequencerSettings

PERIOD_S = 0.002
V_MM_S = 500.0
FRAME_S = 1.0 / 49.0
LEAD_S = 0.004 + 0.0002  # dead time + camera trigger delay
SETTINGS = SequencerSettings(
    camera_x_mm=50.0,
    trigger_offset_mm=0.0,
    frame_interval_s=FRAME_S,
    pulse_cycles=1,
    idle_laser=False,
    idle_led=False,
    dead_time_s=0.004,
    trigger_delay_s=0.0002,
    counts_per_mm=100.0,
)
PATTERN_LIGHTS = (True, False, False)
LED_LIGHTS = (False, True, True)
RELIEF_LIGHTS = (False, True, False)


@dataclass(frozen=True)
class Scan:
    """What the sequencer wrote in one scan (belt at ``s_mm`` at time ``t_s``)."""

    k: int
    t_s: float
    s_mm: float
    laser: bool
    led: bool
    raking: bool
    trigger: bool

    @property
    def lights(self) -> tuple[bool, bool, bool]:
        return (self.laser, self.led, self.raking)


@dataclass
class Run:
    scans: list[Scan]
    caps: list[CaptureRecord]
    capture_scans: list[int]
    """Index of the scan during which each capture record was delivered."""
    skips: list[tuple[int, str]]

    def pulses(self) -> list[Scan]:
        """The first scan of every trigger pulse (rising edges)."""
        out = []
        prev = False
        for sc in self.scans:
            if sc.trigger and not prev:
                out.append(sc)
            prev = sc.trigger
        return out


def simulate(objects: list[float], scans: int, settings: SequencerSettings = SETTINGS) -> Run:
    run = Run([], [], [], [])
    k = 0

    def captured(rec: CaptureRecord) -> None:
        run.caps.append(rec)
        run.capture_scans.append(k)

    seq = CameraSequencer(settings, PERIOD_S, captured, lambda oid, r: run.skips.append((oid, r)))
    for i, s0 in enumerate(objects):
        seq.add(i + 1, s0, round(s0 * 100), "potato")
    for k in range(scans):
        t = k * PERIOD_S
        s = V_MM_S * t
        out = seq.scan(t, s, round(s * 100), V_MM_S)
        run.scans.append(Scan(k, t, s, out.laser, out.led, out.raking, out.trigger))
    return run


def predicted(sc: Scan) -> tuple[float, int, float]:
    """Belt travel, encoder count and time of the exposure a pulse in scan ``sc`` takes."""
    s = sc.s_mm + V_MM_S * LEAD_S
    return s, round(sc.s_mm * 100) + round(V_MM_S * LEAD_S * 100), sc.t_s + LEAD_S


def test_three_exposures_pattern_led_relief_one_frame_interval_apart() -> None:
    run = simulate([100.0], 400)
    assert not run.skips
    pulses = run.pulses()
    assert len(pulses) == 3
    p1, p2, p3 = pulses
    # Laser grid alone; then the modules' LEDs with the raking LED; then without it.
    assert [p.lights for p in pulses] == [PATTERN_LIGHTS, LED_LIGHTS, RELIEF_LIGHTS]
    # The first exposure happens when the leading edge is at the camera (within one scan).
    cap = run.caps[0]
    assert abs(cap.pattern.s_mm - (100.0 + 50.0)) <= V_MM_S * PERIOD_S
    # Every recorded exposure is the one its pulse takes: dead time and trigger delay later.
    for exp, pulse in zip((cap.pattern, cap.led, cap.relief), pulses, strict=True):
        s, counts, t = predicted(pulse)
        assert abs(exp.s_mm - s) < 1e-9
        assert exp.counts == counts
        assert abs(exp.t_s - t) < 1e-9
    # Each exposure one frame interval after the previous one, to the nearest scan.
    for a, b in ((cap.pattern, cap.led), (cap.led, cap.relief)):
        assert abs((b.t_s - a.t_s) - FRAME_S) <= PERIOD_S / 2 + 1e-9
    assert abs((p2.s_mm - p1.s_mm) - V_MM_S * FRAME_S) <= V_MM_S * PERIOD_S / 2 + 1e-9
    assert abs((p3.s_mm - p2.s_mm) - V_MM_S * FRAME_S) <= V_MM_S * PERIOD_S / 2 + 1e-9
    # Positions, counts and times of the three agree with one belt speed.
    for a, b in ((cap.pattern, cap.led), (cap.led, cap.relief), (cap.pattern, cap.relief)):
        assert abs((b.s_mm - a.s_mm) - V_MM_S * (b.t_s - a.t_s)) < 1e-6
        assert abs((b.counts - a.counts) - 100.0 * (b.s_mm - a.s_mm)) <= 1.0
    assert cap.pattern.s_mm < cap.led.s_mm < cap.relief.s_mm
    assert (cap.object_id, cap.s0_mm, cap.s0_counts, cap.recipe) == (1, 100.0, 10000, "potato")
    assert cap.belt_velocity_mm_s == V_MM_S


def test_capture_delivered_once_per_object_with_the_relief_pulse() -> None:
    run = simulate([100.0, 160.0, 220.0], 800)
    assert not run.skips
    assert [c.object_id for c in run.caps] == [1, 2, 3]
    pulses = run.pulses()
    assert len(pulses) == 9
    # Delivered in the scan that triggers the third (relief) exposure, not earlier.
    assert run.capture_scans == [pulses[2].k, pulses[5].k, pulses[8].k]
    for cap, relief_pulse in zip(run.caps, pulses[2::3], strict=True):
        assert abs(cap.relief.t_s - predicted(relief_pulse)[2]) < 1e-9


def test_lights_steady_one_scan_before_each_pulse_and_idle_after() -> None:
    run = simulate([100.0], 400)
    sc = run.scans
    first, second, third = (p.k for p in run.pulses())
    assert sc[first - 1].lights == PATTERN_LIGHTS  # laser on before the first pulse
    assert sc[second - 1].lights == LED_LIGHTS  # LEDs and raking LED before the second
    assert sc[third - 1].lights == RELIEF_LIGHTS  # raking LED off before the third
    # The raking LED stays on from the LED pulse until one scan before the relief pulse.
    assert all(s.lights == LED_LIGHTS for s in sc[second - 1 : third - 1])
    assert all(s.lights == PATTERN_LIGHTS for s in sc[first - 1 : second - 1])
    idle = (False, False, False)
    assert all(s.lights == idle for s in sc[third + 1 :])  # idle afterwards
    assert all(s.lights == idle for s in sc[: first - 1])
    assert sum(s.trigger for s in sc) == 3


def test_longer_pulses_keep_their_lights_for_the_whole_pulse() -> None:
    settings = dataclasses.replace(SETTINGS, pulse_cycles=3)
    run = simulate([100.0], 400, settings)
    pulses = run.pulses()
    assert len(pulses) == 3
    for pulse, lights in zip(pulses, (PATTERN_LIGHTS, LED_LIGHTS, RELIEF_LIGHTS), strict=True):
        held = run.scans[pulse.k : pulse.k + 3]
        assert all(s.trigger and s.lights == lights for s in held)
        assert not run.scans[pulse.k + 3].trigger
    cap = run.caps[0]
    assert abs((cap.relief.t_s - cap.led.t_s) - FRAME_S) <= PERIOD_S / 2 + 1e-9


def test_idle_lights_follow_the_recipe_raking_led_with_the_leds() -> None:
    settings = dataclasses.replace(SETTINGS, idle_led=True)
    run = simulate([100.0], 400, settings)
    first, second, third = (p.k for p in run.pulses())
    # Idle: LEDs and raking LED on, laser off; the exposures still get their own lights.
    assert all(s.lights == (False, True, True) for s in run.scans[: first - 1])
    assert all(s.lights == (False, True, True) for s in run.scans[third + 1 :])
    assert [run.scans[k].lights for k in (first, second, third)] == [
        PATTERN_LIGHTS,
        LED_LIGHTS,
        RELIEF_LIGHTS,
    ]
    idle_laser = simulate([100.0], 400, dataclasses.replace(SETTINGS, idle_laser=True))
    assert idle_laser.scans[0].lights == (True, False, False)
    assert idle_laser.scans[-1].lights == (True, False, False)


def test_close_objects_follow_and_a_too_close_one_is_skipped() -> None:
    # 40 mm apart: the second sequence starts after the first ends (three exposures over
    # about 42 ms = 21 mm of belt); both objects get all three exposures.
    run = simulate([100.0, 140.0], 600)
    assert [c.object_id for c in run.caps] == [1, 2]
    assert not run.skips
    assert [p.lights for p in run.pulses()] == [PATTERN_LIGHTS, LED_LIGHTS, RELIEF_LIGHTS] * 2
    # 5 mm apart: the second object's first exposure would fall inside the first's sequence.
    run = simulate([100.0, 105.0], 600)
    assert [c.object_id for c in run.caps] == [1]
    assert run.skips and run.skips[0][0] == 2 and "too_close" in run.skips[0][1]


def test_too_close_accounts_for_the_relief_exposure() -> None:
    # 15 mm apart (30 ms at 500 mm/s): after the LED exposure (20 ms) but before the relief
    # exposure (40 ms) of the first object, so the second object must be skipped, and the
    # first keeps its full sequence.
    run = simulate([100.0, 115.0], 600)
    assert [c.object_id for c in run.caps] == [1]
    assert [s[0] for s in run.skips] == [2]
    assert "too_close" in run.skips[0][1]
    pulses = run.pulses()
    assert [p.lights for p in pulses] == [PATTERN_LIGHTS, LED_LIGHTS, RELIEF_LIGHTS]
    # Its first exposure would have come after the first object's LED exposure: with two
    # exposures per object it would have been imaged.
    second_first_exposure_s = 115.0 + 50.0
    assert run.caps[0].led.s_mm < second_first_exposure_s < run.caps[0].relief.s_mm
    # Just past the end of the sequence (22 mm = 44 ms) both are imaged.
    run = simulate([100.0, 122.0], 600)
    assert [c.object_id for c in run.caps] == [1, 2]
    assert not run.skips
