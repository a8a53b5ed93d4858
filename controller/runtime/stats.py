"""Per-task cycle statistics, collected without allocating in the cycle.

Each :class:`TaskStats` holds two :class:`Histogram` objects (wake-up lateness
and execution time). A histogram is a preallocated ``array('Q')`` of fixed-width
bins (1 us by default) up to a range (20 ms by default) plus one overflow bin,
with a running count, sum, min and max kept exactly in nanoseconds. Recording a
sample is a few integer operations on preallocated storage: no list grows, no
container object is created. Percentiles are computed only by
:meth:`Histogram.snapshot`, outside the cycle.

Snapshot keys (all times in microseconds, floats; ``None`` before any sample):

``TaskStats.snapshot()``
    ``cycles``: cycles run; ``overruns``: cycles that missed at least one slot;
    ``lost_cycles``: slots skipped in total; ``overrun_streak``: overruns in a
    row right now; ``longest_overrun_streak``; ``exceptions``: cycles whose body
    raised; ``watchdog_faults``: watchdog trips; ``lateness_us`` and
    ``exec_us``: histogram snapshots (below).

``Histogram.snapshot()``
    ``count``, ``min``, ``mean``, ``max``, ``p50``, ``p99``, ``p99_9``,
    ``overflow`` (samples beyond ``range_us``), ``bin_us``, ``range_us``.
    ``min``, ``mean`` and ``max`` are exact. A percentile is the upper edge of
    the bin holding that rank, clipped to ``[min, max]``: exact to one bin,
    rounded up. A rank that falls in the overflow bin reports ``max``.

Reading a snapshot while another thread records is safe (the interpreter lock
makes each update atomic) but fields may be one sample apart.
"""

from __future__ import annotations

import math
from array import array

import numpy as np

from drivers.units import NS_PER_US

DEFAULT_BIN_US = 1
DEFAULT_RANGE_US = 20_000
PERCENTILES: tuple[tuple[str, float], ...] = (("p50", 0.50), ("p99", 0.99), ("p99_9", 0.999))

_BIN_BYTES = 8  # one unsigned 64-bit counter per bin
_NO_MIN = 1 << 63
_NO_MAX = -(1 << 63)


