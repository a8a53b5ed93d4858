"""Treatment programs, relative to a defect goal in the object's belt frame B.

* Water jet: the jet points straight down. With the valve open, the nozzle spirals
  outward from above the defect centre (at the goal height) to the defect radius
  plus a coverage margin, with the recipe's pitch, then closes the ring once. Speed
  is the recipe feed, capped so the centripetal acceleration stays bounded near the
  centre and ramped at both ends. The program is a list of per-scan offsets and
  velocities; the motion layer follows it with Ruckig a few scans ahead.
* Milling: with the spindle on, plunge from the goal along the approach direction by
  ``l_offset + depth`` at the feed rate, dwell; where the recipe asks for a pocket, mill
  a spiral at that depth, in the plane across the approach, out to the pocket radius
  (the same spiral as the jet's, at the mill's feed), and come back to its centre; then
  retract to the goal. A pocket of radius ``rho`` passes within ``pitch / 2`` of every
  point of its disc, so a dent located up to ``rho + tolerance`` off its true axis still
  has the tool through its bottom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

CENTRIPETAL_LIMIT_MM_S2 = 12000.0
TURN_JERK_MM_S3 = 400_000.0
RAMP_S = 0.06
MIN_RADIUS_MM = 0.3


@dataclass(frozen=True)
class JetProgram:
    """Per-scan offsets (mm, B, relative to the goal) and velocities (mm/s)."""

    offsets: tuple[Vec3, ...]
    velocities: tuple[Vec3, ...]
    radius_mm: float


def water_jet_program(
    radius_mm: float, pitch_mm: float, feed_mm_s: float, period_s: float
) -> JetProgram:
    """The jet's path: :func:`spiral_program` in the belt plane (X, Y)."""
    return spiral_program(radius_mm, pitch_mm, feed_mm_s, period_s)


def spiral_program(
    radius_mm: float, pitch_mm: float, feed_mm_s: float, period_s: float
) -> JetProgram:
    """Spiral out to ``radius_mm`` with ``pitch_mm`` between turns, then one ring.

    The speed along the path is the feed, capped by the centripetal acceleration
    (``v <= sqrt(a_c r)``) and by the jerk of turning (``v^3 / r^2 <= J``) near the
    centre, and ramped up and down with a smoothstep, so the per-scan points can be
    streamed as setpoints without a trajectory generator in between.
    """
    radius_mm = max(radius_mm, pitch_mm / 2.0)
    k = pitch_mm / (2.0 * math.pi)
    ramp_steps = max(1, math.ceil(RAMP_S / period_s))
    # First pass: the path as (r, theta) samples at a fine arc-length step.
    offsets: list[Vec3] = []
    theta = 0.0
    r = 0.0
    ring_left = 2.0 * math.pi
    t = 0.0
    max_steps = 200_000
    while len(offsets) < max_steps:
        rr = max(r, MIN_RADIUS_MM)
        cap = min(
            feed_mm_s,
            math.sqrt(CENTRIPETAL_LIMIT_MM_S2 * rr),
            (TURN_JERK_MM_S3 * rr * rr) ** (1.0 / 3.0),
        )
        x = min(1.0, (t + period_s) / RAMP_S)
        ramp = x * x * (3.0 - 2.0 * x)
        speed = max(cap * ramp, 0.5)
        ds = speed * period_s
        if r < radius_mm:
            theta += ds / math.hypot(rr, k)
            r = min(radius_mm, k * theta)
        else:
            dtheta = ds / radius_mm
            theta += dtheta
            ring_left -= dtheta
            if ring_left <= 0:
                break
        offsets.append((r * math.cos(theta), r * math.sin(theta), 0.0))
        t += period_s
    # Ramp down: decelerate along the ring's tangent with a smoothstep, then rest.
    if offsets:
        last = offsets[-1]
        prev = offsets[-2] if len(offsets) > 1 else last
        vx = (last[0] - prev[0]) / period_s
        vy = (last[1] - prev[1]) / period_s
        px, py = last[0], last[1]
        for i in range(1, ramp_steps + 1):
            x = i / ramp_steps
            f = 1.0 - x * x * (3.0 - 2.0 * x)
            px += vx * f * period_s
            py += vy * f * period_s
            offsets.append((px, py, 0.0))
    velocities: list[Vec3] = []
    n = len(offsets)
    for i in range(n):
        a = offsets[max(i - 1, 0)]
        b = offsets[min(i + 1, n - 1)]
        span = (min(i + 1, n - 1) - max(i - 1, 0)) * period_s or period_s
        velocities.append(((b[0] - a[0]) / span, (b[1] - a[1]) / span, (b[2] - a[2]) / span))
    return JetProgram(tuple(offsets), tuple(velocities), radius_mm)


