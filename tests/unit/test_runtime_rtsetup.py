"""Best-effort real-time set-up: every step is reported, the process is restored."""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys

import pytest

from controller.runtime import _libc, rtsetup

STEP_NAMES = {"sched_fifo", "cpu_affinity", "timer_slack", "mlockall", "gc", "switch_interval"}


def test_probe_reports_every_step_and_leaves_the_process_alone() -> None:
    gc_before = gc.isenabled()
    report = rtsetup.probe(fifo_priority=10, cpus=(), mlockall=True)
    assert {s.name for s in report.steps} == STEP_NAMES
    for step in report.steps:
        assert step.detail  # applied or not, there is always a reason
    assert report.probe
    assert gc.isenabled() == gc_before
    facts = report.system
    assert "kernel" in facts and "rt_throttling" in facts
    json.dumps(report.to_dict())
    assert "sched_fifo" in report.format_text()


def test_missing_cpu_is_reported_not_raised() -> None:
    step = rtsetup.set_affinity((10_000,))
    assert step.requested and not step.applied
    assert "not in the allowed set" in step.detail


def test_unrequested_steps_are_skipped() -> None:
    assert not rtsetup.set_fifo(None).requested
    assert not rtsetup.set_affinity(()).requested
    assert not rtsetup.set_timer_slack(None).requested


def test_process_rt_restores_gc_and_switch_interval() -> None:
    gc_before = gc.isenabled()
    switch_before = sys.getswitchinterval()
    proc = rtsetup.ProcessRt()
    steps = proc.apply(mlockall=False, gc_policy="freeze_disable", switch_interval_us=50)
    try:
        assert {s.name for s in steps} == {"mlockall", "gc", "switch_interval"}
        assert not gc.isenabled()
        assert sys.getswitchinterval() == pytest.approx(50e-6)
        assert rtsetup.collect_garbage(0) >= 0
    finally:
        proc.restore()
    assert gc.isenabled() == gc_before
    assert sys.getswitchinterval() == switch_before
    assert gc.get_freeze_count() == 0
    proc.restore()  # idempotent


def test_rt_report_command_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    rtsetup.configure(parser)
    args = parser.parse_args(["--json", "--fifo-priority", "10", "--no-mlockall"])
    assert rtsetup.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert {s["name"] for s in out["steps"]} == STEP_NAMES
    assert out["probe"] is True


def test_cpu_list_argument_is_checked() -> None:
    parser = argparse.ArgumentParser()
    rtsetup.configure(parser)
    assert parser.parse_args(["--cpus", "0,1"]).cpus == (0, 1)
    with pytest.raises(SystemExit):
        parser.parse_args(["--cpus", "a,b"])


_KEEP_HEAP_PROBE = """
import resource, sys
import numpy as np
from controller.runtime._libc import keep_heap
if sys.argv[1] == "1" and not keep_heap():
    print("unsupported")
    raise SystemExit
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for mb in [1, 3, 2, 6, 4, 12, 8, 24, 16] * 3:  # MiB: a mix, as an object's images are
    a = np.ones(mb * 1024 * 1024 // 8)
    del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


@pytest.mark.skipif(_libc.libc() is None, reason="no C library to call")
def test_keep_heap_spares_the_page_faults_of_fresh_large_blocks() -> None:
    """A fresh process allocating and freeing a mix of large arrays: with the heap
    kept, each block's pages are faulted in once, not again with every new mmap."""
    import subprocess

    def faults(keep: bool) -> str:
        out = subprocess.run(
            [sys.executable, "-c", _KEEP_HEAP_PROBE, "1" if keep else "0"],
            capture_output=True,
            text=True,
            check=True,
            timeout=120,
            env={**os.environ, "CELL_NATIVE": "0"},
        )
        return out.stdout.strip().splitlines()[-1]

    kept = faults(True)
    if kept == "unsupported":
        pytest.skip("this C library has no mallopt (not glibc)")
    assert int(kept) < 0.8 * int(faults(False)), kept
