"""Units shared by every layer: nanoseconds and the counts <-> millimetre conversion.

Times on the bus, in the scheduler and in the plant are integer nanoseconds. Positions
on the bus are counts of the device (an axis drive, the belt drive, the belt encoder);
the controller and the plant work in millimetres. One conversion each way, so that a
count read on the bus and a count written to it are the same number of millimetres
everywhere: ``mm = counts / counts_per_mm`` and ``counts = round(mm * counts_per_mm)``.
"""

from __future__ import annotations

from typing import Final

NS_PER_S: Final = 1_000_000_000
NS_PER_MS: Final = 1_000_000
NS_PER_US: Final = 1_000


def counts_to_mm(counts: float, counts_per_mm: float) -> float:
    """Millimetres of ``counts`` device counts (a position, a step or a rate)."""
    return counts / counts_per_mm


def mm_to_counts(mm: float, counts_per_mm: float) -> int:
    """The nearest whole number of device counts to ``mm`` millimetres."""
    return round(mm * counts_per_mm)
