"""controller bench plan: the command runs, prints JSON and checks what it claims."""

from __future__ import annotations

import argparse
import json

import pytest

from harness.bench import plan as bench


def test_bench_plan_small_run_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    args = parser.parse_args(["--scenes", "1", "--goals", "2", "--seed", "3", "--json"])
    code = bench.run(args)
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1)  # 1 only if the machine was too slow: timing is not tested
    assert out["bench"] == "plan"
    assert out["settings"]["grid_cells"] == [150, 75, 38]
    complete = out["all"]["complete"]
    assert complete["success_rate_on_solvable"] == 1.0
    assert complete["invalid_paths"] == 0 and complete["path_on_unsolvable"] == 0
    assert complete["length_ratio_to_optimal"]["max"] == pytest.approx(1.0, abs=1e-9)
    assert out["targets"]["complete_success_on_solvable"]["met"]
    assert out["clearance_to_tubers_mm"]["inside_a_tuber"] == 0
    assert out["all"]["greedy"]["invalid_paths"] == 0
    assert "cpu" in out["machine"]


def test_bench_plan_rejects_bad_arguments() -> None:
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    assert bench.run(parser.parse_args(["--scenes", "0"])) == 2
