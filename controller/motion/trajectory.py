"""Jerk-limited, belt-compensated setpoints for the gantry (Ruckig community edition).

The generator keeps the commanded tool state (position, velocity, acceleration per
axis) in the machine frame M, mm. It works in one of two frames:

* ``M`` (parking, moves with no object): Ruckig steps towards a static target in M.
* an object's belt frame ``B`` (approach and treatment): relative to the belt the
  object stands still, so the target is static in B and Ruckig plans there, with
  the X velocity bounds shifted by the belt velocity so the *machine* velocity stays
  within the axis limit (``v_M = v_B + v_belt``). Each setpoint is then
  ``p_M = p_B + (s_pred - s0) X`` and ``v_M = v_B + v_belt X``, where ``s_pred`` is
  the belt travel predicted for the instant the drive applies the setpoint (the
  encoder sample's age plus the bus dead time, :class:`BeltEstimate`).

Switching frames converts the current state, so the setpoint never jumps. Software
limits clamp every setpoint (the clamp is reported, never silent).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    Synchronization,
    Trajectory,
)

from controller.frames import BeltFrame

AXES = 3
X = 0
RETRY_ACCEL_SCALE = 1.05
SNAP_MM = 1e-6
SNAP_MM_S = 1e-5
SNAP_MM_S2 = 1e-2
EDGE_MARGIN_MM = 20.0
"""A belt-frame target is kept this far inside the X travel of the machine."""
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO_LIST = [0.0, 0.0, 0.0]
_OK = (Result.Working, Result.Finished)


@dataclass(frozen=True)
class AxisLimits:
    """Per-axis limits in the machine frame (mm, mm/s, mm/s^2, mm/s^3)."""

    min_mm: tuple[float, float, float]
    max_mm: tuple[float, float, float]
    velocity: tuple[float, float, float]
    acceleration: tuple[float, float, float]
    jerk: tuple[float, float, float]


class Frame(enum.Enum):
    MACHINE = "M"
    BELT = "B"


@dataclass
class BeltEstimate:
    """Belt travel and velocity as the motion layer sees them in one scan.

    ``s_mm`` is the encoder sample read this scan, ``v_mm_s`` its velocity estimate,
    ``dead_time_s`` the time from that sample to the drive applying a setpoint.
    """

    s_mm: float = 0.0
    v_mm_s: float = 0.0
    dead_time_s: float = 0.0

    def predicted(self) -> float:
        """Belt travel (mm) when the setpoint computed now takes effect."""
        return self.s_mm + self.v_mm_s * self.dead_time_s


class TrajectoryGenerator:
    """One Ruckig instance stepping every scan; targets in M or in an object's B."""

    def __init__(self, limits: AxisLimits, period_s: float) -> None:
        self.limits = limits
        self.period_s = period_s
        self._otg = Ruckig(AXES, period_s)
        self._calc = Ruckig(AXES)
        self._inp = InputParameter(AXES)
        self._out = OutputParameter(AXES)
        self._traj = Trajectory(AXES)
        self.position = [0.0, 0.0, 0.0]
        self.velocity = [0.0, 0.0, 0.0]
        self.acceleration = [0.0, 0.0, 0.0]
        self.frame = Frame.MACHINE
        self.frame_s0 = 0.0
        self.target = [0.0, 0.0, 0.0]
        self.target_velocity = [0.0, 0.0, 0.0]
        self.velocity_scale = 1.0
        self.velocity_cap: tuple[float, float, float] | None = None
        self.minimum_duration: float | None = None
        self.phase_sync = True
        self.braking = False
        self.held = False
        """The belt-frame target is out of the X travel: held at its edge this scan."""
        self.safe_z_mm: float | None = None
        """Height (M) above every object, where the tool waits when held at the edge."""
        self.finished = True
        self.clamped = False
        """This scan's setpoint was clamped to the software limits."""
        self.error = ""
        """The last Ruckig error text (empty after a scan without one)."""
        self.errors = 0
        """Scans without a position trajectory (Ruckig failed; brought to rest instead)."""
        self._last_pred = 0.0
        self._last_vb = 0.0

    def reset(self, position_m: Sequence[float], belt: BeltEstimate | None = None) -> None:
        """Take the measured position (M) as the commanded state, at rest."""
        if belt is not None:
            self._last_pred = belt.predicted()
            self._last_vb = belt.v_mm_s
        self.position = list(position_m)
        self.velocity = [0.0, 0.0, 0.0]
        self.acceleration = [0.0, 0.0, 0.0]
        self.frame = Frame.MACHINE
        self.target = list(position_m)
        self.target_velocity = [0.0, 0.0, 0.0]
        self.finished = True

    # -- frames ---------------------------------------------------------------------

    def state_in(self, frame: Frame, s0: float) -> tuple[list[float], list[float]]:
        """The last commanded position and velocity in ``frame`` (M, or B of ``s0``).

        Uses the belt prediction that went with that setpoint, so the conversion is
        exact whatever the belt did since.
        """
        p = list(self.position)
        v = list(self.velocity)
        if frame is Frame.BELT:
            p[X] = BeltFrame(s0).x_to_belt(p[X], self._last_pred)
            v[X] -= self._last_vb
        return p, v

    def brake(self) -> None:
        """Come to rest in M as fast as the limits allow (a controlled stop)."""
        self.set_target_machine(self.position)
        self.braking = True

    def set_target_machine(self, target_m: Sequence[float], velocity_scale: float = 1.0) -> None:
        """A static target in M (parking)."""
        self._set_target(Frame.MACHINE, self.frame_s0, target_m, (0.0, 0.0, 0.0), velocity_scale)

    def set_target_belt(
        self,
        s0_mm: float,
        target_b: Sequence[float],
        target_velocity_b: Sequence[float] = (0.0, 0.0, 0.0),
        velocity_scale: float = 1.0,
        phase_sync: bool = True,
        velocity_cap: tuple[float, float, float] | None = None,
        minimum_duration: float | None = None,
    ) -> None:
        """A target in the belt frame of the object latched at ``s0_mm``.

        ``velocity_cap`` bounds the belt-relative speed per axis (mm/s), e.g. a feed
        rate along a line; ``minimum_duration`` (s) makes Ruckig take at least that
        long, which turns a target a few scans ahead on a path into path following.
        """
        self._set_target(
            Frame.BELT,
            s0_mm,
            target_b,
            target_velocity_b,
            velocity_scale,
            phase_sync,
            velocity_cap,
            minimum_duration,
        )

    def _set_target(
        self,
        frame: Frame,
        s0_mm: float,
        target: Sequence[float],
        target_velocity: Sequence[float],
        velocity_scale: float,
        phase_sync: bool = True,
        velocity_cap: tuple[float, float, float] | None = None,
        minimum_duration: float | None = None,
    ) -> None:
        self.braking = False
        self.frame = frame
        self.frame_s0 = s0_mm
        self.target = list(target)
        self.target_velocity = list(target_velocity)
        self.velocity_scale = velocity_scale
        self.velocity_cap = velocity_cap
        self.minimum_duration = minimum_duration
        self.phase_sync = phase_sync
        self.finished = False

    # -- Ruckig input -----------------------------------------------------------------

    def _fill(
        self,
        inp: InputParameter,
        frame: Frame,
        s0: float,
        target: Sequence[float],
        target_velocity: Sequence[float],
        belt: BeltEstimate,
        velocity_scale: float,
        phase_sync: bool,
        start: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None,
        velocity_cap: tuple[float, float, float] | None = None,
        minimum_duration: float | None = None,
    ) -> None:
        lim = self.limits
        if start is None:
            # the last commanded state in ``frame`` (as :meth:`state_in`)
            p = list(self.position)
            v = list(self.velocity)
            if frame is Frame.BELT:
                p[X] = BeltFrame(s0).x_to_belt(p[X], self._last_pred)
                v[X] -= self._last_vb
            a = list(self.acceleration)
        else:
            p, v, a = list(start[0]), list(start[1]), list(start[2])
        vmax = [x * velocity_scale for x in lim.velocity]
        vmin = [-x for x in vmax]
        if frame is Frame.BELT:
            # Machine-frame bounds seen from the belt: v_M = v_B + v_belt.
            vb = belt.v_mm_s
            vmax[X] = max(vmax[X] - vb, 1.0)
            vmin[X] = min(vmin[X] - vb, -1.0)
        if velocity_cap is not None:
            # A feed rate is relative to the object (belt frame).
            for i in range(AXES):
                c = max(velocity_cap[i], 1.0)
                vmax[i] = max(min(vmax[i], c), 1.0)
                vmin[i] = min(max(vmin[i], -c), -1.0)
        for i in range(AXES):
            vi = v[i]
            # The state may start outside the bounds (e.g. parked in M while tracking
            # B): min(vmin, vi - 1e-6) and max(vmax, vi + 1e-6).
            lo = vi - 1e-6
            if lo < vmin[i]:
                vmin[i] = lo
            hi = vi + 1e-6
            if hi > vmax[i]:
                vmax[i] = hi
            # An axis already at its target (within float noise) is put exactly there:
            # Ruckig's position step fails on displacements of ~1e-8 mm with other
            # axes moving.
            ti = target[i]
            tvi = target_velocity[i]
            if abs(ti - p[i]) < SNAP_MM and abs(vi - tvi) < SNAP_MM_S and abs(a[i]) < SNAP_MM_S2:
                p[i], v[i], a[i] = ti, tvi, 0.0
        inp.current_position = p
        inp.current_velocity = v
        inp.current_acceleration = a
        inp.target_position = target
        inp.target_velocity = target_velocity
        inp.target_acceleration = _ZERO3
        inp.max_velocity = vmax
        inp.min_velocity = vmin
        inp.max_acceleration = lim.acceleration
        inp.max_jerk = lim.jerk
        inp.synchronization = Synchronization.Phase if phase_sync else Synchronization.No
        inp.minimum_duration = minimum_duration
        inp.control_interface = ControlInterface.Position

    def duration_to(
        self,
        frame: Frame,
        s0: float,
        target: Sequence[float],
        belt: BeltEstimate,
        start: tuple[Sequence[float], Sequence[float], Sequence[float]] | None = None,
        velocity_scale: float = 1.0,
    ) -> float:
        """Time (s) Ruckig needs from the current (or ``start``) state to ``target``.

        Returns ``math.inf`` when Ruckig finds no trajectory.
        """
        inp = InputParameter(AXES)
        self._fill(inp, frame, s0, target, (0.0, 0.0, 0.0), belt, velocity_scale, True, start)
        # Ruckig can fail numerically on a state sitting at an acceleration limit; the
        # last attempts loosen the limit a little, which changes the estimate by < 1 %.
        accel = list(inp.max_acceleration)
        for scale, sync in (
            (1.0, Synchronization.Phase),
            (1.0, Synchronization.Time),
            (1.0, Synchronization.No),
            (RETRY_ACCEL_SCALE, Synchronization.Time),
        ):
            inp.synchronization = sync
            inp.max_acceleration = [a * scale for a in accel]
            try:
                res = self._calc.calculate(inp, self._traj)
            except Exception:  # RuckigError: numerically hard input; try the next one
                continue
            if res in (Result.Working, Result.Finished):
                return float(self._traj.duration)
        # Last resort for an estimate: the same move from zero acceleration.
        inp.current_acceleration = [0.0, 0.0, 0.0]
        inp.max_acceleration = accel
        try:
            res = self._calc.calculate(inp, self._traj)
        except Exception:
            return math.inf
        return float(self._traj.duration) if res in (Result.Working, Result.Finished) else math.inf

    def _update(self, inp: InputParameter) -> Result:
        """Ruckig update with fall-backs for its rare numerical failures.

        Phase synchronization can fail when one axis barely moves; then time
        synchronization, then none, is tried. Returns the last result.
        """
        # The input as filled first: the common case, one update.
        try:
            res = self._otg.update(inp, self._out)
        except Exception as exc:  # RuckigError on invalid input; never raise here
            self.error = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
            res = Result.Error
        else:
            if res in _OK:
                self.error = ""
                return res
        accel = list(inp.max_acceleration)
        for scale, sync in (
            (1.0, Synchronization.Time),
            (1.0, Synchronization.No),
            (RETRY_ACCEL_SCALE, Synchronization.Time),
        ):
            inp.synchronization = sync
            inp.max_acceleration = [a * scale for a in accel]
            try:
                res = self._otg.update(inp, self._out)
            except Exception as exc:  # RuckigError on invalid input; never raise here
                self.error = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
                continue
            if res in _OK:
                self.error = ""
                return res
        return res

    def set_state_belt(
        self,
        s0_mm: float,
        position_b: Sequence[float],
        velocity_b: Sequence[float],
        belt: BeltEstimate,
    ) -> list[float]:
        """Stream a precomputed belt-frame path point as this scan's setpoint.

        For smooth paths generated with bounded acceleration and jerk (the water-jet
        spiral): no Ruckig in between, so the path is followed exactly. The frame
        becomes that object's; the next Ruckig target starts from this state.
        """
        pred = belt.predicted()
        p = list(BeltFrame(s0_mm).to_machine(position_b, pred))
        v = [velocity_b[0] + belt.v_mm_s, velocity_b[1], velocity_b[2]]
        a = [(v[i] - self.velocity[i]) / self.period_s for i in range(AXES)]
        self.frame = Frame.BELT
        self.frame_s0 = s0_mm
        self.target = list(position_b)
        self.target_velocity = list(velocity_b)
        self.finished = False
        return self._commit(p, v, a, belt, pred)

    def _reachable_target(
        self, belt: BeltEstimate, predicted: float
    ) -> tuple[list[float], list[float]]:
        """The target, with its X kept inside the machine's X travel at this instant.

        A belt-frame goal upstream of the travel (not yet reachable) or downstream of it
        (already gone) becomes the travel's edge, held still in M (moving at -v_belt in
        B), so the tool waits there instead of running into the software limit.
        """
        target = list(self.target)
        vel = list(self.target_velocity)
        if self.frame is Frame.BELT:
            offset = BeltFrame(self.frame_s0).travel(predicted)
            # Keep the stopping distance at the present machine speed in hand too, so
            # the tool can brake before the software limit instead of being clamped.
            v = self.velocity[X]
            stop = v * v / (2.0 * self.limits.acceleration[X])
            lo = self.limits.min_mm[X] + EDGE_MARGIN_MM + (stop if v < 0 else 0.0) - offset
            hi = self.limits.max_mm[X] - EDGE_MARGIN_MM - (stop if v > 0 else 0.0) - offset
            held = False
            self.held = False
            if target[X] < lo:
                target[X], vel[X], held = lo, -belt.v_mm_s, True
            elif target[X] > hi:
                target[X], vel[X], held = hi, -belt.v_mm_s, True
            self.held = held
            if held and self.safe_z_mm is not None:
                # Waiting at the edge of the travel while the objects ride on: wait
                # above them, never at the goal's height in their way.
                target[2] = max(target[2], self.safe_z_mm)
                vel[2] = 0.0
        return target, vel

    def step(self, belt: BeltEstimate) -> list[float]:
        """Advance one period; return the machine-frame setpoint (clamped to limits)."""
        inp = self._inp
        pred = belt.predicted()
        if (
            self.finished
            and self.frame is Frame.MACHINE
            and not self.braking
            and self.position == self.target
            and self.velocity == _ZERO_LIST
            and self.acceleration == _ZERO_LIST
            and self.target_velocity == _ZERO_LIST
        ):
            # At rest exactly on a still machine-frame target (parked): Ruckig would
            # give this state back; it is not asked.
            return self._commit(list(self.target), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], belt, pred)
        target, target_velocity = self._reachable_target(belt, pred)
        self._fill(
            inp,
            self.frame,
            self.frame_s0,
            target,
            target_velocity,
            belt,
            self.velocity_scale,
            self.phase_sync,
            velocity_cap=self.velocity_cap,
            minimum_duration=self.minimum_duration,
        )
        if target != self.target:
            # Held at the edge of the X travel: X brakes on its own, not in step with
            # the other axes (synchronised, it would overrun into the software limit).
            inp.synchronization = Synchronization.No
        if self.braking:
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity = [0.0, 0.0, 0.0]
            inp.synchronization = Synchronization.No
        res = self._update(inp)
        out = self._out
        if res in _OK:
            p = out.new_position
            v = out.new_velocity
            a = out.new_acceleration
            self.finished = res == Result.Finished and target == self.target
        else:
            # No position trajectory this scan: come to rest relative to the frame with
            # the velocity interface (jerk-limited, no jump); the next scan tries again.
            self.errors += 1
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity = [0.0, 0.0, 0.0]
            inp.synchronization = Synchronization.No
            inp.max_acceleration = list(self.limits.acceleration)
            try:
                res = self._otg.update(inp, self._out)
            except Exception:  # the velocity interface has no position constraints
                res = Result.Error
            if res in (Result.Working, Result.Finished):
                p = list(self._out.new_position)
                v = list(self._out.new_velocity)
                a = list(self._out.new_acceleration)
            else:
                p, v = self.state_in(self.frame, self.frame_s0)
                p = [p[i] + v[i] * self.period_s for i in range(AXES)]
                a = [0.0, 0.0, 0.0]
            self.finished = False
        if self.frame is Frame.BELT:
            p[X] = BeltFrame(self.frame_s0).x_to_machine(p[X], pred)
            v[X] += belt.v_mm_s
        return self._commit(p, v, a, belt, pred)

    def _commit(
        self,
        p: list[float],
        v: list[float],
        a: list[float],
        belt: BeltEstimate,
        predicted: float | None = None,
    ) -> list[float]:
        self.clamped = False
        lim = self.limits
        prev = self.position
        for i in range(AXES):
            # Inside the soft limits; an axis that is outside (at start-up) may only
            # come back in, never jump to the limit.
            lo = lim.min_mm[i]
            hi = lim.max_mm[i]
            if prev[i] < lo:
                lo = prev[i]
            elif prev[i] > hi:
                hi = prev[i]
            if p[i] < lo:
                p[i], v[i], a[i] = lo, 0.0, 0.0
                self.clamped = True
            elif p[i] > hi:
                p[i], v[i], a[i] = hi, 0.0, 0.0
                self.clamped = True
        self.position, self.velocity, self.acceleration = p, v, a
        self._last_pred = belt.predicted() if predicted is None else predicted
        self._last_vb = belt.v_mm_s
        return p

    def distance_to_target(self) -> float:
        """Distance (mm) from the commanded state to the target in the current frame."""
        p, _ = self.state_in(self.frame, self.frame_s0)
        return math.dist(p, self.target)
