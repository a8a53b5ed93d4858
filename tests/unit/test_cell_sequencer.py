"""Camera and light sequencer on the virtual time base: positions, light states, close objects."""

from __future__ import annotations

from controller.cell.sequencer import CameraSequencer, CaptureRecord, SequencerSettings

PERIOD_S = 0.002
V_MM_S = 500.0
SETTINGS = SequencerSettings(
    camera_x_mm=50.0,
    trigger_offset_mm=0.0,
    frame_interval_s=1.0 / 49.0,
    pulse_cycles=1,
    idle_laser=False,
    idle_led=False,
    dead_time_s=0.004,
    trigger_delay_s=0.0002,
    counts_per_mm=100.0,
)


def simulate(
    objects: list[float], scans: int
) -> tuple[list[tuple[float, bool, bool, bool]], list[CaptureRecord], list[tuple[int, str]]]:
    caps: list[CaptureRecord] = []
    skips: list[tuple[int, str]] = []
    seq = CameraSequencer(SETTINGS, PERIOD_S, caps.append, lambda oid, r: skips.append((oid, r)))
    for i, s0 in enumerate(objects):
        seq.add(i + 1, s0, round(s0 * 100), "potato")
    trace = []
    for k in range(scans):
        t = k * PERIOD_S
        s = V_MM_S * t
        out = seq.scan(t, s, round(s * 100), V_MM_S)
        trace.append((s, out.laser, out.led, out.trigger))
    return trace, caps, skips


def test_two_exposures_laser_then_led_one_frame_interval_apart() -> None:
    trace, caps, skips = simulate([100.0], 400)
    assert not skips
    pulses = [(s, laser, led) for s, laser, led, trig in trace if trig]
    assert len(pulses) == 2
    (s1, laser1, led1), (s2, laser2, led2) = pulses
    assert laser1 and not led1
    assert led2 and not laser2
    # The first exposure happens when the leading edge is at the camera (within one scan).
    cap = caps[0]
    assert abs(cap.pattern.s_mm - (100.0 + 50.0)) <= V_MM_S * PERIOD_S
    # The recorded positions include the dead time and the trigger delay.
    assert abs(cap.pattern.s_mm - (s1 + V_MM_S * (0.004 + 0.0002))) < 1e-9
    assert cap.pattern.counts == round(cap.pattern.s_mm * 100)
    # One frame interval apart, to the nearest scan.
    assert abs((cap.led.t_s - cap.pattern.t_s) - 1.0 / 49.0) <= PERIOD_S / 2 + 1e-9
    assert abs((s2 - s1) - V_MM_S / 49.0) <= V_MM_S * PERIOD_S / 2 + 1e-9


def test_lights_steady_one_scan_before_each_pulse_and_idle_after() -> None:
    trace, _, _ = simulate([100.0], 400)
    idx = [i for i, t in enumerate(trace) if t[3]]
    first, second = idx
    assert trace[first - 1][1] and not trace[first - 1][2]  # laser on before the first pulse
    assert trace[second - 1][2] and not trace[second - 1][1]  # LED on before the second
    assert not any(t[1] or t[2] for t in trace[second + 2 :])  # idle afterwards
    assert not any(t[1] or t[2] for t in trace[: first - 1])


def test_close_objects_interleave_and_a_too_close_one_is_skipped() -> None:
    # 40 mm apart: second sequence starts after the first ends (20 ms = 10 mm of belt).
    _, caps, skips = simulate([100.0, 140.0], 600)
    assert [c.object_id for c in caps] == [1, 2]
    assert not skips
    # 5 mm apart: the second object's first exposure would fall inside the first's sequence.
    _, caps, skips = simulate([100.0, 105.0], 600)
    assert [c.object_id for c in caps] == [1]
    assert skips and skips[0][0] == 2 and "too_close" in skips[0][1]
