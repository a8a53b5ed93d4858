"""The metrics endpoint, scraped over loopback."""

from __future__ import annotations

import urllib.request
from collections.abc import Mapping
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from controller.ops.metrics import MetricsServer, SnapshotCollector, start_metrics
from controller.ops.snapshot import SnapshotBox

SNAPSHOT: dict[str, Any] = {
    "state": "running",
    "uptime_s": 12.5,
    "cycle": {
        "count": 6250,
        "period_us": 2000,
        "lost": 2,
        "overruns": 5,
        "exec_mean_us": 310.0,
        "exec_max_us": 1200.0,
        "lateness_mean_us": 20.0,
        "lateness_max_us": 180.0,
        "healthy": True,
    },
    "objects": {"triggered": 10, "done": 7, "uninspected": 1, "interrupted": 0, "in_flight": 2},
    "defects": {"seen": 9, "treated": 6, "missed": 1, "ignored": 2},
    "faults": {"active": ["axis_x: following error"], "total": 3},
    "queues": {"records": 4, "vision": 1, "commands": 0},
    "records": {"written": 40, "dropped": 0, "alarm": False},
    "bundles": True,
    "belt": {"v_mm_s": 299.5, "s_mm": 1000.0, "set_mm_s": 300.0},
    "oee": {"availability": 0.8, "performance": 0.875, "quality": None, "oee": None},
}


def scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as resp:
        assert resp.status == 200
        text = resp.read().decode()
    out: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_endpoint_serves_the_snapshot() -> None:
    box = SnapshotBox()
    box.publish(SNAPSHOT)
    with MetricsServer(0, box.latest) as server:
        assert server.host == "127.0.0.1"
        m = scrape(server.port)
        assert m[("cell_up", ())] == 1.0
        assert m[("cell_state", (("state", "running"),))] == 1.0
        assert m[("cell_cycles_total", ())] == 6250
        assert m[("cell_cycles_lost_total", ())] == 2
        assert m[("cell_cycle_overruns_total", ())] == 5
        assert m[("cell_cycle_period_seconds", ())] == 0.002
        assert m[("cell_cycle_exec_seconds", (("stat", "max"),))] == 0.0012
        assert m[("cell_cycle_lateness_seconds", (("stat", "mean"),))] == 0.00002
        assert m[("cell_scheduler_healthy", ())] == 1.0
        assert m[("cell_objects_total", (("status", "done"),))] == 7
        assert ("cell_objects_total", (("status", "in_flight"),)) not in m
        assert m[("cell_objects_in_flight", ())] == 2
        assert m[("cell_defects_total", (("outcome", "missed"),))] == 1
        assert m[("cell_faults_total", ())] == 3
        assert m[("cell_faults_active", ())] == 1
        assert m[("cell_queue_depth", (("queue", "vision"),))] == 1
        assert m[("cell_records_written_total", ())] == 40
        assert m[("cell_records_alarm", ())] == 0.0
        assert m[("cell_bundles_enabled", ())] == 1.0
        assert m[("cell_oee_ratio", (("term", "availability"),))] == 0.8
        assert m[("cell_oee_ratio", (("term", "performance"),))] == 0.875
        assert ("cell_oee_ratio", (("term", "quality"),)) not in m  # no object yet
        assert m[("cell_belt_speed_mm_per_second", (("kind", "setpoint"),))] == 300.0
        assert m[("cell_belt_speed_mm_per_second", (("kind", "measured"),))] == 299.5
        # A new snapshot shows at the next scrape.
        box.publish({**SNAPSHOT, "state": "fault", "records": {"alarm": True}})
        m = scrape(server.port)
        assert m[("cell_state", (("state", "fault"),))] == 1.0
        assert ("cell_state", (("state", "running"),)) not in m
        assert m[("cell_records_alarm", ())] == 1.0


def test_bad_or_missing_values_are_left_out() -> None:
    def source() -> Mapping[str, Any]:
        return {"state": 3, "cycle": "broken", "objects": {"done": "many", "triggered": 1}}

    names = {m.name for m in SnapshotCollector(source).collect()}
    assert names == {"cell_up", "cell_objects"}


def test_failing_source_still_scrapes() -> None:
    def source() -> Mapping[str, Any]:
        raise RuntimeError("no snapshot")

    with MetricsServer(0, source) as server:
        assert scrape(server.port) == {("cell_up", ()): 1.0}


def test_disabled_when_port_is_zero() -> None:
    assert start_metrics(0, dict) is None
