"""``controller bench cycle``: the body on the virtual bus, and the report's shape.

The benchmark's figures are not checked here (the machine is shared): only that
the three loops run, stop and report what the documentation promises.
"""

from __future__ import annotations

import argparse
import json

import pytest

from controller.runtime.scheduler import TaskContext
from harness.bench import cycle


def test_body_sends_sync_and_rpdos_and_reads_the_answers_back() -> None:
    body = cycle.CanScanBody("test-bench-body", frames=8, replies=4)
    try:
        ctx = TaskContext("scan", 0, 0.002)
        body(ctx)
        assert body.frames_received == 0  # nothing answered before the first SYNC
        body(ctx)
        assert body.frames_received == 4
        step = int(cycle.VELOCITY_COUNTS_S * 0.002)
        assert body.targets[:7] == [2 * step] * 7
        assert body.actual[1:] == [step] * 4  # the answers to the first cycle's targets
        assert body.controller_exec.count == 2
    finally:
        body.shutdown()


def test_body_needs_frames_and_replies() -> None:
    with pytest.raises(ValueError, match="frames = 1"):
        cycle.CanScanBody("test-bench-bad", frames=1)


def test_short_run_reports_three_loops_ratios_and_targets() -> None:
    settings = cycle.BenchSettings(
        period_us=2000,
        seconds=0.4,
        order="interleaved",
        slice_s=0.2,
        spin_us=150,
        fifo_priority=80,
        cpus=(),
        mlockall=False,
        housekeeping_us=20_000,
        frames=8,
        replies=4,
    )
    result = cycle.run_bench(settings)
    json.dumps(result)
    loops = result["loops"]
    assert isinstance(loops, dict)
    assert set(loops) == {"scheduler", "floor", "sleep"}
    for snap in loops.values():
        assert snap["cycles"] > 0
        for hist in ("lateness_us", "exec_us", "controller_exec_us"):
            assert snap[hist]["count"] > 0
            assert snap[hist]["p99_9"] is not None
    assert loops["scheduler"]["housekeeping"]["cycles"] > 0
    assert "drift_ms" in loops["sleep"]
    assert result["settings"]["slices"] == 2  # type: ignore[index]
    ratios = result["ratios_scheduler_over_floor"]
    assert isinstance(ratios, dict)
    assert "lateness_p99_9" in ratios
    targets = result["targets"]
    assert isinstance(targets, dict)
    assert set(targets) == {
        "lateness_p99_9_ratio",
        "exec_p99_fraction_of_period",
        "scheduler_lost_cycles",
    }
    assert "sched_fifo" in cycle.format_text(result)


def test_command_line_arguments() -> None:
    parser = argparse.ArgumentParser()
    cycle.configure(parser)
    args = parser.parse_args(["--period-us", "1000", "--seconds", "3", "--json", "--cpus", "none"])
    assert (args.period_us, args.seconds, args.json, args.cpus) == (1000, 3.0, True, ())
    assert parser.parse_args(["--cpus", "0,1"]).cpus == (0, 1)
    assert cycle.run(parser.parse_args(["--seconds", "0"])) == 2