def jet_duration_s(radius_mm: float, pitch_mm: float, feed_mm_s: float) -> float:
    """Estimate of the jet program's duration (s) without building it."""
    return spiral_duration_s(radius_mm, pitch_mm, feed_mm_s)


def spiral_duration_s(radius_mm: float, pitch_mm: float, feed_mm_s: float) -> float:
    """Estimate of :func:`spiral_program`'s duration (s) without building it."""
    radius_mm = max(radius_mm, pitch_mm / 2.0)
    length = math.pi * radius_mm**2 / pitch_mm + 2.0 * math.pi * radius_mm
    return length / feed_mm_s + 2.0 * RAMP_S + 0.06


@dataclass(frozen=True)
class MillProgram:
    """Plunge target (offset from the goal, B), feed cap per axis, dwell, and the
    pocket's path: per-scan offsets and velocities relative to the plunge's end (empty
    without a pocket)."""

    plunge_offset: Vec3
    feed_cap: Vec3
    dwell_s: float
    plunge_mm: float
    pocket_offsets: tuple[Vec3, ...] = ()
    pocket_velocities: tuple[Vec3, ...] = ()
    pocket_radius_mm: float = 0.0


def across(d: Vec3) -> tuple[Vec3, Vec3]:
    """Two unit vectors that make a right-handed frame with the unit vector ``d``."""
    # Start from the machine axis least aligned with d.
    ax = min(range(3), key=lambda i: abs(d[i]))
    e = [0.0, 0.0, 0.0]
    e[ax] = 1.0
    dot = e[0] * d[0] + e[1] * d[1] + e[2] * d[2]
    u = (e[0] - dot * d[0], e[1] - dot * d[1], e[2] - dot * d[2])
    nu = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    u = (u[0] / nu, u[1] / nu, u[2] / nu)
    v = (
        d[1] * u[2] - d[2] * u[1],
        d[2] * u[0] - d[0] * u[2],
        d[0] * u[1] - d[1] * u[0],
    )
    return u, v


def mill_program(
    approach_dir: Vec3,
    l_offset_mm: float,
    depth_mm: float,
    feed_mm_s: float,
    dwell_s: float,
    pocket_radius_mm: float = 0.0,
    pocket_pitch_mm: float = 2.0,
    period_s: float = 0.002,
) -> MillProgram:
    """The plunge along ``approach_dir`` to ``depth_mm`` below the surface (the goal is
    ``l_offset_mm`` above it) and, with ``pocket_radius_mm`` > 0, the pocket's spiral at
    that depth in the plane across the approach, one point per ``period_s``."""
    n = math.sqrt(sum(c * c for c in approach_dir)) or 1.0
    d = (approach_dir[0] / n, approach_dir[1] / n, approach_dir[2] / n)
    length = l_offset_mm + depth_mm
    offset = (d[0] * length, d[1] * length, d[2] * length)
    cap = (
        max(abs(d[0]) * feed_mm_s, 1.0),
        max(abs(d[1]) * feed_mm_s, 1.0),
        max(abs(d[2]) * feed_mm_s, 1.0),
    )
    if pocket_radius_mm <= 0.0:
        return MillProgram(offset, cap, dwell_s, length)
    flat = spiral_program(pocket_radius_mm, pocket_pitch_mm, feed_mm_s, period_s)
    u, v = across(d)
    offs = tuple(
        (a * u[0] + b * v[0], a * u[1] + b * v[1], a * u[2] + b * v[2]) for a, b, _ in flat.offsets
    )
    vels = tuple(
        (a * u[0] + b * v[0], a * u[1] + b * v[1], a * u[2] + b * v[2])
        for a, b, _ in flat.velocities
    )
    return MillProgram(offset, cap, dwell_s, length, offs, vels, flat.radius_mm)


def mill_duration_s(
    l_offset_mm: float,
    depth_mm: float,
    feed_mm_s: float,
    dwell_s: float,
    pocket_radius_mm: float = 0.0,
    pocket_pitch_mm: float = 2.0,
) -> float:
    """Estimate of plunge + dwell (+ pocket and back to its centre) + retract (s)."""
    length = l_offset_mm + depth_mm
    t = length / feed_mm_s * 1.3 + dwell_s + 0.08
    if pocket_radius_mm > 0.0:
        # The spiral at the feed with its two ramps, and the short way back to its
        # centre at the axes' own speed (within 0.02 s of the programs built at
        # 60 mm/s, radii 1-6 mm).
        r = max(pocket_radius_mm, pocket_pitch_mm / 2.0)
        length = math.pi * r**2 / pocket_pitch_mm + 2.0 * math.pi * r
        t += length / feed_mm_s + 2.0 * RAMP_S + 0.05
    return t
