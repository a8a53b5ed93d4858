"""The simulated CSP drive across late and missing SYNCs.

Like drives with setpoint extrapolation, it goes on along the last setpoint step for
up to ``EXTRAPOLATED_SYNCS`` periods, picks the next setpoint up from there without a
step back, and beyond that holds still.
"""

from __future__ import annotations

from pathlib import Path

from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveState
from drivers.canopen.eds import Eds
from sim_hw.devices import EXTRAPOLATED_SYNCS, AxisDrive, DriveDynamics

ROOT = Path(__file__).resolve().parents[2]
PERIOD_NS = 2_000_000
TICK_NS = 500_000
SPEED = 500_000.0
"""counts/s (500 mm/s at 1000 counts/mm)."""


def _drive() -> AxisDrive:
    eds = Eds(ROOT / "config" / "eds" / "sim_axis.eds", 1)
    dyn = DriveDynamics(bandwidth_hz=40.0, max_velocity=1.5e6, max_acceleration=2e7)
    d = AxisDrive("axis_x", 1, eds, lambda *_: None, dyn)
    # The 2 ms interpolation period the master configures at start-up.
    d.set_value(o.INTERPOLATION_TIME_PERIOD, o.INTERPOLATION_PERIOD_MANTISSA, 2)
    d.set_value(o.INTERPOLATION_TIME_PERIOD, o.INTERPOLATION_PERIOD_EXPONENT, -3)
    d.refresh_parameters()
    assert d.interpolation_s == 0.002
    d.set_value(o.MODES_OF_OPERATION, 0, int(o.OperationMode.CYCLIC_SYNC_POSITION))
    for cw in (0x06, 0x07, 0x0F):
        d.set_value(o.CONTROLWORD, 0, cw)
    assert d.sm.state is DriveState.OPERATION_ENABLED
    return d


def _run(d: AxisDrive, t0: int, t1: int, syncs: bool) -> int:
    """Step the drive from ``t0`` to ``t1``; with ``syncs``, a ramp at SPEED."""
    t = t0
    while t < t1:
        t += TICK_NS
        d.advance(t, TICK_NS / 1e9)
        if syncs and t % PERIOD_NS == 0:
            d.set_value(o.TARGET_POSITION, 0, round(SPEED * (t + PERIOD_NS) / 1e9))
            d.on_sync(t)
    return t


def test_a_csp_drive_goes_on_through_missing_syncs_and_picks_up_without_a_step() -> None:
    d = _drive()
    t = _run(d, 0, 200 * PERIOD_NS, syncs=True)
    lag = SPEED * t / 1e9 - d.position
    assert abs(d.velocity - SPEED) < 0.01 * SPEED
    # Four SYNCs missing: the reference and the axis go on at the same speed.
    t = _run(d, t, t + 4 * PERIOD_NS, syncs=False)
    assert abs(d.velocity - SPEED) < 0.01 * SPEED
    assert abs((SPEED * t / 1e9 - d.position) - lag) < 50  # 0.05 mm
    # SYNCs come back with the ramp where it would be: no step, no following error.
    errors = []
    for _ in range(20):
        t = _run(d, t, t + PERIOD_NS, syncs=True)
        errors.append(abs(d.reference - d.position))
    assert max(errors) < 2 * abs(lag) + 50


def test_a_csp_drive_holds_after_too_many_missing_syncs() -> None:
    d = _drive()
    t = _run(d, 0, 200 * PERIOD_NS, syncs=True)
    t = _run(d, t, t + (EXTRAPOLATED_SYNCS + 40) * PERIOD_NS, syncs=False)
    p = d.position
    t = _run(d, t, t + 10 * PERIOD_NS, syncs=False)
    assert abs(d.velocity) < 1.0
    assert abs(d.position - p) < 1.0
    # It went on for about EXTRAPOLATED_SYNCS periods, then stopped.
    assert d.reference > SPEED * (200 + EXTRAPOLATED_SYNCS - 1) * PERIOD_NS / 1e9
