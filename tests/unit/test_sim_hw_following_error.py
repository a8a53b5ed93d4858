"""The simulated CSP drive's following-error bit follows CiA 402: the error must stay
outside the window (0x6065) for longer than the time-out (0x6066) before bit 13 is set."""

from __future__ import annotations

import dataclasses

from drivers.canopen import objects as o
from sim_hw.devices import AxisDrive
from tests.unit.test_sim_hw_sync_loss import PERIOD_NS, TICK_NS, _drive

FE_BIT = int(o.Statusword.FOLLOWING_ERROR)


def _period(d: AxisDrive, t: int, target: int) -> int:
    """One SYNC with ``target``, then the physics up to the next one."""
    d.set_value(o.TARGET_POSITION, 0, target)
    d.on_sync(t)
    for k in range(1, PERIOD_NS // TICK_NS + 1):
        d.advance(t + k * TICK_NS, TICK_NS / 1e9)
    return t + PERIOD_NS


def test_the_following_error_bit_waits_for_the_time_out_and_clears_when_back() -> None:
    d = _drive()
    assert d.fe_timeout_ns == 10_000_000  # the EDS default, 10 ms
    window = d.fe_window  # the EDS default, 2000 counts
    d.dyn = dataclasses.replace(d.dyn, max_velocity=1.0)  # jammed: cannot follow
    t = PERIOD_NS
    out_since = bit_at = -1
    while bit_at < 0 and t < 100 * PERIOD_NS:
        t = _period(d, t, round(5 * window))  # a step far outside the window
        if out_since < 0 and abs(d.reference - d.position) > window:
            out_since = t
        if d.statusword() & FE_BIT:
            bit_at = t
    assert out_since > 0 and bit_at > 0
    # Not before the time-out, and not more than a period after it.
    assert d.fe_timeout_ns - PERIOD_NS <= bit_at - out_since <= d.fe_timeout_ns + PERIOD_NS
    # Freed, it reaches the target: the bit clears.
    d.dyn = dataclasses.replace(d.dyn, max_velocity=1.5e6)
    for _ in range(100):
        t = _period(d, t, round(5 * window))
    assert abs(d.reference - d.position) < window
    assert not d.statusword() & FE_BIT
