"""PDO packing, SDO frames, EMCY text, bus-load arithmetic and the trace format."""

from __future__ import annotations

import struct
from pathlib import Path

import can
import pytest

from drivers.bus import TraceRecorder
from drivers.busload import frame_bits_exact, frame_bits_nominal, frame_bits_worst
from drivers.canopen import objects as o
from drivers.canopen.eds import Eds
from drivers.canopen.emcy import decode_emcy, emcy_text, encode_emcy
from drivers.canopen.master import AXIS_RPDO, AXIS_TPDO, interpolation_period
from drivers.canopen.sdo import (
    download_request,
    parse_request,
    parse_response,
    upload_request,
    upload_response,
    upload_segment,
)

ROOT = Path(__file__).resolve().parents[2]


def test_frame_bits_match_domain() -> None:
    # DOMAIN.md: 8-byte frame 111 bits, 135 with worst-case stuffing; SYNC ~55.
    assert frame_bits_nominal(8) == 111
    assert frame_bits_worst(8) == 135
    assert frame_bits_worst(0) == 55
    exact = frame_bits_exact(0x181, bytes(8))
    assert frame_bits_nominal(8) <= exact <= frame_bits_worst(8)


def test_domain_cycle_estimate() -> None:
    # SYNC + 3 RPDO(6) + 3 TPDO(6) + encoder(4) + I/O(1+1): order of DOMAIN's ~915 bits.
    bits = (
        frame_bits_worst(0)
        + 6 * frame_bits_worst(6)
        + frame_bits_worst(4)
        + 2 * frame_bits_worst(1)
    )
    assert 850 <= bits <= 1000


def test_axis_pdo_packing_from_eds() -> None:
    eds = Eds(ROOT / "config/eds/sim_axis.eds", 1)
    codes = "<" + "".join(eds.info(i, s).struct_code or "" for i, s in AXIS_RPDO)  # type: ignore[union-attr]
    assert codes == "<Hi"
    packed = bytearray(6)
    struct.pack_into(codes, packed, 0, 0x000F, -123456)
    assert packed.hex() == "0f00c01dfeff"
    codes_t = "<" + "".join(eds.info(i, s).struct_code or "" for i, s in AXIS_TPDO)  # type: ignore[union-attr]
    assert struct.unpack(codes_t, bytes.fromhex("3702e8030000")) == (0x0237, 1000)


def test_mapping_entry_layout() -> None:
    entry = (o.TARGET_POSITION << 16) | (0 << 8) | 32
    assert entry == 0x607A0020


def test_interpolation_period() -> None:
    assert interpolation_period(2000) == (2, -3)
    assert interpolation_period(1000) == (1, -3)
    assert interpolation_period(250) == (25, -5)


def test_sdo_roundtrip() -> None:
    req = parse_request(download_request(0x1017, 0, struct.pack("<H", 50)))
    assert req is not None and req.index == 0x1017 and req.data == b"\x32\x00"
    req = parse_request(upload_request(0x1018, 1))
    assert req is not None and req.index == 0x1018 and req.sub == 1
    frame, rest = upload_response(0x1018, 1, struct.pack("<I", 0xCE1))
    resp = parse_response(frame)
    assert resp is not None and resp.kind == "upload" and resp.data == struct.pack("<I", 0xCE1)
    assert rest == b""
    frame, rest = upload_response(0x1008, 0, b"sim CSP axis drive")
    resp = parse_response(frame)
    assert resp is not None and resp.kind == "upload_segmented" and resp.size == 18
    data, toggle = b"", 0
    while rest:
        seg, rest = upload_segment(rest, toggle)
        parsed = parse_response(seg)
        assert parsed is not None
        data += parsed.data
        toggle ^= o.SDO_SEGMENT_TOGGLE
    assert data == b"sim CSP axis drive" and parsed.last


@pytest.mark.parametrize(
    ("code", "words"),
    [
        (0x2310, "over-current"),
        (0x8611, "following error"),
        (0x5530, "data storage"),
        (0x8130, "heartbeat"),
        (0x3210, "over-voltage"),
        (0x4310, "temperature"),
        (0xFF42, "device specific"),
    ],
)
def test_emcy_text(code: int, words: str) -> None:
    assert words in emcy_text(code)
    e = decode_emcy(3, encode_emcy(code, 0x81, b"\x01"))
    assert (e.node_id, e.code, e.register) == (3, code, 0x81)


def test_trace_is_read_by_can_logreader(tmp_path: Path) -> None:
    path = tmp_path / "t.log"
    with TraceRecorder(path) as rec:
        rec.record(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False), 0, rx=False)
        rec.record(
            can.Message(
                arbitration_id=0x181, data=b"\x37\x02\x00\x00\x00\x00", is_extended_id=False
            ),
            2_000_000,
            rx=True,
        )
        rec.record(can.Message(is_error_frame=True), 3_000_000, rx=True)
    msgs = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in msgs[:2]] == [0x80, 0x181]
    assert msgs[1].timestamp == pytest.approx(0.002) and msgs[1].is_rx
    assert not msgs[0].is_rx
    assert msgs[2].is_error_frame
