"""``controller bench ipc`` runs and reports every figure (tiny batches)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness import cli
from harness.bench.ipc import run_bench

RECIPE = Path(__file__).resolve().parents[2] / "config" / "recipes" / "potato.yaml"


def test_bench_ipc_figures() -> None:
    result = run_bench(16, 2, RECIPE)
    for group in ("ring", "ring_crc"):
        figures = result[group]
        assert isinstance(figures, dict)
        assert set(figures) == {"write_ns", "read_ns", "write_full_ring_ns"}
        assert all(v > 0 for v in figures.values())
    baseline = result["baseline"]
    assert isinstance(baseline, dict) and baseline["mp_queue_get_ns"] > 0
    bulk = result["bulk"]
    assert isinstance(bulk, dict) and bulk["recipe_decode_us"] > 0


def test_bench_ipc_command_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "ipc", "--batch", "8", "--repeats", "1", "--recipe", str(RECIPE), "--json"]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["small_record_bytes"] == 32
    assert cli.main(["bench", "ipc", "--batch", "6"]) == 2
