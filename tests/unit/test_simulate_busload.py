"""The lockstep report's bus load: the vectorised tally equals the line-by-line one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.simulate import _bus_bits_lines, _bus_bits_regular


def _trace(rng: np.random.Generator, lines: int) -> str:
    out = []
    t = 0.1
    for _ in range(lines):
        if rng.random() < 0.3:
            t += float(rng.choice([0.0005, 0.002, 0.000001]))
        ident = f"{int(rng.integers(0, 0x7FF)):03X}"
        if rng.random() < 0.05:
            ident = f"{int(rng.integers(0, 1 << 29)):08X}"
        dlc = int(rng.integers(0, 9))
        data = "R" if rng.random() < 0.05 else bytes(rng.integers(0, 256, dlc)).hex().upper()
        out.append(f"({t:.6f}) can0 {ident}#{data} {'RT'[int(rng.integers(0, 2))]}\n")
    return "".join(out)


@pytest.mark.parametrize("t_start", [0.0, 0.1, 0.1005, 0.35, 1e9])
def test_regular_trace_tally_matches_line_by_line(tmp_path: Path, t_start: float) -> None:
    path = tmp_path / "trace.log"
    path.write_text(_trace(np.random.default_rng(1), 3000), encoding="ascii")
    fast = _bus_bits_regular(path.read_bytes(), t_start)
    assert fast is not None
    assert fast == _bus_bits_lines(path, t_start)


@pytest.mark.parametrize(
    "text",
    [
        "(0.100000) can0 701#00 R\n(0.200000) can0 080#\n",  # a line without direction
        "(0.100000) can0 701#00 R\n\n",  # an empty line
        "(0.100000) can0 701#00 R",  # no final newline
        "(0.100000) can0 701#00 R\r\n",  # CRLF
        "(0.1e0) can0 701#00 R\n",  # not plain digits
        "0.100000 can0 701#00 R\n",  # no parentheses
        "(0.100000) can0 70100 R\n(0.200000) can0 7#01#0 R\n",  # '#' misplaced
    ],
)
def test_irregular_traces_are_left_to_the_line_reader(text: str) -> None:
    assert _bus_bits_regular(text.encode("ascii"), 0.0) is None
