"""The lockstep hub's and the trace's batch paths do what the per-frame paths do."""

from __future__ import annotations

from pathlib import Path

import can

from drivers.bus import TraceRecorder
from drivers.lockstep import Frame, LockstepHub

FRAMES = [(0x080, b""), (0x201, bytes.fromhex("0f00a0860100")), (0x20C, b"\x05"), (0x77F, b"\x05")]


def _deliveries(batch: bool) -> tuple[list[tuple[str, object]], list[Frame], list[Frame], int]:
    hub = LockstepHub()
    hub.time_ns = 123_456_789
    seen: list[tuple[str, object]] = []
    sender = hub.connect("master")
    a = hub.connect("plant")
    hub.connect("sniffer", on_frame=lambda m: seen.append(("sniffer", (m.arbitration_id, m.data))))
    b = hub.connect("other")
    if batch:
        sender.batch_sender()(list(FRAMES))
    else:
        send = sender.sender()
        for cob, data in FRAMES:
            send(cob, data)
    return seen, list(a.queue), list(b.queue), hub.frames


def test_batch_sender_delivers_like_the_frame_sender() -> None:
    assert _deliveries(batch=True) == _deliveries(batch=False)
    seen, queued, _, frames = _deliveries(batch=True)
    assert frames == len(FRAMES)
    assert [(f[1], f[2]) for f in queued] == FRAMES
    assert {f[0] for f in queued} == {123_456_789}
    assert [s[1] for s in seen] == FRAMES


def test_trace_batches_write_the_lines_of_single_records(tmp_path: Path) -> None:
    error = can.Message(is_error_frame=True, arbitration_id=0, data=b"")
    remote = can.Message(is_remote_frame=True, arbitration_id=0x123, is_extended_id=False)
    extended = can.Message(arbitration_id=0x18FF50E5, data=b"\x01\x02", is_extended_id=True)
    rx: list[Frame] = [
        (0, 0x181, b"\x27\x06\x10\x00\x00\x00", "plant", None),
        (0, 0, b"", "plant", error),
        (0, 0x123, b"", "plant", remote),
        (0, 0x18FF50E5, b"\x01\x02", "plant", extended),
        (0, 0x70A, b"\x05", "plant", None),
    ]
    with TraceRecorder(tmp_path / "single.log") as single:
        for t in (1_000_000, 3_000_000):
            for _, cob, data, _, full in rx:
                if full is None:
                    single.record_data(cob, data, t, rx=True)
                else:
                    single.record(full, t, rx=True)
            for cob, data in FRAMES:
                single.record_data(cob, data, t, rx=False)
    with TraceRecorder(tmp_path / "batch.log") as batch:
        for t in (1_000_000, 3_000_000):
            batch.record_frames(rx, t, rx=True)
            batch.record_sent(list(FRAMES), t)
    assert (tmp_path / "batch.log").read_bytes() == (tmp_path / "single.log").read_bytes()
    assert batch.frames == single.frames == 2 * (len(rx) + len(FRAMES))
    text = (tmp_path / "batch.log").read_text()
    assert "20000080#\n" in text and "123#R R\n" in text and "18FF50E5#0102 R\n" in text
