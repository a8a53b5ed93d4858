"""The cell's published status: one immutable dict, replaced each housekeeping cycle.

The cell builds a fresh mapping in its housekeeping task and calls
:meth:`SnapshotBox.publish`; the control server (``status``) and the metrics
endpoint read :meth:`SnapshotBox.latest` from their own threads. Publishing is one
reference assignment, so neither side waits for the other and nothing outside the
cell touches the cell's live state.

The keys the ops code understands (every one optional; more may be added)::

    state: str                      # cell state machine state ("running", "fault", ...)
    recipe: str                     # name of the recipe new objects run under
    current_object: int | None      # the object the tool works on
    faults: {"active": [str, ...], "total": int}
    cycle: {"count": int, "period_us": int, "lost": int, "overruns": int,
            "exec_mean_us": float, "exec_max_us": float,
            "lateness_mean_us": float, "lateness_max_us": float, "healthy": bool}
    objects: {"triggered": int, "done": int, "uninspected": int, "interrupted": int,
              "in_flight": int}
    defects: {"seen": int, "treated": int, "missed": int, "ignored": int}
    queues: {NAME: int, ...}        # current depth of each queue ("records", "vision", ...)
    records: {"written": int, "dropped": int, "alarm": bool}
    bundles: bool                   # capture bundles are being saved
    uptime_s: float
"""

from __future__ import annotations

import time
import types
from collections.abc import Mapping
from typing import Any


class SnapshotBox:
    """Holds the latest published snapshot; safe to read from any thread."""

    def __init__(self) -> None:
        self._snapshot: Mapping[str, Any] = types.MappingProxyType({})
        self._published_at_s = 0.0

    def publish(self, snapshot: Mapping[str, Any], now_s: float | None = None) -> None:
        """Replace the snapshot (the cell must not modify ``snapshot`` afterwards).

        ``now_s`` is a ``time.monotonic()`` reading (taken here when ``None``).
        """
        self._snapshot = types.MappingProxyType(dict(snapshot))
        self._published_at_s = time.monotonic() if now_s is None else now_s

    def latest(self) -> Mapping[str, Any]:
        """The last published snapshot (empty before the first publish)."""
        return self._snapshot

    def age_s(self, now_s: float | None = None) -> float | None:
        """Seconds since the last publish (``None`` before the first)."""
        if self._published_at_s == 0.0:
            return None
        now = time.monotonic() if now_s is None else now_s
        return max(0.0, now - self._published_at_s)
