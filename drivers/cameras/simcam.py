"""The ``sim`` camera backend: a simulated camera reached over a Unix socket.

sim_hw's cameras (``python -m sim_hw --cameras sim --camera-socket DIR``) serve one
socket per camera, ``DIR/cam0.sock`` ... ``DIR/cam3.sock``; the wire format is in
:mod:`drivers.cameras.simlink`. :class:`SimCameraSource` is a
:class:`~drivers.cameras.interface.FrameSource` for one of them::

    cam = Camera(SimCameraSource("/run/simcam/cam0.sock"))
    cam.configure(CameraSettings(exposure_us=1000, trigger=TriggerMode.LINE))
    cam.start()

The camera's ``Line0`` is wired to the I/O module's camera trigger output; a frame
carries only what a real camera's does (counter, timestamp, exposure, size, format,
pixels). The frame counter is 64 bit and never wraps, so it is the sequence as it is.

Errors: :class:`~drivers.cameras.interface.CameraNotFoundError` (nothing listens at
the path; ``found`` lists the sockets next to it), ``CameraConfigError`` (the camera
refused a setting), ``CameraDisconnectedError`` (the connection closed, or no byte,
not even a heartbeat, for ``liveness_s``: sim_hw is gone or hangs).
"""

from __future__ import annotations

import contextlib
import socket
import time
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any, Final

from drivers.cameras import simlink
from drivers.cameras.interface import (
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraNotFoundError,
    CameraSettings,
    FailedFrame,
    RawFrame,
    to_image,
)
from drivers.cameras.simlink import LinkError, MsgType

RECV_CHUNK: Final = 1 << 20


def find_endpoints(socket_dir: str | Path) -> list[str]:
    """The camera sockets in ``socket_dir`` (sorted paths; empty if there is none)."""
    d = Path(socket_dir)
    if not d.is_dir():
        return []
    return sorted(str(p) for p in d.glob("*.sock") if p.is_socket())


