"""Belt-compensated, jerk-limited setpoints against an analytic moving target."""

from __future__ import annotations

import itertools
import math

from controller.motion.trajectory import AxisLimits, BeltEstimate, TrajectoryGenerator
from controller.motion.treatment import jet_duration_s, water_jet_program

PERIOD_S = 0.002
LIMITS = AxisLimits(
    min_mm=(400.0, -150.0, 2.0),
    max_mm=(1100.0, 150.0, 200.0),
    velocity=(1500.0, 1500.0, 1000.0),
    acceleration=(20000.0, 20000.0, 15000.0),
    jerk=(1e6, 1e6, 8e5),
)


def test_setpoint_converges_on_moving_target_with_belt_velocity_and_dead_time() -> None:
    v_belt = 500.0
    dead = 0.004
    belt = BeltEstimate(0.0, v_belt, dead)
    gen = TrajectoryGenerator(LIMITS, PERIOD_S)
    gen.reset([460.0, 0.0, 120.0], belt)
    s0 = -560.0  # the object's leading edge crossed the barrier 560 mm of belt ago
    goal_b = (-30.0, 12.0, 55.0)
    gen.set_target_belt(s0, goal_b)
    prev_a = [0.0, 0.0, 0.0]
    max_jerk = 0.0
    for k in range(1, 600):
        belt.s_mm = v_belt * k * PERIOD_S
        p = gen.step(belt)
        a = gen.acceleration
        max_jerk = max(max_jerk, max(abs(a[i] - prev_a[i]) / PERIOD_S for i in range(3)))
        assert not gen.clamped
        for i in range(3):
            assert abs(gen.velocity[i]) <= LIMITS.velocity[i] + 1e-6
        prev_a = list(a)
        if gen.finished:
            break
    assert gen.finished
    # After arrival the setpoint is the analytic moving target: goal + belt travel at
    # the instant the drive applies it (sample + dead time), moving at belt speed.
    for j in range(k + 1, k + 50):
        belt.s_mm = v_belt * j * PERIOD_S
        p = gen.step(belt)
        expected_x = goal_b[0] + (belt.s_mm + v_belt * dead - s0)
        assert abs(p[0] - expected_x) < 1e-6
        assert abs(p[1] - goal_b[1]) < 1e-6 and abs(p[2] - goal_b[2]) < 1e-6
        assert abs(gen.velocity[0] - v_belt) < 1e-6
    # Jerk stays within the limit (the belt term is constant velocity).
    assert max_jerk <= max(LIMITS.jerk) * 1.001


def test_setpoints_never_leave_the_software_limits() -> None:
    belt = BeltEstimate(0.0, 0.0, 0.0)
    gen = TrajectoryGenerator(LIMITS, PERIOD_S)
    gen.reset([500.0, 0.0, 100.0], belt)
    gen.set_target_machine([1500.0, 0.0, -50.0])  # beyond max x and below min z
    clamped = False
    for _ in range(2000):
        p = gen.step(belt)
        assert LIMITS.min_mm[0] <= p[0] <= LIMITS.max_mm[0]
        assert LIMITS.min_mm[2] <= p[2] <= LIMITS.max_mm[2]
        clamped = clamped or gen.clamped
    assert clamped


def test_brake_comes_to_rest_without_going_back() -> None:
    belt = BeltEstimate(0.0, 500.0, 0.004)
    gen = TrajectoryGenerator(LIMITS, PERIOD_S)
    gen.reset([500.0, 0.0, 100.0], belt)
    gen.set_target_belt(0.0, (400.0, 0.0, 100.0))  # track something moving at 500 mm/s
    for k in range(1, 200):
        belt.s_mm = 500.0 * k * PERIOD_S
        gen.step(belt)
    assert gen.velocity[0] > 400.0
    gen.brake()
    xs = []
    for k in range(200, 400):
        belt.s_mm = 500.0 * k * PERIOD_S
        xs.append(gen.step(belt)[0])
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(xs))  # never reverses
    assert abs(gen.velocity[0]) < 1e-6


def test_water_jet_spiral_covers_the_disc_and_duration_estimate_is_close() -> None:
    prog = water_jet_program(radius_mm=6.0, pitch_mm=2.0, feed_mm_s=150.0, period_s=PERIOD_S)
    pts = prog.offsets
    # Every point of the disc of radius 6 is within pitch/2 (+ a little) of the path.
    for r in (0.0, 1.5, 3.0, 4.5, 6.0):
        for ang in range(0, 360, 15):
            x, y = r * math.cos(math.radians(ang)), r * math.sin(math.radians(ang))
            d = min(math.hypot(x - p[0], y - p[1]) for p in pts)
            assert d <= 1.0 + 0.2
    duration = len(pts) * PERIOD_S
    est = jet_duration_s(6.0, 2.0, 150.0)
    assert 0.6 * duration <= est <= 1.6 * duration


def test_parked_tool_holds_the_target_exactly_and_moves_on_a_new_target() -> None:
    """Parked on a machine-frame target, the setpoint stays exactly there at rest while
    the belt runs on (no drift), and a new target starts a jerk-limited move at once."""
    belt = BeltEstimate(0.0, 500.0, 0.004)
    gen = TrajectoryGenerator(LIMITS, PERIOD_S)
    gen.reset([600.0, 20.0, 150.0], belt)
    park = [500.0, 0.0, 180.0]
    gen.set_target_machine(park)
    for k in range(1, 400):
        belt.s_mm = 500.0 * k * PERIOD_S
        gen.step(belt)
        if gen.finished:
            break
    assert gen.finished
    for k in range(400, 700):
        belt.s_mm = 500.0 * k * PERIOD_S
        assert gen.step(belt) == park
        assert gen.velocity == [0.0, 0.0, 0.0] and gen.finished
    gen.set_target_machine([520.0, 0.0, 180.0])
    p = gen.step(belt)
    assert not gen.finished
    assert park[0] < p[0] < park[0] + 0.5 * LIMITS.jerk[0] * PERIOD_S**3  # jerk-limited start
