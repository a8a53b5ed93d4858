"""The simulated field devices: CSP axis drive, PV belt drive, CiA 406 encoder, CiA 401 I/O.

Each is a :class:`~sim_hw.node.SimNode` whose live objects come from its physics.
Units inside a device are the device's: counts, counts/s, counts/s^2 (as on the bus).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Final

from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveState
from drivers.canopen.eds import Eds
from drivers.units import NS_PER_MS, NS_PER_S
from sim_hw.cia402_device import (
    BASE_STATUSWORD_BY_NAME,
    QUICK_STOP_ON_SLOW_DOWN_RAMP,
    QUICK_STOP_OPTIONS,
    QUICK_STOP_QUICK_STOP_RAMP,
    DriveStateMachine,
)
from sim_hw.node import Send, SimNode, Value

DEFAULT_BANDWIDTH_HZ: Final = 40.0
FOLLOWING_ERROR_DEFAULT_COUNTS: Final = 2000
FOLLOWING_ERROR_DEFAULT_TIMEOUT_MS: Final = 10
EXPONENT_BASE: Final = 10.0
BRAKE_MARGIN: Final = 0.7
"""Share of the acceleration limit the position loop plans to brake with."""
DEFAULT_INTERPOLATION_S: Final = 0.002
EXTRAPOLATED_SYNCS: Final = 10
"""SYNCs a CSP drive bridges when they are late or missing: it goes on along the last
setpoint step (as drives with setpoint extrapolation do), then holds."""
INT8_SIGN: Final = 0x80
INT8_RANGE: Final = 0x100
_HALT: Final = int(o.Controlword.HALT)
_SW_FOLLOWS: Final = int(o.Statusword.DRIVE_FOLLOWS_COMMAND)
_SW_FOLLOWING_ERROR: Final = int(o.Statusword.FOLLOWING_ERROR)
_SW_LIMIT: Final = int(o.Statusword.INTERNAL_LIMIT_ACTIVE)
_SW_TARGET_REACHED: Final = int(o.Statusword.TARGET_REACHED)
_CSP: Final = int(o.OperationMode.CYCLIC_SYNC_POSITION)
_CONTROLWORD: Final = o.CONTROLWORD
_MODES_OF_OPERATION: Final = o.MODES_OF_OPERATION
_TARGET_POSITION_KEY: Final = (o.TARGET_POSITION, 0)
_TARGET_VELOCITY_KEY: Final = (o.TARGET_VELOCITY, 0)
_ENABLED: Final = DriveState.OPERATION_ENABLED
_NUMBER: Final = (int, float)
TWO_PI: Final = 2.0 * math.pi
BRAKE_FACTOR: Final = 2.0 * BRAKE_MARGIN
_PV: Final = int(o.OperationMode.PROFILE_VELOCITY)
DEFAULT_STOP_DECELERATION: Final = 1_000_000.0
"""counts/s^2: the stop ramps of a drive without dynamics of its own (the belt drive) when
neither the ramp's object nor the max deceleration 0x60C6 is set."""
_PARAMETERS: Final = frozenset(
    {
        o.INTERPOLATION_TIME_PERIOD,
        o.SOFTWARE_POSITION_LIMIT,
        o.FOLLOWING_ERROR_WINDOW,
        o.QUICK_STOP_DECELERATION,
        o.QUICK_STOP_OPTION_CODE,
        o.MAX_DECELERATION,
        o.PROFILE_ACCELERATION,
        o.PROFILE_DECELERATION,
    }
)


@dataclass(frozen=True)
class DriveDynamics:
    """What the motor and its position loop can do (counts units).

    Attributes:
        bandwidth_hz: position loop bandwidth (P gain = 2 pi f, 1/s).
        max_velocity: counts/s.
        max_acceleration: counts/s^2.
    """

    bandwidth_hz: float
    max_velocity: float
    max_acceleration: float


