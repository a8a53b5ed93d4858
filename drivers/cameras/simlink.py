"""The sim camera link: how a simulated camera talks to its host over a Unix socket.

One Unix stream socket per camera (``DIR/cam0.sock`` ... ``DIR/cam3.sock`` for
sim_hw's rig, :func:`endpoint_path`); the camera (the server) accepts one host (the
client, :class:`drivers.cameras.simcam.SimCameraSource`) at a time. Every message is a
12-byte header and a payload, little-endian::

    offset size  field
    0      4     magic b"SCAM"
    4      1     version (1)
    5      1     type (MsgType)
    6      2     reserved (0)
    8      4     payload length in bytes (at most MAX_PAYLOAD)

Camera -> host:

* ``HELLO`` (JSON): ``{"camera": "cam0", "width": 752, "height": 582, "lines":
  ["Line0"], "pixel_formats": ["Mono8", ...], "exposure_us": [lo, hi], "gain_db": [lo,
  hi]}``, sent once on connect; or ``ERROR`` (JSON ``{"error": text}``) and close, e.g.
  when another host holds the camera.
* ``REPLY`` (JSON), one per request in request order: ``{"ok": true, "applied":
  {...}}`` (``CONFIGURE``: the settings as taken) or ``{"ok": false, "error": text}``.
* ``FRAME``: the fixed :data:`FRAME_HEADER` (80 bytes), then the pixels, row by row
  without padding::

      0   32s  camera id (UTF-8, NUL padded)
      32  u64  frame counter (+1 per exposure the camera started, from 1 after START)
      40  u64  camera timestamp (ns, the camera's clock: start of exposure)
      48  f64  exposure time (us)
      56  u32  width (px)
      60  u32  height (px)
      64  u32  pixel format (GenICam PFNC code, :data:`PFNC`)
      68  u32  pixel bytes that follow (width x height x bytes per pixel)
      72  u64  reserved (0)

* ``FAILED``: the 48-byte :data:`FAILED_HEADER` (camera id, frame counter,
  timestamp) and the reason in UTF-8: an exposure the camera started but cannot
  deliver.
* ``HEARTBEAT``: u64 camera time (ns), every :data:`HEARTBEAT_S` at least, so the
  host can tell a silent camera from a dead one.

Host -> camera: ``CONFIGURE`` (JSON: ``exposure_us``, ``gain_db``, ``trigger``
(``line`` / ``software`` / ``free_run``), ``line``, ``pixel_format`` (GenICam name)),
``START``, ``STOP``, ``TRIGGER`` (a software trigger); no payload for the last three.

The camera may drop a frame it cannot send in time (its host reads too slowly):
the counter then skips it, as a GigE Vision camera's block id does.

Only :mod:`drivers.cameras.interface` is imported; sim_hw's camera server and the
host's :class:`~drivers.cameras.simcam.SimCameraSource` both build on this module.
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from drivers.cameras.interface import PixelFormat

MAGIC: Final = b"SCAM"
VERSION: Final = 1
HEADER: Final = struct.Struct("<4sBBHI")
FRAME_HEADER: Final = struct.Struct("<32sQQdIIIIQ")
FAILED_HEADER: Final = struct.Struct("<32sQQ")
HEARTBEAT: Final = struct.Struct("<Q")
MAX_PAYLOAD: Final = 64 * 1024 * 1024
HEARTBEAT_S: Final = 0.2
"""The camera sends a heartbeat at least this often."""
ID_BYTES: Final = 32

PFNC: Final[dict[PixelFormat, int]] = {
    PixelFormat.MONO8: 0x01080001,
    PixelFormat.RGB8: 0x02180014,
    PixelFormat.BGR8: 0x02180015,
    PixelFormat.BAYER_GR8: 0x01080008,
    PixelFormat.BAYER_RG8: 0x01080009,
    PixelFormat.BAYER_GB8: 0x0108000A,
    PixelFormat.BAYER_BG8: 0x0108000B,
}
"""GenICam PFNC codes of the pixel formats."""
_FORMAT_OF_CODE: Final = {code: fmt for fmt, code in PFNC.items()}


class MsgType(enum.IntEnum):
    CONFIGURE = 0x01
    START = 0x02
    STOP = 0x03
    TRIGGER = 0x04
    HELLO = 0x10
    REPLY = 0x11
    ERROR = 0x12
    FRAME = 0x20
    FAILED = 0x21
    HEARTBEAT = 0x30


class LinkError(Exception):
    """A malformed message (bad magic, version, type or length)."""


def bytes_per_pixel(fmt: PixelFormat) -> int:
    return 3 if fmt in (PixelFormat.RGB8, PixelFormat.BGR8) else 1


def format_of_code(code: int) -> PixelFormat | None:
    """The pixel format of a PFNC code (``None``: not one of :data:`PFNC`)."""
    return _FORMAT_OF_CODE.get(code)


def endpoint_path(socket_dir: str | Path, camera: str) -> Path:
    """The socket of camera ``camera`` (e.g. ``cam0``) in ``socket_dir``."""
    return Path(socket_dir) / f"{camera}.sock"


def header(msg_type: MsgType, length: int) -> bytes:
    if not 0 <= length <= MAX_PAYLOAD:
        raise LinkError(f"payload of {length} bytes (at most {MAX_PAYLOAD})")
    return HEADER.pack(MAGIC, VERSION, int(msg_type), 0, length)


def message(msg_type: MsgType, payload: bytes = b"") -> bytes:
    """One whole message."""
    return header(msg_type, len(payload)) + payload


def json_message(msg_type: MsgType, doc: dict[str, Any]) -> bytes:
    return message(msg_type, json.dumps(doc, separators=(",", ":")).encode())


def parse_json(payload: bytes | memoryview) -> dict[str, Any]:
    try:
        doc = json.loads(bytes(payload).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LinkError(f"bad JSON payload: {exc}") from exc
    if not isinstance(doc, dict):
        raise LinkError("JSON payload is not an object")
    return doc


def _pack_id(camera_id: str) -> bytes:
    raw = camera_id.encode()
    if len(raw) > ID_BYTES:
        raise LinkError(f"camera id {camera_id!r} longer than {ID_BYTES} bytes")
    return raw


def _unpack_id(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode(errors="replace")


@dataclass(frozen=True)
class FrameHeader:
    """The fixed part of a ``FRAME`` message (see the module docstring)."""

    camera_id: str
    counter: int
    timestamp_ns: int
    exposure_us: float
    width: int
    height: int
    pixel_format: PixelFormat

    @property
    def pixel_bytes(self) -> int:
        return self.width * self.height * bytes_per_pixel(self.pixel_format)


def frame_message(head: FrameHeader, pixels: bytes | memoryview) -> tuple[bytes, memoryview]:
    """A ``FRAME`` message as (headers, pixels): send both, in that order (no copy of
    the pixels).

    Raises:
        LinkError: ``pixels`` does not hold ``width x height`` pixels of the format.
    """
    view = memoryview(pixels).cast("B")
    if view.nbytes != head.pixel_bytes:
        raise LinkError(
            f"{head.pixel_format.value} {head.width}x{head.height}: {view.nbytes} bytes,"
            f" need {head.pixel_bytes}"
        )
    fixed = FRAME_HEADER.pack(
        _pack_id(head.camera_id),
        head.counter,
        head.timestamp_ns,
        head.exposure_us,
        head.width,
        head.height,
        PFNC[head.pixel_format],
        view.nbytes,
        0,
    )
    return header(MsgType.FRAME, len(fixed) + view.nbytes) + fixed, view


def parse_frame(payload: memoryview) -> tuple[FrameHeader, memoryview]:
    """The header and pixels of a ``FRAME`` payload.

    Raises:
        LinkError: too short, unknown pixel format, or the pixel count disagrees.
    """
    if payload.nbytes < FRAME_HEADER.size:
        raise LinkError(f"FRAME of {payload.nbytes} bytes (header alone is {FRAME_HEADER.size})")
    cid, counter, ts, exp, w, h, code, nbytes, _ = FRAME_HEADER.unpack_from(payload)
    fmt = format_of_code(code)
    if fmt is None:
        raise LinkError(f"FRAME: unknown pixel format 0x{code:08x}")
    head = FrameHeader(_unpack_id(cid), counter, ts, exp, w, h, fmt)
    pixels = payload[FRAME_HEADER.size :]
    if nbytes != head.pixel_bytes or pixels.nbytes != nbytes:
        raise LinkError(
            f"FRAME {counter}: {fmt.value} {w}x{h} needs {head.pixel_bytes} bytes,"
            f" header says {nbytes}, {pixels.nbytes} follow"
        )
    return head, pixels


def failed_message(camera_id: str, counter: int, timestamp_ns: int, reason: str) -> bytes:
    return message(
        MsgType.FAILED,
        FAILED_HEADER.pack(_pack_id(camera_id), counter, timestamp_ns) + reason.encode(),
    )


def parse_failed(payload: memoryview) -> tuple[str, int, int, str]:
    """(camera id, frame counter, timestamp, reason) of a ``FAILED`` payload."""
    if payload.nbytes < FAILED_HEADER.size:
        raise LinkError(f"FAILED of {payload.nbytes} bytes")
    cid, counter, ts = FAILED_HEADER.unpack_from(payload)
    reason = bytes(payload[FAILED_HEADER.size :]).decode(errors="replace")
    return _unpack_id(cid), counter, ts, reason


class MessageReader:
    """Splits a byte stream into messages: :meth:`feed` bytes, :meth:`next` gives
    ``(type, payload)`` once a whole message is buffered (the payload is a copy)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes | memoryview) -> None:
        self._buf += data

    def wanted(self) -> int:
        """Bytes still missing for the message now being received (at least 1)."""
        if len(self._buf) < HEADER.size:
            return HEADER.size - len(self._buf)
        length = self._check()[1]
        return max(1, HEADER.size + length - len(self._buf))

    def _check(self) -> tuple[MsgType, int]:
        magic, version, kind, _, length = HEADER.unpack_from(self._buf)
        if magic != MAGIC:
            raise LinkError(f"bad magic {magic!r}")
        if version != VERSION:
            raise LinkError(f"version {version}, this side speaks {VERSION}")
        try:
            msg_type = MsgType(kind)
        except ValueError as exc:
            raise LinkError(f"unknown message type 0x{kind:02x}") from exc
        if length > MAX_PAYLOAD:
            raise LinkError(f"payload of {length} bytes (at most {MAX_PAYLOAD})")
        return msg_type, length

    def next(self) -> tuple[MsgType, memoryview] | None:
        """The next whole message, or ``None``.

        Raises:
            LinkError: the stream is corrupt (the connection cannot go on).
        """
        if len(self._buf) < HEADER.size:
            return None
        msg_type, length = self._check()
        end = HEADER.size + length
        if len(self._buf) < end:
            return None
        payload = bytes(self._buf[HEADER.size : end])
        del self._buf[:end]
        return msg_type, memoryview(payload)