class SimCameraSource:
    """One simulated camera at the Unix socket ``endpoint`` as a :class:`FrameSource`.

    ``camera_id`` is the endpoint's path. ``liveness_s``: no byte for this long (the
    camera sends a heartbeat every :data:`~drivers.cameras.simlink.HEARTBEAT_S`)
    means it is gone. ``reply_timeout_s`` bounds each request (configure, start,
    stop, trigger).

    Raises:
        CameraNotFoundError: nothing accepts connections at ``endpoint``.
        CameraError: the camera refused the connection (e.g. held by another host).
    """

    def __init__(
        self,
        endpoint: str | Path,
        *,
        connect_timeout_s: float = 2.0,
        reply_timeout_s: float = 2.0,
        liveness_s: float = 1.0,
    ) -> None:
        self.endpoint = Path(endpoint)
        self._id = str(self.endpoint)
        self.reply_timeout_s = reply_timeout_s
        self.liveness_s = liveness_s
        self._reader = simlink.MessageReader()
        self._frames: deque[RawFrame | FailedFrame] = deque()
        self._replies: deque[dict[str, Any]] = deque()
        self._settings: CameraSettings | None = None
        self._started = False
        self._dead: str | None = None
        self._stats = {
            "frames": 0,
            "failed_frames": 0,
            "bytes": 0,
            "heartbeats": 0,
            "counter_gaps": 0,
            "frames_outside_acquisition": 0,
        }
        self._last_counter: int | None = None
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(connect_timeout_s)
        try:
            sock.connect(str(self.endpoint))
        except OSError as exc:
            sock.close()
            raise CameraNotFoundError(
                self._id,
                f"no sim camera listens at {self.endpoint}: {exc.strerror or exc}",
                find_endpoints(self.endpoint.parent),
            ) from exc
        self._sock: socket.socket | None = sock
        self._last_seen = time.monotonic()
        hello = self._wait_message(MsgType.HELLO, connect_timeout_s, "hello")
        self.info: dict[str, Any] = hello
        """The camera's HELLO: name, size, lines, pixel formats, bounds."""
        self.name = str(hello.get("camera", ""))

    # -- FrameSource ------------------------------------------------------------------------

    @property
    def camera_id(self) -> str:
        return self._id

    def configure(self, settings: CameraSettings) -> CameraSettings:
        doc = {
            "exposure_us": settings.exposure_us,
            "gain_db": settings.gain_db,
            "trigger": settings.trigger.value,
            "line": settings.line,
            "pixel_format": settings.pixel_format.value,
        }
        reply = self._request(simlink.json_message(MsgType.CONFIGURE, doc), "configure")
        applied = reply.get("applied", {})
        try:
            taken = replace(
                settings,
                exposure_us=float(applied["exposure_us"]),
                gain_db=float(applied["gain_db"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraError(self._id, f"configure: bad reply {reply!r}") from exc
        self._settings = taken
        return taken

    def start(self) -> None:
        if self._settings is None:
            raise CameraConfigError(self._id, "configure() before start()")
        self._frames.clear()
        self._last_counter = None
        self._request(simlink.message(MsgType.START), "start")
        self._started = True

    def stop(self) -> None:
        if not self._started or self._dead is not None:
            self._started = False
            return
        self._started = False
        self._request(simlink.message(MsgType.STOP), "stop")
        self._frames.clear()

    def software_trigger(self) -> None:
        self._request(simlink.message(MsgType.TRIGGER), "software trigger")

    def read(self, timeout_s: float) -> RawFrame | FailedFrame | None:
        if not self._started:
            raise CameraError(self._id, "read() before start()")
        deadline = time.monotonic() + max(0.0, timeout_s)
        while not self._frames:
            if not self._pump(deadline):
                return None
        return self._frames.popleft()

    def statistics(self) -> dict[str, int]:
        """``frames``, ``failed_frames``, ``bytes`` received, ``heartbeats``,
        ``counter_gaps`` (frames the counter skipped: dropped by the camera),
        ``frames_outside_acquisition`` (arrived while stopped, dropped)."""
        return dict(self._stats)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()
        self._started = False

    # -- helpers ----------------------------------------------------------------------------

    def _gone(self, detail: str) -> CameraDisconnectedError:
        self._dead = detail
        self._started = False
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()
        return CameraDisconnectedError(self._id, detail)

    def _request(self, msg: bytes, what: str) -> dict[str, Any]:
        sock = self._live_socket()
        try:
            sock.settimeout(self.reply_timeout_s)
            sock.sendall(msg)
        except OSError as exc:
            raise self._gone(f"{what}: sending failed ({exc})") from exc
        reply = self._wait_message(MsgType.REPLY, self.reply_timeout_s, what)
        if not reply.get("ok"):
            raise CameraConfigError(self._id, f"{what}: {reply.get('error', 'refused')}")
        return reply

    def _wait_message(self, kind: MsgType, timeout_s: float, what: str) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while not self._replies:
            if not self._pump(deadline, want_reply=kind) and time.monotonic() >= deadline:
                raise self._gone(f"{what}: no answer within {timeout_s:.1f} s")
        return self._replies.popleft()

    def _live_socket(self) -> socket.socket:
        if self._dead is not None:
            raise CameraDisconnectedError(self._id, self._dead)
        if self._sock is None:
            raise CameraError(self._id, "closed")
        return self._sock

    def _pump(self, deadline: float, want_reply: MsgType | None = None) -> bool:
        """Receive until one message is handled or ``deadline``; False on timeout.

        Raises:
            CameraDisconnectedError: the connection closed, broke, is corrupt, or has
                been silent for ``liveness_s``.
        """
        sock = self._live_socket()
        while True:
            try:
                got = self._reader.next()
            except LinkError as exc:
                raise self._gone(f"corrupt stream from the camera: {exc}") from exc
            if got is not None:
                self._handle(got[0], got[1], want_reply)
                return True
            wait = min(deadline, self._last_seen + self.liveness_s) - time.monotonic()
            try:
                sock.settimeout(max(0.0, wait))
                data = sock.recv(max(RECV_CHUNK, self._reader.wanted()))
            except (TimeoutError, BlockingIOError):
                now = time.monotonic()
                if now - self._last_seen >= self.liveness_s:
                    raise self._gone(
                        f"no data, not even a heartbeat, for {now - self._last_seen:.1f} s"
                        " (sim_hw hangs or is gone)"
                    ) from None
                if now >= deadline:
                    return False
                continue
            except OSError as exc:
                raise self._gone(f"connection to sim_hw broken: {exc}") from exc
            if not data:
                raise self._gone("sim_hw closed the connection (process gone?)")
            self._last_seen = time.monotonic()
            self._stats["bytes"] += len(data)
            self._reader.feed(data)

    def _handle(self, kind: MsgType, payload: memoryview, want_reply: MsgType | None) -> None:
        if kind is MsgType.HEARTBEAT:
            self._stats["heartbeats"] += 1
        elif kind is MsgType.ERROR:
            error = _text(payload)
            if want_reply is MsgType.HELLO:
                self.close()
                raise CameraError(self._id, f"refused: {error}")
            raise self._gone(f"camera reported: {error}")
        elif kind in (MsgType.HELLO, MsgType.REPLY):
            try:
                self._replies.append(simlink.parse_json(payload))
            except LinkError as exc:
                raise self._gone(f"corrupt {kind.name}: {exc}") from exc
        elif kind is MsgType.FRAME:
            try:
                head, pixels = simlink.parse_frame(payload)
                image = to_image(pixels, head.width, head.height, head.pixel_format)
            except (LinkError, ValueError) as exc:
                self._stats["failed_frames"] += 1
                self._frames.append(FailedFrame(self._last_counter, f"size-mismatch: {exc}"))
                return
            if not self._started:
                self._stats["frames_outside_acquisition"] += 1
                return
            self._count(head.counter)
            self._stats["frames"] += 1
            self._frames.append(RawFrame(image, head.pixel_format, head.counter, head.timestamp_ns))
        elif kind is MsgType.FAILED:
            try:
                _, counter, _, reason = simlink.parse_failed(payload)
            except LinkError as exc:
                raise self._gone(f"corrupt FAILED: {exc}") from exc
            if not self._started:
                self._stats["frames_outside_acquisition"] += 1
                return
            self._count(counter)
            self._stats["failed_frames"] += 1
            self._frames.append(FailedFrame(counter, reason))
        else:
            raise self._gone(f"unexpected {kind.name} from the camera")

    def _count(self, counter: int | None) -> None:
        if counter is None:
            return
        if self._last_counter is not None and counter > self._last_counter + 1:
            self._stats["counter_gaps"] += counter - self._last_counter - 1
        self._last_counter = counter


def _text(payload: memoryview) -> str:
    try:
        return str(simlink.parse_json(payload).get("error", ""))
    except LinkError:
        return bytes(payload).decode(errors="replace")