class Cia402Drive(SimNode):
    """Common part of the simulated CiA 402 drives: state machine and objects."""

    write_hooks: ClassVar[frozenset[int] | None] = frozenset(
        {_CONTROLWORD, _MODES_OF_OPERATION} | _PARAMETERS
    )
    supported_modes: ClassVar[int] = 0
    """0x6502 bits of the modes the simulated drive implements."""

    def __init__(self, name: str, node_id: int, eds: Eds, send: Send) -> None:
        super().__init__(name, node_id, eds, send)
        self.sm = DriveStateMachine()
        self.mode = 0
        self.position = 0.0
        """counts."""
        self.velocity = 0.0
        """counts/s."""
        self.halt = False
        self.qs_decel = 1.0
        """Quick stop ramp (counts/s^2), never 0: see :meth:`stop_deceleration`."""
        self.slow_down_decel = 1.0
        """Slow down ramp of quick stop codes 1 and 5 (counts/s^2), never 0."""
        self.profile_accel = 1.0
        self.profile_decel = 1.0
        self.live[(o.STATUSWORD, 0)] = self.statusword
        self.live[(o.MODES_OF_OPERATION_DISPLAY, 0)] = lambda: self.mode
        self.live[(o.POSITION_ACTUAL_VALUE, 0)] = lambda: round(self.position)
        self.live[(o.VELOCITY_ACTUAL_VALUE, 0)] = lambda: round(self.velocity)
        # The EDS's supported drive modes; without a default there, the modes this
        # simulation really has.
        modes = self.eds.default_int(o.SUPPORTED_DRIVE_MODES, fallback=self.supported_modes)
        self.live[(o.SUPPORTED_DRIVE_MODES, 0)] = lambda: modes
        self.refresh_parameters()

    def statusword(self) -> int:
        # DriveStateMachine.statusword() inlined (sampled for every TPDO).
        return BASE_STATUSWORD_BY_NAME[self.sm.state._name_] | self.status_extra()

    def status_extra(self) -> int:
        """Bits beside the state's (AxisDrive computes its whole statusword itself)."""
        return 0

    def on_write(self, index: int, sub: int, value: Value) -> None:
        if index == _CONTROLWORD:
            sm = self.sm
            before = sm.state
            cw = int(value)
            sm.controlword(cw)
            self.halt = bool(cw & _HALT)
            if sm.state is not before:
                if before is DriveState.FAULT:
                    # CiA 301: the error is gone, say so (error code 0x0000, register 0).
                    self.emcy(o.EMCY_ERROR_RESET, 0)
                self.on_state_change(before, sm.state)
        elif index == _MODES_OF_OPERATION:
            self.mode = int(value)
        elif index in _PARAMETERS:
            self.refresh_parameters()

    def check_write(self, index: int, sub: int, value: int) -> int:
        """Refuse a quick stop option code this drive does not implement (CiA 402: a
        value the device does not support is refused with 0x06090030)."""
        if index == o.QUICK_STOP_OPTION_CODE and value not in QUICK_STOP_OPTIONS:
            return o.SdoAbort.VALUE_RANGE
        return 0

    def refresh_parameters(self) -> None:
        """Re-read the parameters the motion uses every step from the dictionary."""
        code = self.get_int(o.QUICK_STOP_OPTION_CODE)
        self.sm.set_quick_stop_option(
            code if code in QUICK_STOP_OPTIONS else QUICK_STOP_QUICK_STOP_RAMP
        )
        self.qs_decel = self.stop_deceleration(o.QUICK_STOP_DECELERATION)
        self.slow_down_decel = self.stop_deceleration(o.PROFILE_DECELERATION)
        self.profile_accel = float(max(1, self.get_int(o.PROFILE_ACCELERATION)))
        self.profile_decel = float(max(1, self.get_int(o.PROFILE_DECELERATION)))

    def stop_deceleration(self, index: int) -> float:
        """The deceleration of a stop ramp (counts/s^2) set by ``index`` (0x6085 or
        0x6084). A ramp left at 0 (or absent from the EDS) would never stop the axis:
        the max deceleration 0x60C6 is used then, and without it
        :meth:`default_deceleration`, so every stop reaches standstill in bounded time."""
        for key in (index, o.MAX_DECELERATION):
            value = self.get_int(key)
            if value > 0:
                return float(value)
        return self.default_deceleration()

    def default_deceleration(self) -> float:
        """The stop ramp when no object sets one (counts/s^2)."""
        return DEFAULT_STOP_DECELERATION

    def on_state_change(self, before: DriveState, after: DriveState) -> None:
        """Hook for the motion part."""

    def on_heartbeat_lost(self, node_id: int, t_ns: int) -> None:
        """Drive watchdog: the master is gone -> fault reaction (quick stop ramp), FAULT."""
        self.trip(o.EMCY_HEARTBEAT_ERROR, persistent=False, send_emcy=False)

    def trip(self, code: int, persistent: bool = False, send_emcy: bool = True) -> None:
        """Drive fault (fault injection or watchdog): fault reaction, then FAULT."""
        if self.sm.fault(code, persistent) and send_emcy:
            self.emcy(code, o.ERROR_REGISTER_GENERIC | o.ERROR_REGISTER_CURRENT)

    def clear_fault_cause(self) -> None:
        self.sm.fault_cause_active = False

    def on_reset(self) -> None:
        self.sm = DriveStateMachine()
        self.mode = 0
        self.refresh_parameters()

    def _stop_ramp(self, decel: float, dt: float) -> bool:
        """Decelerate at ``decel`` counts/s^2; True once stopped."""
        dv = decel * dt
        if abs(self.velocity) <= dv:
            self.position += self.velocity * dt / 2.0
            self.velocity = 0.0
            return True
        step = math.copysign(dv, self.velocity)
        self.position += (self.velocity - step / 2.0) * dt
        self.velocity -= step
        return False

    def _reactions(self, dt: float) -> bool:
        """Quick stop / fault reaction ramps; True if one is running."""
        s = self.sm.state
        if s is DriveState.QUICK_STOP_ACTIVE:
            slow = self.sm.quick_stop_option in QUICK_STOP_ON_SLOW_DOWN_RAMP
            if self._stop_ramp(self.slow_down_decel if slow else self.qs_decel, dt):
                self.sm.quick_stop_done()
            return True
        if s is DriveState.FAULT_REACTION_ACTIVE:
            if self._stop_ramp(self.qs_decel, dt):
                self.sm.fault_reaction_done()
            return True
        if s is not DriveState.OPERATION_ENABLED:
            self.velocity = 0.0
            return True
        return False