class Histogram:
    """Fixed-bin histogram of nanosecond samples with exact min, mean and max."""

    __slots__ = ("_bins", "_last", "bin_ns", "count", "max_ns", "min_ns", "range_us", "sum_ns")

    def __init__(self, range_us: int = DEFAULT_RANGE_US, bin_us: int = DEFAULT_BIN_US) -> None:
        """Preallocate ``range_us / bin_us`` bins plus one overflow bin.

        Args:
            range_us: upper end of the binned range, microseconds (> 0).
            bin_us: bin width, microseconds (> 0, divides ``range_us``).

        Raises:
            ValueError: a size is not positive or the width does not divide the range.
        """
        if bin_us <= 0 or range_us <= 0 or range_us % bin_us:
            raise ValueError(
                f"range_us = {range_us}, bin_us = {bin_us}: both must be > 0 and "
                "bin_us must divide range_us"
            )
        self.bin_ns = bin_us * NS_PER_US
        self.range_us = range_us
        n_bins = range_us // bin_us
        self._last = n_bins  # index of the overflow bin
        self._bins = array("Q", bytes(_BIN_BYTES * (n_bins + 1)))
        self.count = 0
        self.sum_ns = 0
        self.min_ns = _NO_MIN
        self.max_ns = _NO_MAX

    def add(self, value_ns: int) -> None:
        """Record one sample (ns). Negative values count in the first bin."""
        idx = value_ns // self.bin_ns
        if idx < 0:
            idx = 0
        elif idx > self._last:
            idx = self._last
        self._bins[idx] += 1
        self.count += 1
        self.sum_ns += value_ns
        if value_ns < self.min_ns:
            self.min_ns = value_ns
        if value_ns > self.max_ns:
            self.max_ns = value_ns

    def merge(self, other: Histogram) -> None:
        """Add ``other``'s samples to this histogram (same bins required).

        Raises:
            ValueError: the two histograms have different bins.
        """
        if other.bin_ns != self.bin_ns or other._last != self._last:
            raise ValueError("cannot merge histograms with different bins")
        mine = np.frombuffer(self._bins, dtype=np.uint64)
        mine += np.frombuffer(other._bins, dtype=np.uint64)
        self.count += other.count
        self.sum_ns += other.sum_ns
        self.min_ns = min(self.min_ns, other.min_ns)
        self.max_ns = max(self.max_ns, other.max_ns)

    def count_at_least_us(self, threshold_us: int) -> int:
        """Samples of ``threshold_us`` (us, a whole number of bins) or more."""
        idx = min(max(threshold_us * NS_PER_US // self.bin_ns, 0), self._last)
        return int(np.array(self._bins, dtype=np.uint64)[idx:].sum())

    def percentile_us(self, quantile: float) -> float | None:
        """The ``quantile`` (0..1) in microseconds, or ``None`` without samples."""
        return self._percentiles_us((quantile,))[0]

    def _percentiles_us(self, quantiles: tuple[float, ...]) -> list[float | None]:
        count = self.count
        if count == 0:
            return [None for _ in quantiles]
        counts = np.array(self._bins, dtype=np.uint64)
        cum = np.cumsum(counts)
        total = int(cum[-1])
        lo_us = self.min_ns / NS_PER_US
        hi_us = self.max_ns / NS_PER_US
        bin_us = self.bin_ns / NS_PER_US
        out: list[float | None] = []
        for q in quantiles:
            rank = max(1, math.ceil(q * total))
            idx = int(np.searchsorted(cum, rank, side="left"))
            if idx >= self._last:
                out.append(hi_us)
                continue
            upper = (idx + 1) * bin_us
            out.append(min(max(upper, lo_us), hi_us))
        return out

    def snapshot(self) -> dict[str, float | int | None]:
        """JSON-ready summary in microseconds (keys in the module docstring)."""
        values = self._percentiles_us(tuple(q for _, q in PERCENTILES))
        empty = self.count == 0
        snap: dict[str, float | int | None] = {
            "count": self.count,
            "min": None if empty else self.min_ns / NS_PER_US,
            "mean": None if empty else self.sum_ns / self.count / NS_PER_US,
            "max": None if empty else self.max_ns / NS_PER_US,
        }
        for (key, _), value in zip(PERCENTILES, values, strict=True):
            snap[key] = value
        snap["overflow"] = int(self._bins[self._last])
        snap["bin_us"] = self.bin_ns / NS_PER_US
        snap["range_us"] = self.range_us
        return snap


class TaskStats:
    """Counters and histograms of one cyclic task (or of a benchmark loop)."""

    __slots__ = (
        "cycles",
        "exceptions",
        "exec",
        "lateness",
        "longest_overrun_streak",
        "lost_cycles",
        "overrun_streak",
        "overruns",
        "watchdog_faults",
    )

    def __init__(self, range_us: int = DEFAULT_RANGE_US, bin_us: int = DEFAULT_BIN_US) -> None:
        """Preallocate both histograms (see :class:`Histogram` for the arguments)."""
        self.lateness = Histogram(range_us, bin_us)
        self.exec = Histogram(range_us, bin_us)
        self.cycles = 0
        self.overruns = 0
        self.lost_cycles = 0
        self.overrun_streak = 0
        self.longest_overrun_streak = 0
        self.exceptions = 0
        self.watchdog_faults = 0

    def record(self, lateness_ns: int, exec_ns: int, lost_slots: int) -> int:
        """Record one cycle; return the overrun streak after it.

        Args:
            lateness_ns: start of the body minus its nominal release time, ns.
            exec_ns: duration of the body, ns.
            lost_slots: grid slots this cycle made the task skip (0 = on time).
        """
        self.lateness.add(lateness_ns)
        self.exec.add(exec_ns)
        self.cycles += 1
        if lost_slots > 0:
            self.overruns += 1
            self.lost_cycles += lost_slots
            streak = self.overrun_streak + 1
            self.overrun_streak = streak
            if streak > self.longest_overrun_streak:
                self.longest_overrun_streak = streak
            return streak
        self.overrun_streak = 0
        return 0

    def merge(self, other: TaskStats) -> None:
        """Add another run's counters and histograms (the streak is the longest of both)."""
        self.lateness.merge(other.lateness)
        self.exec.merge(other.exec)
        self.cycles += other.cycles
        self.overruns += other.overruns
        self.lost_cycles += other.lost_cycles
        self.longest_overrun_streak = max(self.longest_overrun_streak, other.longest_overrun_streak)
        self.overrun_streak = other.overrun_streak
        self.exceptions += other.exceptions
        self.watchdog_faults += other.watchdog_faults

    def snapshot(self) -> dict[str, object]:
        """JSON-ready counters and both histogram snapshots (keys in the module docstring)."""
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "lost_cycles": self.lost_cycles,
            "overrun_streak": self.overrun_streak,
            "longest_overrun_streak": self.longest_overrun_streak,
            "exceptions": self.exceptions,
            "watchdog_faults": self.watchdog_faults,
            "lateness_us": self.lateness.snapshot(),
            "exec_us": self.exec.snapshot(),
        }
