"""The lockstep report's bus load: the trace recorder's tally equals the file's."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest

from drivers.bus import TraceRecorder
from drivers.busload import frame_bits_worst
from drivers.units import NS_PER_S


def trace_bits_worst(
    path: str | Path, t_start_s: float = 0.0
) -> tuple[int, float | None, float | None]:
    """Reference: the worst-case bits of the frames of a canutils ``.log`` trace at or after
    ``t_start_s`` (s, the file's time base), and the time of the first and the last of
    them; error frames count as extended frames without data, remote frames as frames
    without data."""
    bits = 0
    t_first = t_last = None
    with open(path, encoding="ascii") as f:
        for line in f:
            ts_text, _, rest = line.partition(" ")
            t = float(ts_text.strip("()"))
            if t < t_start_s:
                continue
            ident, _, data = rest.split(" ")[1].partition("#")
            if data == "R":
                data = ""
            bits += frame_bits_worst(len(data) // 2, extended=len(ident) > 3)
            t_first = t if t_first is None else t_first
            t_last = t
    return bits, t_first, t_last


def _record(rec: TraceRecorder, rng: np.random.Generator, calls: int, t_ns: int) -> int:
    """Random traffic through every recording path, times from ``t_ns`` in 0-2 ms
    steps; returns the last time."""
    for _ in range(calls):
        if rng.random() < 0.3:
            t_ns += int(rng.choice([500_000, 2_000_000, 1_000]))
        kind = rng.random()
        dlc = int(rng.integers(0, 9))
        data = bytes(rng.integers(0, 256, dlc).astype(np.uint8))
        ident = int(rng.integers(0, 0x7FF))
        if kind < 0.15:
            extended = bool(rng.random() < 0.5)
            msg = can.Message(
                arbitration_id=int(rng.integers(0, 1 << 29 if extended else 0x7FF)),
                is_extended_id=extended,
                is_remote_frame=bool(rng.random() < 0.3),
                is_error_frame=bool(rng.random() < 0.2),
                data=data,
            )
            rec.record(msg, t_ns, rx=bool(rng.random() < 0.5))
        elif kind < 0.4:
            rec.record_data(ident, data, t_ns, rx=bool(rng.random() < 0.5))
        elif kind < 0.7:
            sent = [(int(rng.integers(0, 0x7FF)), data) for _ in range(int(rng.integers(0, 5)))]
            rec.record_sent(sent, t_ns)
        else:
            frames = []
            for _ in range(int(rng.integers(0, 5))):
                full = None
                if rng.random() < 0.1:
                    full = can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=data)
                frames.append((t_ns, ident, data, "sim", full))
            rec.record_frames(frames, t_ns, rx=True)
    return t_ns


@pytest.mark.parametrize(
    ("before", "gap_ns", "late_ns"),
    [(0, 0, 0), (400, 1_000, 0), (400, 2_000_000, 0), (400, 1_000, 500_000), (400, 1_000, 10**15)],
)
def test_recorder_tally_matches_the_written_trace(
    tmp_path: Path, before: int, gap_ns: int, late_ns: int
) -> None:
    """Frames recorded before ``tally_from`` or earlier than its time stay out of the
    tally, as they do when the file is read from that time on."""
    path = tmp_path / "trace.log"
    rec = TraceRecorder(path)
    rng = np.random.default_rng(1)
    last_ns = _record(rec, rng, before, 100_000_000)
    t_start_ns = last_ns + gap_ns + late_ns
    rec.tally_from(t_start_ns)
    _record(rec, rng, 3000, last_ns + gap_ns)
    rec.close()
    tally = rec.tally()
    assert (tally.bits, tally.t_first_s, tally.t_last_s) == trace_bits_worst(
        path, t_start_ns / NS_PER_S
    )
    if late_ns < 10**15:
        assert tally.bits > 0
    else:
        assert tally.bits == 0 and tally.t_first_s is None


def test_load_is_bits_over_the_span_at_the_bit_rate(tmp_path: Path) -> None:
    rec = TraceRecorder(tmp_path / "trace.log")
    rec.tally_from(0)
    rec.record_data(0x181, bytes(8), 1_000_000, rx=True)
    assert rec.tally().load_pct(1_000_000) is None  # one instant: no span
    rec.record_sent([(0x201, bytes(8)), (0x080, b"")], 2_000_000)
    rec.close()
    bits = 2 * frame_bits_worst(8) + frame_bits_worst(0)
    assert bits == 2 * 135 + 55
    assert rec.tally().load_pct(1_000_000) == pytest.approx(100.0 * bits / (0.001 * 1_000_000))


def test_long_payloads_are_tallied_by_their_length(tmp_path: Path) -> None:
    """CAN FD payloads (up to 64 bytes) land in their own tally slot, as in the file."""
    path = tmp_path / "trace.log"
    rec = TraceRecorder(path)
    rec.tally_from(0)
    rec.record_data(0x181, bytes(64), 1_000_000, rx=True)
    rec.record_sent([(0x201, bytes(12))], 2_000_000)
    msg = can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, is_fd=True, data=bytes(48))
    rec.record(msg, 3_000_000, rx=True)
    rec.close()
    tally = rec.tally()
    assert tally.bits == frame_bits_worst(64) + frame_bits_worst(12) + frame_bits_worst(48, True)
    assert (tally.bits, tally.t_first_s, tally.t_last_s) == trace_bits_worst(path)