class AxisDrive(Cia402Drive):
    """CiA 402 drive in cyclic synchronous position (mode 8).

    At each SYNC the received target 0x607A (clamped to the software limits 0x607D)
    becomes the end of a linear interpolation over the interpolation period 0x60C2;
    the position loop follows it with velocity feed-forward from the setpoint
    difference, a P gain set by the bandwidth and the velocity and acceleration limits
    of :class:`DriveDynamics`, so the following error is real.
    """

    supported_modes: ClassVar[int] = 1 << o.SUPPORTED_MODE_BIT[o.OperationMode(_CSP)]

    def __init__(
        self,
        name: str,
        node_id: int,
        eds: Eds,
        send: Send,
        dynamics: DriveDynamics,
        initial_counts: float = 0.0,
    ) -> None:
        super().__init__(name, node_id, eds, send)
        self.dyn = dynamics
        self.position = float(initial_counts)
        self.ref_start = self.position
        self.ref_end = self.position
        self.ref_t0_ns = 0
        self.v_ff = 0.0
        self.reference = self.position
        self.extrapolating = False
        """The reference runs on past its last SYNC (late or missing SYNCs)."""
        self.limited = False
        self.live[(o.POSITION_DEMAND_VALUE, 0)] = lambda: round(self.reference)
        self.live[(o.FOLLOWING_ERROR_ACTUAL_VALUE, 0)] = lambda: round(
            self.reference - self.position
        )
        self.interpolation_s = DEFAULT_INTERPOLATION_S
        self.limit_lo = -(1 << 31)
        self.limit_hi = (1 << 31) - 1
        self.fe_window = float(FOLLOWING_ERROR_DEFAULT_COUNTS)
        self.fe_timeout_ns = FOLLOWING_ERROR_DEFAULT_TIMEOUT_MS * NS_PER_MS
        self.fe_since_ns = -1
        """Since when the error is outside the window (-1: inside)."""
        self.t_ns = 0
        self.refresh_parameters()

    def statusword(self) -> int:
        # The state's bits and this drive's extra bits in one call (sampled for every TPDO).
        state = self.sm.state
        sw = BASE_STATUSWORD_BY_NAME[state._name_]
        error = abs(self.reference - self.position)
        if state is _ENABLED and self.mode == _CSP:
            sw |= _SW_FOLLOWS
            # CiA 402: outside the window 0x6065 for longer than the time-out 0x6066.
            since = self.fe_since_ns
            if since >= 0 and self.t_ns - since >= self.fe_timeout_ns:
                sw |= _SW_FOLLOWING_ERROR
        if self.limited:
            sw |= _SW_LIMIT
        if abs(self.velocity) < 1.0 and error < 1.0:
            sw |= _SW_TARGET_REACHED
        return sw

    def default_deceleration(self) -> float:
        """The motor's own limit: what it can brake with at most."""
        dyn = getattr(self, "dyn", None)
        return dyn.max_acceleration if dyn is not None else DEFAULT_STOP_DECELERATION

    def refresh_parameters(self) -> None:
        super().refresh_parameters()
        if not hasattr(self, "limit_lo"):
            return
        m = self.get_int(o.INTERPOLATION_TIME_PERIOD, o.INTERPOLATION_PERIOD_MANTISSA)
        e = self.get_int(o.INTERPOLATION_TIME_PERIOD, o.INTERPOLATION_PERIOD_EXPONENT)
        if e >= INT8_SIGN:
            e -= INT8_RANGE
        period = m * EXPONENT_BASE**e
        self.interpolation_s = period if period > 0 else DEFAULT_INTERPOLATION_S
        lo = self.get_int(o.SOFTWARE_POSITION_LIMIT, o.SOFTWARE_LIMIT_MIN)
        hi = self.get_int(o.SOFTWARE_POSITION_LIMIT, o.SOFTWARE_LIMIT_MAX)
        if lo >= hi:
            lo, hi = -(1 << 31), (1 << 31) - 1
        self.limit_lo, self.limit_hi = lo, hi
        self.fe_window = float(
            self.get_int(o.FOLLOWING_ERROR_WINDOW) or FOLLOWING_ERROR_DEFAULT_COUNTS
        )
        self.fe_timeout_ns = self.get_int(o.FOLLOWING_ERROR_TIMEOUT) * NS_PER_MS

    def on_state_change(self, before: DriveState, after: DriveState) -> None:
        if after is DriveState.OPERATION_ENABLED:
            self._hold()

    def _hold(self) -> None:
        self.ref_start = self.ref_end = self.reference = self.position
        self.v_ff = 0.0
        self.extrapolating = False
        self.fe_since_ns = -1

    def on_sync(self, t_ns: int) -> None:
        if self.sm.state is not _ENABLED or self.mode != _CSP:
            return
        if self.halt:
            self._hold()
            return
        if _TARGET_POSITION_KEY in self.live:
            target = self.get_int(o.TARGET_POSITION)
        else:  # get_int without the live lookup (the target is a plain value)
            v = self.values.get(_TARGET_POSITION_KEY, 0)
            target = int(v) if isinstance(v, _NUMBER) else 0
        clamped = target  # min(max(target, lo), hi)
        if self.limit_lo > clamped:
            clamped = self.limit_lo
        if self.limit_hi < clamped:
            clamped = self.limit_hi
        self.limited = clamped != target
        if self.extrapolating:
            # The SYNC came late: the new step starts where the reference went on to.
            self.extrapolating = False
            self.ref_start = self.reference
        else:
            self.ref_start = self.ref_end
        self.ref_end = float(clamped)
        self.ref_t0_ns = t_ns
        self.v_ff = (self.ref_end - self.ref_start) / self.interpolation_s

    def advance(self, t_ns: int, dt_s: float) -> None:
        if dt_s <= 0.0:
            return
        if self.sm.state is not _ENABLED and self._reactions(dt_s):
            self.reference = self.position
            return
        if self.halt or self.mode != _CSP:
            if self._stop_ramp(self.profile_decel, dt_s):
                self._hold()
            self.reference = self.position
            return
        period = self.interpolation_s
        elapsed = (t_ns - self.ref_t0_ns) / NS_PER_S
        frac = elapsed / period
        position = self.position
        if (
            frac <= 1.0
            and self.velocity == 0.0
            and self.v_ff == 0.0
            and self.ref_start == position
            and self.ref_end == position
        ):
            # At rest on a still reference (an axis parked, SYNCs on time): what the
            # loop below gives, without computing it.
            self.reference = position
            self.velocity = 0.0
            self.t_ns = t_ns
            self.fe_since_ns = -1
            return
        if frac > 1.0 and frac <= 1.0 + EXTRAPOLATED_SYNCS:
            # SYNC late or missing: go on along the last step.
            r_end = self.ref_start + (self.ref_end - self.ref_start) * frac
            v_ff = self.v_ff
            self.extrapolating = True
        elif frac > 1.0:
            r_end = self.ref_start + (self.ref_end - self.ref_start) * (1.0 + EXTRAPOLATED_SYNCS)
            v_ff = 0.0 if elapsed - dt_s >= period * (1.0 + EXTRAPOLATED_SYNCS) else self.v_ff
        elif frac == 1.0:
            r_end = self.ref_end
            v_ff = self.v_ff
        else:
            r_end = self.ref_start + (self.ref_end - self.ref_start) * frac
            v_ff = self.v_ff
        self.reference = r_end
        dyn = self.dyn
        # The clamps below are min(max(x, lo), hi) written out (same results, NaN too).
        gain = TWO_PI * dyn.bandwidth_hz * dt_s
        if not gain < 1.0:
            gain = 1.0
        velocity = self.velocity
        error = r_end - position - v_ff * dt_s
        v_fb = gain * error / dt_s
        # Never faster than the axis can still brake within the remaining error.
        v_brake = math.sqrt(BRAKE_FACTOR * dyn.max_acceleration * abs(error))
        if -v_brake > v_fb:
            v_fb = -v_brake
        if v_brake < v_fb:
            v_fb = v_brake
        v_cmd = v_ff + v_fb
        vmax = dyn.max_velocity
        if -vmax > v_cmd:
            v_cmd = -vmax
        if vmax < v_cmd:
            v_cmd = vmax
        dv_max = dyn.max_acceleration * dt_s
        v_new = v_cmd
        lo = velocity - dv_max
        if lo > v_new:
            v_new = lo
        hi = velocity + dv_max
        if hi < v_new:
            v_new = hi
        self.position = position + 0.5 * (velocity + v_new) * dt_s
        self.velocity = v_new
        self.t_ns = t_ns
        if abs(r_end - self.position) > self.fe_window:
            if self.fe_since_ns < 0:
                self.fe_since_ns = t_ns
        else:
            self.fe_since_ns = -1


