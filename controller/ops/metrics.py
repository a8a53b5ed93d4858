"""Optional Prometheus text endpoint on 127.0.0.1, fed from the cell's snapshot.

Nothing in the cyclic task touches a prometheus object: at each scrape the
collector reads the latest snapshot (see :mod:`controller.ops.snapshot` for its
keys) and turns it into metric families. A missing key or a value of the wrong
type leaves that metric out; a scrape never fails because of the snapshot.

Exposed (all prefixed ``cell_``; times in seconds)::

    cell_up                                   gauge   1 while the endpoint serves
    cell_state{state}                         gauge   1 for the current state
    cell_uptime_seconds                       gauge
    cell_cycles_total                         counter cyclic task cycles run
    cell_cycles_lost_total                    counter cycles skipped (deadline missed)
    cell_cycle_overruns_total                 counter cycles that ran past their period
    cell_cycle_period_seconds                 gauge
    cell_cycle_exec_seconds{stat=mean|max}    gauge   execution time of a cycle
    cell_cycle_lateness_seconds{stat=mean|max} gauge  wake-up lateness
    cell_scheduler_healthy                    gauge   1 healthy, 0 not
    cell_objects_total{status}                counter triggered, done, uninspected, interrupted
    cell_objects_in_flight                    gauge
    cell_defects_total{outcome}               counter seen, treated, missed, ignored
    cell_faults_total                         counter
    cell_faults_active                        gauge
    cell_queue_depth{queue}                   gauge
    cell_records_written_total                counter
    cell_records_dropped_total                counter
    cell_records_alarm                        gauge   1 while records cannot be written
    cell_bundles_enabled                      gauge
    cell_alarms_active                        gauge   alarms active now
    cell_alarms_unacknowledged                gauge   alarms waiting for an acknowledgement
    cell_alarms_raised_total                  counter
    cell_alarm{id,code,severity,state}        gauge   1 per alarm not normal
    cell_oee_ratio{term}                      gauge   availability, performance, quality,
                                                      oee over ops.oee_period_s
    cell_belt_speed_mm_per_second{kind}       gauge   setpoint, measured
    cell_mqtt_connected                       gauge   1 while connected to the plant broker
    cell_mqtt_queued                          gauge   messages waiting for the broker's PUBACK
    cell_mqtt_oldest_queued_seconds           gauge   age of the oldest of them
    cell_mqtt_published_total                 counter messages the broker acknowledged
    cell_mqtt_dropped_total                   counter messages the full queue refused
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

log = logging.getLogger(__name__)

SnapshotSource = Callable[[], Mapping[str, Any]]

LOCALHOST = "127.0.0.1"


def _num(value: Any) -> float | None:
    if isinstance(value, bool):
        return 1.0 if value else 0.0
    if isinstance(value, (int, float)) and math.isfinite(float(value)):
        return float(value)
    return None


def _get(snapshot: Mapping[str, Any], *path: str) -> Any:
    node: Any = snapshot
    for key in path:
        if not isinstance(node, Mapping):
            return None
        node = node.get(key)
    return node


class SnapshotCollector(Collector):
    """Builds the ``cell_*`` metric families from ``source()`` at each scrape."""

    def __init__(self, source: SnapshotSource) -> None:
        self.source = source

    def collect(self) -> Iterator[Metric]:
        try:
            snap = self.source()
        except Exception:
            log.exception("metrics: snapshot source failed")
            snap = {}
        if not isinstance(snap, Mapping):
            snap = {}
        yield GaugeMetricFamily("cell_up", "1 while the metrics endpoint serves", value=1.0)
        state = snap.get("state")
        if isinstance(state, str):
            g = GaugeMetricFamily("cell_state", "current cell state", labels=["state"])
            g.add_metric([state], 1.0)
            yield g
        yield from self._gauge("cell_uptime_seconds", "seconds since start", snap, "uptime_s")
        yield from self._counter("cell_cycles", "cyclic task cycles run", snap, "cycle", "count")
        yield from self._counter("cell_cycles_lost", "cycles skipped", snap, "cycle", "lost")
        yield from self._counter(
            "cell_cycle_overruns", "cycles that ran past their period", snap, "cycle", "overruns"
        )
        period = _num(_get(snap, "cycle", "period_us"))
        if period is not None:
            yield GaugeMetricFamily(
                "cell_cycle_period_seconds", "cyclic task period", value=period / 1e6
            )
        for name, doc, key in (
            ("cell_cycle_exec_seconds", "execution time of a cycle", "exec"),
            ("cell_cycle_lateness_seconds", "wake-up lateness of a cycle", "lateness"),
        ):
            fam = GaugeMetricFamily(name, doc, labels=["stat"])
            added = False
            for stat in ("mean", "max"):
                v = _num(_get(snap, "cycle", f"{key}_{stat}_us"))
                if v is not None:
                    fam.add_metric([stat], v / 1e6)
                    added = True
            if added:
                yield fam
        yield from self._gauge(
            "cell_scheduler_healthy", "1 when the scheduler is healthy", snap, "cycle", "healthy"
        )
        yield from self._labelled(
            CounterMetricFamily("cell_objects", "objects by status", labels=["status"]),
            _get(snap, "objects"),
            exclude=("in_flight",),
        )
        yield from self._gauge(
            "cell_objects_in_flight", "objects in the cell now", snap, "objects", "in_flight"
        )
        yield from self._labelled(
            CounterMetricFamily("cell_defects", "defects by outcome", labels=["outcome"]),
            _get(snap, "defects"),
        )
        yield from self._counter("cell_faults", "faults raised", snap, "faults", "total")
        active = _get(snap, "faults", "active")
        if isinstance(active, (list, tuple)):
            yield GaugeMetricFamily(
                "cell_faults_active", "faults active now", value=float(len(active))
            )
        yield from self._labelled(
            GaugeMetricFamily("cell_queue_depth", "items waiting per queue", labels=["queue"]),
            _get(snap, "queues"),
        )
        yield from self._counter(
            "cell_records_written", "production records committed", snap, "records", "written"
        )
        yield from self._counter(
            "cell_records_dropped", "production records dropped", snap, "records", "dropped"
        )
        yield from self._gauge(
            "cell_records_alarm", "1 while records cannot be written", snap, "records", "alarm"
        )
        yield from self._gauge(
            "cell_bundles_enabled", "1 while capture bundles are saved", snap, "bundles"
        )
        yield from self._gauge("cell_alarms_active", "alarms active now", snap, "alarms", "active")
        yield from self._gauge(
            "cell_alarms_unacknowledged",
            "alarms waiting for an acknowledgement",
            snap,
            "alarms",
            "unacknowledged",
        )
        yield from self._counter(
            "cell_alarms_raised", "alarms raised", snap, "alarms", "raised_total"
        )
        yield from self._labelled(
            GaugeMetricFamily(
                "cell_oee_ratio",
                "OEE terms (0-1) over the last ops.oee_period_s (absent: nothing to divide by)",
                labels=["term"],
            ),
            {k: _get(snap, "oee", k) for k in ("availability", "performance", "quality", "oee")},
        )
        yield from self._labelled(
            GaugeMetricFamily(
                "cell_belt_speed_mm_per_second",
                "belt speed setpoint, target (the adaptive belt speed's) and measured",
                labels=["kind"],
            ),
            {
                "setpoint": _get(snap, "belt", "set_mm_s"),
                "target": _get(snap, "belt", "target_mm_s"),
                "measured": _get(snap, "belt", "v_mm_s"),
            },
        )
        yield from self._gauge(
            "cell_mqtt_connected", "1 while connected to the plant broker", snap, "mqtt",
            "connected",
        )  # fmt: skip
        yield from self._gauge(
            "cell_mqtt_queued", "messages waiting for the broker's PUBACK", snap, "mqtt", "queued"
        )
        yield from self._gauge(
            "cell_mqtt_oldest_queued_seconds",
            "age of the oldest message waiting for the broker",
            snap,
            "mqtt",
            "oldest_queued_s",
        )
        yield from self._counter(
            "cell_mqtt_published", "messages the broker acknowledged", snap, "mqtt", "published"
        )
        yield from self._counter(
            "cell_mqtt_dropped", "messages the full MQTT queue refused", snap, "mqtt", "dropped"
        )
        shown = _get(snap, "alarms", "shown")
        if isinstance(shown, (list, tuple)):
            fam = GaugeMetricFamily(
                "cell_alarm",
                "1 for each alarm not normal (active or unacknowledged)",
                labels=["id", "code", "severity", "state"],
            )
            for a in shown:
                if isinstance(a, Mapping):
                    labels = [str(a.get(k, "")) for k in ("id", "code", "severity", "state")]
                    fam.add_metric(labels, 1.0)
            yield fam

    @staticmethod
    def _gauge(name: str, doc: str, snap: Mapping[str, Any], *path: str) -> Iterator[Metric]:
        v = _num(_get(snap, *path))
        if v is not None:
            yield GaugeMetricFamily(name, doc, value=v)

    @staticmethod
    def _counter(name: str, doc: str, snap: Mapping[str, Any], *path: str) -> Iterator[Metric]:
        v = _num(_get(snap, *path))
        if v is not None:
            yield CounterMetricFamily(name, doc, value=v)

    @staticmethod
    def _labelled(
        fam: GaugeMetricFamily | CounterMetricFamily, values: Any, exclude: tuple[str, ...] = ()
    ) -> Iterator[Metric]:
        if not isinstance(values, Mapping):
            return
        added = False
        for k, v in values.items():
            n = _num(v)
            if n is not None and str(k) not in exclude:
                fam.add_metric([str(k)], n)
                added = True
        if added:
            yield fam


class MetricsServer:
    """The HTTP endpoint (its own :class:`CollectorRegistry` and daemon thread).

    Args:
        port: TCP port on ``host``; 0 picks a free one (see :attr:`port`).
        source: returns the latest snapshot (e.g. ``SnapshotBox.latest``).
        host: address to bind; 127.0.0.1 by default (loopback only).
    """

    def __init__(self, port: int, source: SnapshotSource, host: str = LOCALHOST) -> None:
        self.host = host
        self._port = port
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(SnapshotCollector(source))
        self._server: Any = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        if self._server is not None:
            return int(self._server.server_port)
        return self._port

    def start(self) -> None:
        """Bind and serve; raises ``OSError`` when the port is taken."""
        if self._server is None:
            self._server, self._thread = start_http_server(
                self._port, addr=self.host, registry=self.registry
            )
            log.info("metrics on http://%s:%d/metrics", self.host, self.port)

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> MetricsServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_metrics(port: int, source: SnapshotSource) -> MetricsServer | None:
    """Start the endpoint when ``port`` > 0 (cell ``ops.metrics_port``), else ``None``."""
    if port <= 0:
        return None
    server = MetricsServer(port, source)
    server.start()
    return server
