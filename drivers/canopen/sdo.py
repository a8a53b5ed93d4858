"""SDO frames (CiA 301): expedited download, expedited and segmented upload.

Pure encoders/decoders shared by the master's blocking start-up client
(:class:`drivers.canopen.master.CellMaster`) and the simulated servers of sim_hw.
Only 8-byte classical frames; block transfer is not used.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Final

from mypy_extensions import mypyc_attr

from drivers.canopen.objects import (
    SDO_ABORT,
    SDO_ABORT_TEXT,
    SDO_CCS_SHIFT,
    SDO_DOWNLOAD_SEGMENT_RESPONSE,
    SDO_EXPEDITED,
    SDO_EXPEDITED_MAX,
    SDO_INITIATE_DOWNLOAD_RESPONSE,
    SDO_INITIATE_UPLOAD_RESPONSE,
    SDO_SEGMENT_DATA,
    SDO_SEGMENT_LAST,
    SDO_SEGMENT_TOGGLE,
    SDO_SEGMENT_UNUSED_MASK,
    SDO_SEGMENT_UNUSED_SHIFT,
    SDO_SIZE_INDICATED,
    SDO_UNUSED_MASK,
    SDO_UNUSED_SHIFT,
    SDO_UPLOAD_SEGMENT_RESPONSE,
    SdoAbort,
    SdoCommand,
)

_HEADER: Final = struct.Struct("<BHB")
_FRAME: Final = struct.Struct("<BHB4s")
_ABORT: Final = struct.Struct("<BHBI")
_CCS_MASK: Final = 0xE0
SDO_FRAME_LENGTH: Final = 8


@mypyc_attr(native_class=False)  # compiled: an exception stays a Python class
class SdoError(RuntimeError):
    """An SDO transfer failed (abort or timeout); names node, object and cause."""

    def __init__(self, node_id: int, index: int, sub: int, code: int, text: str) -> None:
        self.node_id = node_id
        self.index = index
        self.sub = sub
        self.code = code
        super().__init__(f"node {node_id} object 0x{index:04X}:{sub}: SDO {text}")


def abort_text(code: int) -> str:
    """Readable text of an SDO abort code."""
    try:
        return f"abort 0x{code:08X} ({SDO_ABORT_TEXT[SdoAbort(code)]})"
    except (ValueError, KeyError):
        return f"abort 0x{code:08X}"


def upload_request(index: int, sub: int) -> bytes:
    """Client: initiate upload (read) of ``index:sub``."""
    return _FRAME.pack(SdoCommand.INITIATE_UPLOAD << SDO_CCS_SHIFT, index, sub, b"\0" * 4)


def download_request(index: int, sub: int, data: bytes) -> bytes:
    """Client: expedited download (write) of up to 4 bytes to ``index:sub``."""
    n = len(data)
    if not 0 < n <= SDO_EXPEDITED_MAX:
        raise ValueError(f"0x{index:04X}:{sub}: expedited download needs 1-4 bytes, got {n}")
    cmd = (
        (SdoCommand.INITIATE_DOWNLOAD << SDO_CCS_SHIFT)
        | ((SDO_EXPEDITED_MAX - n) << SDO_UNUSED_SHIFT)
        | SDO_EXPEDITED
        | SDO_SIZE_INDICATED
    )
    return _FRAME.pack(cmd, index, sub, data.ljust(SDO_EXPEDITED_MAX, b"\0"))


def segment_upload_request(toggle: int) -> bytes:
    """Client: request the next upload segment."""
    return bytes([(SdoCommand.UPLOAD_SEGMENT << SDO_CCS_SHIFT) | toggle]) + b"\0" * 7


def abort_frame(index: int, sub: int, code: int) -> bytes:
    """Either side: abort the transfer of ``index:sub`` with ``code``."""
    return _ABORT.pack(SDO_ABORT, index, sub, code)


@dataclass(frozen=True)
class SdoRequest:
    """A decoded client request as a server sees it."""

    command: SdoCommand
    index: int
    sub: int
    data: bytes
    """Expedited download data (exact size), else empty."""
    toggle: int


def parse_request(frame: bytes | bytearray) -> SdoRequest | None:
    """Decode a client request; None if it is not one the server understands."""
    if len(frame) < SDO_FRAME_LENGTH:
        return None
    b0 = frame[0]
    try:
        ccs = SdoCommand(b0 >> SDO_CCS_SHIFT)
    except ValueError:
        return None
    if ccs is SdoCommand.UPLOAD_SEGMENT:
        return SdoRequest(ccs, 0, 0, b"", b0 & SDO_SEGMENT_TOGGLE)
    _, index, sub = _HEADER.unpack_from(frame, 0)
    data = b""
    if ccs is SdoCommand.INITIATE_DOWNLOAD:
        if b0 & SDO_EXPEDITED:
            n = SDO_EXPEDITED_MAX
            if b0 & SDO_SIZE_INDICATED:
                n = SDO_EXPEDITED_MAX - ((b0 >> SDO_UNUSED_SHIFT) & SDO_UNUSED_MASK)
            data = bytes(frame[4 : 4 + n])
        else:
            return SdoRequest(SdoCommand.ABORT, index, sub, b"", 0)
    return SdoRequest(ccs, index, sub, data, 0)


def upload_response(index: int, sub: int, data: bytes) -> tuple[bytes, bytes]:
    """Server: the initiate-upload response and the rest to send segmented.

    Returns (first frame, remaining data); the remaining data is empty for an
    expedited response (up to 4 bytes).
    """
    n = len(data)
    if n <= SDO_EXPEDITED_MAX:
        cmd = (
            SDO_INITIATE_UPLOAD_RESPONSE
            | ((SDO_EXPEDITED_MAX - n) << SDO_UNUSED_SHIFT)
            | SDO_EXPEDITED
            | SDO_SIZE_INDICATED
        )
        return _FRAME.pack(cmd, index, sub, data.ljust(SDO_EXPEDITED_MAX, b"\0")), b""
    return _FRAME.pack(
        SDO_INITIATE_UPLOAD_RESPONSE | SDO_SIZE_INDICATED, index, sub, struct.pack("<I", n)
    ), data


def upload_segment(data: bytes, toggle: int) -> tuple[bytes, bytes]:
    """Server: one upload segment of ``data`` (returns frame, rest)."""
    chunk, rest = data[:SDO_SEGMENT_DATA], data[SDO_SEGMENT_DATA:]
    unused = SDO_SEGMENT_DATA - len(chunk)
    cmd = SDO_UPLOAD_SEGMENT_RESPONSE | toggle | (unused << SDO_SEGMENT_UNUSED_SHIFT)
    if not rest:
        cmd |= SDO_SEGMENT_LAST
    return bytes([cmd]) + chunk.ljust(SDO_SEGMENT_DATA, b"\0"), rest


def download_response(index: int, sub: int) -> bytes:
    """Server: confirm an expedited download."""
    return _FRAME.pack(SDO_INITIATE_DOWNLOAD_RESPONSE, index, sub, b"\0" * 4)


@dataclass(frozen=True)
class SdoResponse:
    """A decoded server response as the client sees it."""

    kind: str
    """'upload' (expedited data), 'upload_segmented' (size in ``size``), 'segment',
    'download', 'abort'."""
    index: int
    sub: int
    data: bytes
    size: int = 0
    last: bool = False
    abort_code: int = 0


def parse_response(frame: bytes | bytearray) -> SdoResponse | None:
    """Decode a server response; None if malformed."""
    if len(frame) < SDO_FRAME_LENGTH:
        return None
    b0 = frame[0]
    scs = b0 & _CCS_MASK
    if scs == SDO_UPLOAD_SEGMENT_RESPONSE:
        unused = (b0 >> SDO_SEGMENT_UNUSED_SHIFT) & SDO_SEGMENT_UNUSED_MASK
        return SdoResponse(
            "segment",
            0,
            0,
            bytes(frame[1 : 1 + SDO_SEGMENT_DATA - unused]),
            last=bool(b0 & SDO_SEGMENT_LAST),
        )
    _, index, sub = _HEADER.unpack_from(frame, 0)
    if scs == SDO_ABORT:
        (code,) = struct.unpack_from("<I", frame, 4)
        return SdoResponse("abort", index, sub, b"", abort_code=code)
    if scs == SDO_INITIATE_DOWNLOAD_RESPONSE:
        return SdoResponse("download", index, sub, b"")
    if scs == SDO_INITIATE_UPLOAD_RESPONSE:
        if b0 & SDO_EXPEDITED:
            n = SDO_EXPEDITED_MAX
            if b0 & SDO_SIZE_INDICATED:
                n = SDO_EXPEDITED_MAX - ((b0 >> SDO_UNUSED_SHIFT) & SDO_UNUSED_MASK)
            return SdoResponse("upload", index, sub, bytes(frame[4 : 4 + n]))
        (size,) = struct.unpack_from("<I", frame, 4)
        return SdoResponse("upload_segmented", index, sub, b"", size=size)
    if scs == SDO_DOWNLOAD_SEGMENT_RESPONSE:
        return SdoResponse("download_segment", index, sub, b"")
    return None