class BeltDrive(Cia402Drive):
    """CiA 402 drive in profile velocity mode (3): ramps to target velocity 0x60FF."""

    supported_modes: ClassVar[int] = 1 << o.SUPPORTED_MODE_BIT[o.OperationMode(_PV)]

    def status_extra(self) -> int:
        target = (
            self.get_int(o.TARGET_VELOCITY) if self.sm.state is DriveState.OPERATION_ENABLED else 0
        )
        return _SW_TARGET_REACHED if abs(self.velocity - target) < 1.0 else 0

    def advance(self, t_ns: int, dt_s: float) -> None:
        if dt_s <= 0.0 or (self.sm.state is not _ENABLED and self._reactions(dt_s)):
            return
        target = 0.0
        if self.mode == _PV and not self.halt:
            if _TARGET_VELOCITY_KEY in self.live:
                target = float(self.get_int(o.TARGET_VELOCITY))
            else:  # get_int without the live lookup (the target is a plain value)
                v = self.values.get(_TARGET_VELOCITY_KEY, 0)
                target = float(int(v) if isinstance(v, _NUMBER) else 0)
        velocity = self.velocity
        accelerating = abs(target) > abs(velocity)
        dv = (self.profile_accel if accelerating else self.profile_decel) * dt_s
        # min(max(target, lo), hi) written out (same results).
        v_new = target
        lo = velocity - dv
        if lo > v_new:
            v_new = lo
        hi = velocity + dv
        if hi < v_new:
            v_new = hi
        self.position += 0.5 * (velocity + v_new) * dt_s
        self.velocity = v_new


class Encoder(SimNode):
    """CiA 406 encoder on the belt: 32-bit position 0x6004 that wraps.

    Args:
        count_fn: the true count (unwrapped, int) from the plant.
    """

    def __init__(
        self, name: str, node_id: int, eds: Eds, send: Send, count_fn: Callable[[], int]
    ) -> None:
        super().__init__(name, node_id, eds, send)
        self.count_fn = count_fn
        self.frozen_at: int | None = None
        self.offset = 0
        self.live[(o.ENCODER_POSITION_VALUE, 0)] = self.raw_count

    def raw_count(self) -> int:
        """The 32-bit count as sent (frozen / jumped by fault injection)."""
        if self.frozen_at is not None:
            return self.frozen_at
        return (self.count_fn() + self.offset) % o.ENCODER_COUNT_MODULUS


class IoModule(SimNode):
    """CiA 401 module: 8 inputs 0x6000:1 from the plant, 16 outputs 0x6200:1-2 to it.

    On loss of the master's heartbeat the outputs go to 0 (jet, spindle, lights off).

    Args:
        inputs_fn: the input byte now.
        outputs_fn: called with the new outputs (bits 0-15) whenever they change.
    """

    write_hooks: ClassVar[frozenset[int] | None] = frozenset({o.DIGITAL_OUTPUTS_8})

    def __init__(
        self,
        name: str,
        node_id: int,
        eds: Eds,
        send: Send,
        inputs_fn: Callable[[], int],
        outputs_fn: Callable[[int], None],
    ) -> None:
        super().__init__(name, node_id, eds, send)
        self.inputs_fn = inputs_fn
        self.outputs_fn = outputs_fn
        self.outputs = 0
        self.live[(o.DIGITAL_INPUTS_8, o.IO_FIRST_BLOCK)] = inputs_fn

    def on_write(self, index: int, sub: int, value: Value) -> None:
        if index == o.DIGITAL_OUTPUTS_8 and sub == o.IO_FIRST_BLOCK:
            self._set_outputs(self.outputs & 0xFF00 | int(value) & 0xFF)
        elif index == o.DIGITAL_OUTPUTS_8 and sub == o.IO_SECOND_BLOCK:
            self._set_outputs(self.outputs & 0xFF | (int(value) & 0xFF) << 8)

    def _set_outputs(self, value: int) -> None:
        if value != self.outputs:
            self.outputs = value
            self.outputs_fn(value)

    def on_heartbeat_lost(self, node_id: int, t_ns: int) -> None:
        self._set_outputs(0)

    def on_reset(self) -> None:
        self._set_outputs(0)
